# A formation sequence (docs/flying.md, "Formation sequences"): three drones fly a triangle, then a line, then a
# V, holding each for 3 s once reached. At each change the next formation's slots are assigned from where the
# drones are (Hungarian; `assignment: fixed` would keep slot i for drone i). `swarmctl sim`, `eval` and `fly`
# fly the whole sequence; greedy flies any shape, and a trained 3-drone policy sees its targets only through
# dx, dy, so it can fly them too (how well is for `swarmctl eval` to say).
name: sequence3
origin: {lat_deg: -35.363262, lon_deg: 149.165237, alt_m: 584.0}
altitude_m: 5.0
control_period_s: 0.3
drones:
  - start_m: [0.0, 0.0]
  - start_m: [0.0, -3.0]
  - start_m: [0.0, 3.0]
formations:
  - {shape: triangle, circumradius_m: 4.0, hold_s: 3.0}
  - {shape: line, spacing_m: 5.0, hold_s: 3.0}
  - {shape: v, spacing_m: 5.0, center_m: [0.0, 1.0], hold_s: 3.0}
arena: {x_min_m: -10.0, x_max_m: 10.0, y_min_m: -10.0, y_max_m: 10.0}
training:
  starts: jitter
  # Each formation counts as reached once every drone has stayed within the threshold for 1 s.
  success_hold_s: 1.0
  # Three formations and two 3 s holds: a longer time limit than the triangle's 100 steps (30 s).
  max_steps_per_episode: 300
safety:
  # swarmctl's addition: a drone the separation shield has held for 2 s (safety.breaker_stall_s) turns right, or
  # the way it and its neighbour already lean, round that neighbour; the shields still judge every turn. Without
  # it, a policy that pushes two drones at each other gets them held apart until the episode ends (a deadlock).
  # See docs/safety.md, "The deadlock breaker".
  deadlock_breaker: right_hand
