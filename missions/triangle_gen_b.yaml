# The paper's generalization check: the triangle's starts, another target set (set B of 4).
name: triangle-gen-b
drones:
  - start_m: [0.0, 0.0]
  - start_m: [0.0, -3.0]
  - start_m: [0.0, 3.0]
formation:
  targets_m: [[-3.5, 0.5], [4.0, -5.0], [4.5, 4.0]]
