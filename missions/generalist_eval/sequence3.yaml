# Generalist evaluation: a formation sequence (docs/flying.md, "Formation sequences") in the generalist's observation
# layout: three drones fly a triangle, then a line, then a V, each held 3 s once reached, with targets reassigned
# (Hungarian) at each change. Sizes are inside the generalist's training range (3 m spacing; docs/results.md).
name: gen-sequence3
origin: {lat_deg: -35.363262, lon_deg: 149.165237, alt_m: 584.0}
altitude_m: 5.0
control_period_s: 0.3
drones:
  - start_m: [0.0, 0.0]
  - start_m: [0.0, -3.0]
  - start_m: [0.0, 3.0]
formations:
  - {shape: circle, side_m: 3.0, hold_s: 3.0}
  - {shape: line, spacing_m: 3.0, hold_s: 3.0}
  - {shape: v, spacing_m: 3.0, center_m: [0.0, 1.0], hold_s: 3.0}
arena: {x_min_m: -15.0, x_max_m: 15.0, y_min_m: -15.0, y_max_m: 15.0}
observation: neighbours
observation_neighbours: 4
observation_last_command: true
training: {network: deepsets, starts: jitter, success_hold_s: 1.5, max_steps_per_episode: 300}
curriculum:
  stages:
    - {threshold_m: 1.0}
safety:
  # swarmctl's addition: a drone the separation shield has held for 2 s (safety.breaker_stall_s) turns right, or
  # the way it and its neighbour already lean, round that neighbour; the shields still judge every turn. Without
  # it, a policy that pushes two drones at each other gets them held apart until the episode ends (a deadlock).
  # See docs/safety.md, "The deadlock breaker".
  deadlock_breaker: right_hand
  # swarmctl's addition: the monitor turns each command into the velocity ORCA (reciprocal velocity obstacles)
  # keeps closest to it, before the breaker and the shields, so the drones give way to each other before the
  # separation shield has to hold them. See docs/safety.md, "Avoidance".
  avoidance: orca
