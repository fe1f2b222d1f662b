# Toy sizes of the learning comparison: checks the whole pipeline in a couple of minutes (numbers meaningless).
# `python benchmarks/learning.py --quick` runs this study (benchmarks/study.py).
preset: clips36
base: [ppo.num_epochs=1, ppo.num_minibatches=2]
clips: [CMU_016_22, CMU_016_31]
seeds: [0, 1]
budget: {iterations: 4, num_envs: 8, steps_per_env: 16}
eval: {every: 2, episodes: 1, final_episodes: 1, max_steps: 20}
out: runs/learning_quick
runs: runs/learning_quick
arms:
  ppo_scratch: {}
  dagger_mmppo: {stage1_iterations: 2}
