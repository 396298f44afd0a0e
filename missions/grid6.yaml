# Six drones to a 3 x 2 grid, 3 m spacing, fixed assignment (drone i -> slot i, row-major from the north-west).
name: grid6
drones:
  - start_m: [-6.0, -6.0]
  - start_m: [-3.0, -6.0]
  - start_m: [0.0, -6.0]
  - start_m: [3.0, -6.0]
  - start_m: [6.0, -6.0]
  - start_m: [6.0, -3.0]
formation:
  shape: grid
  spacing_m: 3.0
  columns: 3
  assignment: fixed
