# Twelve drones from a 4 x 3 grid 4 m apart to a circle of radius 8 m (neighbouring slots 4.1 m apart), optimal
# slot assignment. Small and well spaced: the 12-drone mission for the real-SITL greedy check (docs/sitl.md) and
# the scale benchmarks (docs/performance.md).
name: circle12
origin: {lat_deg: -35.363262, lon_deg: 149.165237, alt_m: 584.0}
drones:
  - start_m: [-6.0, 4.0]
  - start_m: [-2.0, 4.0]
  - start_m: [2.0, 4.0]
  - start_m: [6.0, 4.0]
  - start_m: [-6.0, 0.0]
  - start_m: [-2.0, 0.0]
  - start_m: [2.0, 0.0]
  - start_m: [6.0, 0.0]
  - start_m: [-6.0, -4.0]
  - start_m: [-2.0, -4.0]
  - start_m: [2.0, -4.0]
  - start_m: [6.0, -4.0]
formation:
  shape: circle
  circumradius_m: 8.0
  assignment: optimal
arena: {x_min_m: -14.0, x_max_m: 14.0, y_min_m: -14.0, y_max_m: 14.0}
safety:
  # swarmctl's addition: a drone the separation shield has held for 2 s (safety.breaker_stall_s) turns right, or
  # the way it and its neighbour already lean, round that neighbour; the shields still judge every turn. Without
  # it, a policy that pushes two drones at each other gets them held apart until the episode ends (a deadlock).
  # See docs/safety.md, "The deadlock breaker".
  deadlock_breaker: right_hand
