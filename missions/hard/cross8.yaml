# Crossing lines (a hard mission, docs/missions.md): a column of 4 drones at x = -5 m flies east to x = +5 m
# while a row of 4 at y = -5 m flies north to y = +5 m; both lines (2 m spacing) cross in the centre at the same
# time. Fixed assignment (each drone keeps its lane); jittered starts.
name: hard-cross8
drones:
  - start_m: [-5.0, -3.0]
  - start_m: [-5.0, -1.0]
  - start_m: [-5.0, 1.0]
  - start_m: [-5.0, 3.0]
  - start_m: [-3.0, -5.0]
  - start_m: [-1.0, -5.0]
  - start_m: [1.0, -5.0]
  - start_m: [3.0, -5.0]
formation:
  assignment: fixed
  targets_m:
    - [5.0, -3.0]
    - [5.0, -1.0]
    - [5.0, 1.0]
    - [5.0, 3.0]
    - [-3.0, 5.0]
    - [-1.0, 5.0]
    - [1.0, 5.0]
    - [3.0, 5.0]
training:
  starts: jitter
