# The paper's generalisation study: 4 random target sets (drawn in [-7, 7]^2, pairwise >= 3 m apart, >= 1 m from
# every start: benchmarks/reproduce.py's random_targets(k), k = 0..3, written out here), the same starts, fixed
# slot assignment; 3 seeds each, scored on the same 200 jittered starts (seed 12345).
# `benchmarks/reproduce.py --only generalization` ran the same trainings one after another (docs/results.md,
# "Generalization: 4 random target sets, same starts").
#   swarmctl sweep sweeps/paper_generalization.yaml    # runs/paper_generalization/
#   swarmctl sweep-report runs/paper_generalization
name: paper_generalization
mission: ../missions/triangle.yaml
run: train
variants:
  - {name: "targets #1", set: {formation.targets_m: [[-3.06, 3.55], [0.72, 5.09], [4.28, -3.52]], formation.assignment: fixed}}
  - {name: "targets #2", set: {formation.targets_m: [[1.58, -6.78], [-4.37, 5.01], [-5.93, -4.18]], formation.assignment: fixed}}
  - {name: "targets #3", set: {formation.targets_m: [[-1.88, 6.86], [-3.04, -6.55], [-6.96, 4.44]], formation.assignment: fixed}}
  - {name: "targets #4", set: {formation.targets_m: [[-2.23, 1.37], [6.59, 2.89], [-3.96, -5.03]], formation.assignment: fixed}}
seeds: [0, 1, 2]
train: {eval_episodes: 200, eval_starts: jitter, eval_seed: 12345}
metrics: [success_rate, final_rms_error_m, collisions, train_episodes, train_wall_s, stage1_episodes, stage2_episodes, stage3_episodes]
