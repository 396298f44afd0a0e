# Six drones from two rows to a regular hexagon of side 5 m (circumradius 5 m), optimal slot assignment.
name: hexagon6
drones:
  - start_m: [-1.5, -5.0]
  - start_m: [-1.5, 0.0]
  - start_m: [-1.5, 5.0]
  - start_m: [1.5, -5.0]
  - start_m: [1.5, 0.0]
  - start_m: [1.5, 5.0]
formation:
  shape: circle
  side_m: 5.0
  assignment: optimal
arena: {x_min_m: -12.0, x_max_m: 12.0, y_min_m: -12.0, y_max_m: 12.0}
