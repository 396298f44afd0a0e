# Dense shuffle (a hard mission, docs/missions.md): 12 drones on a 4 x 3 grid, 2 m spacing, each flying to
# another slot of the same grid (a fixed derangement: drone i to slot [9, 10, 11, 5, 0, 7, 3, 8, 1, 2, 4, 6][i],
# slots numbered row by row from the south-west), so every drone moves and the paths cross inside the grid.
# Fixed assignment; jittered starts.
name: hard-shuffle12
drones:
  - start_m: [-3.0, -2.0]
  - start_m: [-1.0, -2.0]
  - start_m: [1.0, -2.0]
  - start_m: [3.0, -2.0]
  - start_m: [-3.0, 0.0]
  - start_m: [-1.0, 0.0]
  - start_m: [1.0, 0.0]
  - start_m: [3.0, 0.0]
  - start_m: [-3.0, 2.0]
  - start_m: [-1.0, 2.0]
  - start_m: [1.0, 2.0]
  - start_m: [3.0, 2.0]
formation:
  assignment: fixed
  targets_m:
    - [-1.0, 2.0]
    - [1.0, 2.0]
    - [3.0, 2.0]
    - [-1.0, 0.0]
    - [-3.0, -2.0]
    - [3.0, 0.0]
    - [3.0, -2.0]
    - [-3.0, 2.0]
    - [-1.0, -2.0]
    - [1.0, -2.0]
    - [-3.0, 0.0]
    - [1.0, 0.0]
training:
  starts: jitter
