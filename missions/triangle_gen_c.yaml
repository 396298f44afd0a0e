# The paper's generalization check: the triangle's starts, another target set (set C of 4).
name: triangle-gen-c
drones:
  - start_m: [0.0, 0.0]
  - start_m: [0.0, -3.0]
  - start_m: [0.0, 3.0]
formation:
  targets_m: [[5.0, 1.0], [-2.0, -6.0], [-4.0, 5.0]]
