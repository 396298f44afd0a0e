# Antipodal swap (a hard mission, docs/missions.md): 12 drones evenly spaced on a circle of diameter 6 m
# (radius 3 m) about the origin, each flying to the opposite point through the crowded centre. Fixed
# assignment (drone i to the point opposite its own start); jittered starts (training.start_jitter_m).
name: hard-swap12
drones:
  - start_m: [3.0, 0.0]
  - start_m: [2.598, 1.5]
  - start_m: [1.5, 2.598]
  - start_m: [0.0, 3.0]
  - start_m: [-1.5, 2.598]
  - start_m: [-2.598, 1.5]
  - start_m: [-3.0, 0.0]
  - start_m: [-2.598, -1.5]
  - start_m: [-1.5, -2.598]
  - start_m: [0.0, -3.0]
  - start_m: [1.5, -2.598]
  - start_m: [2.598, -1.5]
formation:
  assignment: fixed
  targets_m:
    - [-3.0, 0.0]
    - [-2.598, -1.5]
    - [-1.5, -2.598]
    - [0.0, -3.0]
    - [1.5, -2.598]
    - [2.598, -1.5]
    - [3.0, 0.0]
    - [2.598, 1.5]
    - [1.5, 2.598]
    - [0.0, 3.0]
    - [-1.5, 2.598]
    - [-2.598, 1.5]
training:
  starts: jitter
  # 12 drones on this circle are 1.57 m apart: the start sampler (every pair farther apart than reward.s1_m)
  # cannot place them with the default +-0.5 m jitter, so this swap jitters +-0.25 m and repulses from 1.2 m.
  start_jitter_m: 0.25
reward:
  s1_m: 1.2
