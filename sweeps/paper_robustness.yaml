# The paper's robustness study: the curriculum run with one change each (gamma 0.8 / 0.9 / 0.95, both learning
# rates halved or doubled from 5e-4 / 1e-3), 3 seeds each, scored on the same 200 jittered starts (seed 12345).
# `benchmarks/reproduce.py --only robustness` ran the same trainings one after another (docs/results.md,
# "Robustness to hyperparameters").
#   swarmctl sweep sweeps/paper_robustness.yaml        # runs/paper_robustness/
#   swarmctl sweep-report runs/paper_robustness
name: paper_robustness
mission: ../missions/triangle.yaml
run: train
variants:
  - {name: gamma=0.8, set: {training.gamma: 0.8}}
  - {name: gamma=0.9, set: {training.gamma: 0.9}}
  - {name: gamma=0.95, set: {training.gamma: 0.95}}
  - {name: lr x0.5, set: {training.lr_actor: 2.5e-4, training.lr_critic: 5.0e-4}}
  - {name: lr x2, set: {training.lr_actor: 1.0e-3, training.lr_critic: 2.0e-3}}
seeds: [0, 1, 2]
train: {eval_episodes: 200, eval_starts: jitter, eval_seed: 12345}
metrics: [success_rate, final_rms_error_m, collisions, train_episodes, train_wall_s, stage1_episodes, stage2_episodes, stage3_episodes]
