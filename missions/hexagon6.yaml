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
safety:
  # swarmctl's addition: a drone the separation shield has held for 2 s (safety.breaker_stall_s) turns right, or
  # the way it and its neighbour already lean, round that neighbour; the shields still judge every turn. Without
  # it, a policy that pushes two drones at each other gets them held apart until the episode ends (a deadlock).
  # See docs/safety.md, "The deadlock breaker".
  deadlock_breaker: right_hand
