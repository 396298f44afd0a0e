# The generalist (issue #12): one shared deep-sets actor for any drone count, trained over a task family.
# Its own task (drones, formation) is a 6-drone hexagon from two rows; `eval`, `sim` and `fly` fly that one, and
# the shared actor flies any other mission with the same observation layout (docs/training.md, "The generalist").
name: generalist
drones:
  - start_m: [-1.5, -5.0]
  - start_m: [-1.5, 0.0]
  - start_m: [-1.5, 5.0]
  - start_m: [1.5, -5.0]
  - start_m: [1.5, 0.0]
  - start_m: [1.5, 5.0]
formation: {shape: circle, side_m: 3.0, assignment: optimal}
arena: {x_min_m: -15.0, x_max_m: 15.0, y_min_m: -15.0, y_max_m: 15.0}
observation: neighbours
observation_neighbours: 4
observation_last_command: true
task:
  # Held out of training (docs/results.md): 9 and 12 drones, the grid shape, spacings above 3.5 m.
  drones: [3, 4, 5, 6, 7, 8]
  shapes: [circle, line, v, random]
  spacing_m: [2.5, 3.5]
  rotation_deg: [0.0, 360.0]
  starts: [random, rows, line]
  start_box_m: 14.0
  start_spacing_m: 2.5
  assignment: optimal
training:
  network: deepsets
  phi_hidden: [32, 32]
  actor_hidden: [64, 32]
  critic_hidden: [64, 64]
  starts: jitter
  # A training episode succeeds once every drone has stayed within the threshold for 3 s, as on the triangle: with
  # 1.5 s the policy reached the slots but kept moving inside them on ArduCopter SITL (docs/results.md).
  success_hold_s: 3.0
  max_steps_per_episode: 120
  num_envs: 8
  updates_per_step: 2.0
  batch_size: 64
  buffer_size: 20000
# The triangle's domain randomization (docs/surrogate.md): each episode draws its acceleration, time constant and
# delay, and the telemetry is noisy, so the policy does not lean on one exact copter.
dynamics:
  randomize:
    max_accel_m_s2: [2.0, 3.0]
    time_constant_s: [0.35, 0.6]
    delay_s: [0.1, 0.35]
    obs_noise_m: 0.05
    obs_noise_m_s: 0.05
curriculum:
  stages:
    - {threshold_m: 3.0, max_episodes: 300}
    - {threshold_m: 1.5, max_episodes: 400}
    - {threshold_m: 1.0, max_episodes: 500}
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
