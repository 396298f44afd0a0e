# The paper's generalization check: the triangle's starts, another target set (set A of 4).
name: triangle-gen-a
drones:
  - start_m: [0.0, 0.0]
  - start_m: [0.0, -3.0]
  - start_m: [0.0, 3.0]
formation:
  targets_m: [[3.0, -4.0], [-5.0, -1.0], [1.5, 5.5]]
