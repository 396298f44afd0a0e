# A tiny triangle mission for fast learner and `swarmctl train` tests (seconds, not minutes).
name: tiny
drones:
  - start_m: [0.0, 0.0]
  - start_m: [0.0, -3.0]
  - start_m: [0.0, 3.0]
formation:
  targets_m: [[0.0, -5.0], [-4.33, 2.5], [4.33, 2.5]]
curriculum:
  warmup_episodes: 2
  stages:
    - {threshold_m: 3.0, max_episodes: 6, success_window: 3}
    - {threshold_m: 1.0, max_episodes: 6, success_window: 3}
training: {max_steps_per_episode: 15, num_envs: 4, learning_starts: 64, buffer_size: 2000}
