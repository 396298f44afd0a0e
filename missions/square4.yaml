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
safety:
  # swarmctl's addition: a drone the separation shield has held for 2 s (safety.breaker_stall_s) turns right, or
  # the way it and its neighbour already lean, round that neighbour; the shields still judge every turn. Without
  # it, a policy that pushes two drones at each other gets them held apart until the episode ends (a deadlock).
  # See docs/safety.md, "The deadlock breaker".
  deadlock_breaker: right_hand
