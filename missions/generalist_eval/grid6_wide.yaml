# Generalist evaluation (held out: the grid shape and a 4.5 m spacing (training: 2.5-3.5 m)); docs/results.md.
name: gen-grid6_wide
drones:
  - start_m: [-1.5, -2.5]
  - start_m: [-1.5, 0.0]
  - start_m: [-1.5, 2.5]
  - start_m: [1.5, -2.5]
  - start_m: [1.5, 0.0]
  - start_m: [1.5, 2.5]
formation: {shape: grid, spacing_m: 4.5, assignment: optimal}
arena: {x_min_m: -15.0, x_max_m: 15.0, y_min_m: -15.0, y_max_m: 15.0}
observation: neighbours
observation_neighbours: 4
observation_last_command: true
training: {network: deepsets, starts: jitter, success_hold_s: 1.5, max_steps_per_episode: 120}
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
