# learning_walk_ground_assist_lambda0 in the default_offset action mode (issue 29).
# `python benchmarks/learning.py --protocol walk_default_offset_ground_assist_lambda0` runs this study (benchmarks/study.py).
preset: walk
base: [ppo.schedule=fixed, ppo.lr=3e-4, curriculum.enabled=true, env.nthread=1, run.update_threads=1,
       env.action_mode=default_offset, env.action_scale=0.5]
clips: [CMU_016_22, CMU_016_31, CMU_069_01, CMU_069_20]
seeds: [0, 1]
budget: {iterations: 675, num_envs: 256, steps_per_env: 32}   # 5.53M frames per run
eval: {every: 25, episodes: 1, final_episodes: 1, max_steps: null}
arms:
  ppo_scratch: {}   # --preset walk in the default_offset action mode
  dagger_mmppo:
    stage1_iterations: 100
    overrides:
      - "stage1.env.kwargs={fixed_base_lift: 0.0}"
      - stage2.assist.enabled=true
      - stage2.assist.decay_iterations=150
      - "stage2.teacher.teacher_loss_coef_range=[0.0, 1.0]"
