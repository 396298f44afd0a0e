# Antipodal swap (a hard mission, docs/missions.md): 8 drones evenly spaced on a circle of diameter 6 m
# (radius 3 m) about the origin, each flying to the opposite point through the crowded centre. Fixed
# assignment (drone i to the point opposite its own start); jittered starts (training.start_jitter_m).
name: hard-swap8
drones:
  - start_m: [3.0, 0.0]
  - start_m: [2.121, 2.121]
  - start_m: [0.0, 3.0]
  - start_m: [-2.121, 2.121]
  - start_m: [-3.0, 0.0]
  - start_m: [-2.121, -2.121]
  - start_m: [0.0, -3.0]
  - start_m: [2.121, -2.121]
formation:
  assignment: fixed
  targets_m:
    - [-3.0, 0.0]
    - [-2.121, -2.121]
    - [0.0, -3.0]
    - [2.121, -2.121]
    - [3.0, 0.0]
    - [2.121, 2.121]
    - [0.0, 3.0]
    - [-2.121, 2.121]
training:
  starts: jitter
