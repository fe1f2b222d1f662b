# The original learning benchmark: DAgger-MMPPO (150 + 150 iterations, the quick-start recipe) against
# PPO from scratch (300), the trainer's defaults, 64 x 32 frames per iteration, 3 seeds (~90 min).
# `python benchmarks/learning.py` runs this study (benchmarks/study.py).
preset: clips36
clips: [CMU_016_22, CMU_016_31, CMU_069_01, CMU_069_20]
seeds: [0, 1, 2]
budget: {iterations: 300, num_envs: 64, steps_per_env: 32}
eval: {every: 25, episodes: 2, final_episodes: 4, max_steps: 300}
out: benchmarks/results/learning
runs: runs/learning
arms:
  ppo_scratch: {}
  dagger_mmppo: {stage1_iterations: 150}
