# Generalist evaluation: missions/triangle.yaml (same drones, targets, fixed assignment, 3 s hold, dynamics), but in the
# generalist's observation layout, so the shared actor can fly it beside the paper's MLP (docs/results.md).
name: gen-triangle
origin: {lat_deg: -35.363262, lon_deg: 149.165237, alt_m: 584.0}
altitude_m: 5.0
control_period_s: 0.3
drones:
  - start_m: [0.0, 0.0]
  - start_m: [0.0, -3.0]
  - start_m: [0.0, 3.0]
formation:
  targets_m: [[0.0, -5.0], [-4.33, 2.5], [4.33, 2.5]]
  assignment: fixed
arena: {x_min_m: -10.0, x_max_m: 10.0, y_min_m: -10.0, y_max_m: 10.0}
training:
  # Train from the starts plus uniform +-0.5 m jitter (training.start_jitter_m), so the policy covers more
  # than one trajectory and `swarmctl eval` (jittered starts by default) measures 200 different episodes.
  starts: jitter
  # swarmctl's addition to the paper: the formation counts as reached (a training episode succeeds, eval and
  # fly start holding) only once every drone has stayed within the threshold for 3 s, so the policy must
  # arrive and stay, not fly through (docs/training.md).
  success_hold_s: 3.0
dynamics:
  # The dynamics themselves are the defaults, fitted to stock ArduCopter 4.7.0-dev SITL (docs/surrogate.md).
  # Training draws each episode's acceleration, time constant and delay from these ranges, and adds telemetry
  # noise, so the policy does not lean on one exact copter (swarmctl's addition; docs/surrogate.md).
  randomize:
    max_accel_m_s2: [2.0, 3.0]
    time_constant_s: [0.35, 0.6]
    delay_s: [0.1, 0.35]
    obs_noise_m: 0.05
    obs_noise_m_s: 0.05
curriculum:
  stages:
    - {threshold_m: 3.0}
    - {threshold_m: 2.0}
    - {threshold_m: 1.0}
observation: neighbours
observation_neighbours: 4
observation_last_command: true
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
