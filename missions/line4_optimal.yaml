# Four drones in a north-south column to an east-west line 3 m apart, centred 2 m north. With fixed
# assignment the paths would cross; `optimal` gives each drone the nearest free slot (Hungarian).
name: line4-optimal
drones:
  - start_m: [-2.0, -4.0]
  - start_m: [2.0, -1.5]
  - start_m: [-2.0, 1.5]
  - start_m: [2.0, 4.0]
formation:
  shape: line
  spacing_m: 3.0
  center_m: [0.0, 2.0]
  assignment: optimal
safety:
  # swarmctl's addition: a drone the separation shield has held for 2 s (safety.breaker_stall_s) turns right, or
  # the way it and its neighbour already lean, round that neighbour; the shields still judge every turn. Without
  # it, a policy that pushes two drones at each other gets them held apart until the episode ends (a deadlock).
  # See docs/safety.md, "The deadlock breaker".
  deadlock_breaker: right_hand
