# Four drones from a line along y to a square of circumradius 4 m (side 5.66 m), rotated 45 deg so its sides
# are axis-aligned; slots assigned optimally (minimum total distance).
name: square4
drones:
  - start_m: [0.0, -4.5]
  - start_m: [0.0, -1.5]
  - start_m: [0.0, 1.5]
  - start_m: [0.0, 4.5]
formation:
  shape: circle
  circumradius_m: 4.0
  rotation_deg: 45.0
  assignment: optimal
arena: {x_min_m: -10.0, x_max_m: 10.0, y_min_m: -10.0, y_max_m: 10.0}
