# The paper's curriculum ablation on the surrogate: the triangle as shipped (3 m -> 2 m -> 1 m) against direct
# training at 1 m from scratch (1,500 episodes), 3 seeds each; the same 200 jittered starts (seed 12345) score
# every final policy, holding once formed. `benchmarks/reproduce.py --only curriculum direct` ran the same
# trainings one after another (docs/results.md, "Curriculum vs direct training").
#   swarmctl sweep sweeps/paper_curriculum.yaml        # runs/paper_curriculum/
#   swarmctl sweep-report runs/paper_curriculum
name: paper_curriculum
mission: ../missions/triangle.yaml
run: train
variants:
  - {name: curriculum, set: {}}
  - {name: direct, set: {train.curriculum: false, train.episodes: 1500}}
seeds: [0, 1, 2]
train: {eval_episodes: 200, eval_starts: jitter, eval_seed: 12345}
metrics: [success_rate, final_rms_error_m, collisions, train_episodes, train_wall_s, stage1_episodes, stage2_episodes, stage3_episodes]
