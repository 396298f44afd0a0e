# The paper's generalization check: the triangle's starts, another target set (set D of 4).
name: triangle-gen-d
drones:
  - start_m: [0.0, 0.0]
  - start_m: [0.0, -3.0]
  - start_m: [0.0, 3.0]
formation:
  targets_m: [[0.0, 6.0], [-6.0, -3.0], [6.0, -3.0]]
