# Antipodal swap (a hard mission, docs/missions.md): 4 drones evenly spaced on a circle of diameter 6 m
# (radius 3 m) about the origin, each flying to the opposite point through the crowded centre. Fixed
# assignment (drone i to the point opposite its own start); jittered starts (training.start_jitter_m).
name: hard-swap4
drones:
  - start_m: [3.0, 0.0]
  - start_m: [0.0, 3.0]
  - start_m: [-3.0, 0.0]
  - start_m: [0.0, -3.0]
formation:
  assignment: fixed
  targets_m:
    - [-3.0, 0.0]
    - [0.0, -3.0]
    - [3.0, 0.0]
    - [0.0, 3.0]
training:
  starts: jitter
