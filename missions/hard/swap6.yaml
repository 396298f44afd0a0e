# Antipodal swap (a hard mission, docs/missions.md): 6 drones evenly spaced on a circle of diameter 6 m
# (radius 3 m) about the origin, each flying to the opposite point through the crowded centre. Fixed
# assignment (drone i to the point opposite its own start); jittered starts (training.start_jitter_m).
name: hard-swap6
drones:
  - start_m: [3.0, 0.0]
  - start_m: [1.5, 2.598]
  - start_m: [-1.5, 2.598]
  - start_m: [-3.0, 0.0]
  - start_m: [-1.5, -2.598]
  - start_m: [1.5, -2.598]
formation:
  assignment: fixed
  targets_m:
    - [-3.0, 0.0]
    - [-1.5, -2.598]
    - [1.5, -2.598]
    - [3.0, 0.0]
    - [1.5, 2.598]
    - [-1.5, 2.598]
training:
  starts: jitter
