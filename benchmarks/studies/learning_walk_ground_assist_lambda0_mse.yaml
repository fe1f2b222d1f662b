# learning_walk_ground_assist_lambda0 imitating the DAgger network's mean only (squared error).
# `python benchmarks/learning.py --protocol walk_ground_assist_lambda0_mse` runs this study (benchmarks/study.py).
preset: walk
base: [ppo.schedule=fixed, ppo.lr=3e-4, curriculum.enabled=true, env.nthread=1, run.update_threads=1]
clips: [CMU_016_22, CMU_016_31, CMU_069_01, CMU_069_20]
seeds: [0, 1]
budget: {iterations: 675, num_envs: 256, steps_per_env: 32}   # 5.53M frames per run
eval: {every: 25, episodes: 1, final_episodes: 1, max_steps: null}
arms:
  ppo_scratch: {}   # exactly --preset walk: the recipe study's walk arm
  dagger_mmppo:
    stage1_iterations: 100
    overrides:
      - "stage1.env.kwargs={fixed_base_lift: 0.0}"
      - stage2.assist.enabled=true
      - stage2.assist.decay_iterations=150
      - "stage2.teacher.teacher_loss_coef_range=[0.0, 1.0]"
      - stage2.teacher.teacher_coef_mode=mse
