# Six drones to a 3 x 2 grid, 3 m spacing, fixed assignment (drone i -> slot i, row-major from the north-west).
name: grid6
drones:
  - start_m: [-6.0, -6.0]
  - start_m: [-3.0, -6.0]
  - start_m: [0.0, -6.0]
  - start_m: [3.0, -6.0]
  - start_m: [6.0, -6.0]
  - start_m: [6.0, -3.0]
formation:
  shape: grid
  spacing_m: 3.0
  columns: 3
  assignment: fixed
safety:
  # swarmctl's addition: a drone the separation shield has held for 2 s (safety.breaker_stall_s) turns right, or
  # the way it and its neighbour already lean, round that neighbour; the shields still judge every turn. Without
  # it, a policy that pushes two drones at each other gets them held apart until the episode ends (a deadlock).
  # See docs/safety.md, "The deadlock breaker".
  deadlock_breaker: right_hand
