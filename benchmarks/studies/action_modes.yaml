# Issue 29's ablation: {reference_residual, default_offset} actions x {PPO from scratch, DAgger-MMPPO}
# on the 4 benchmark walks, 5.53M frames per run, 2 seeds, evaluated to each clip's end.
# reference_residual: a_env = s a + pose_to_action(q_ref[t+1]) (the default); default_offset: a_env =
# 0.5 a + pose_to_action(q_default) (the GBC / Isaac Lab convention). Every arm is trained in the study it
# reuses (resumable there: `python benchmarks/study.py learning_walk_default_offset`); this one tabulates
# and plots the 2 x 2: `python benchmarks/study.py action_modes --report`.
preset: walk
base: [ppo.schedule=fixed, ppo.lr=3e-4, curriculum.enabled=true, env.nthread=1, run.update_threads=1]
clips: [CMU_016_22, CMU_016_31, CMU_069_01, CMU_069_20]
seeds: [0, 1]
budget: {iterations: 675, num_envs: 256, steps_per_env: 32}
eval: {every: 25, episodes: 1, final_episodes: 1, max_steps: null}
arms:
  walk:
    label: reference_residual, PPO from scratch
    reuse: recipe/walk
  walk_ground_assist_lambda0:
    label: reference_residual, DAgger-MMPPO
    stage1_iterations: 100
    overrides:   # stage 1 on the floor, stage 2 assisted for 150 iterations, lambda_I to 0
      - "stage1.env.kwargs={fixed_base_lift: 0.0}"
      - stage2.assist.enabled=true
      - stage2.assist.decay_iterations=150
      - "stage2.teacher.teacher_loss_coef_range=[0.0, 1.0]"
    reuse: learning_walk_ground_assist_lambda0/dagger_mmppo
  walk_default_offset:
    label: default_offset, PPO from scratch
    overrides: [env.action_mode=default_offset, env.action_scale=0.5]
    reuse: learning_walk_default_offset/ppo_scratch
  walk_default_offset_ground_assist_lambda0:
    label: default_offset, DAgger-MMPPO
    stage1_iterations: 100
    overrides:
      - "stage1.env.kwargs={fixed_base_lift: 0.0}"
      - stage2.assist.enabled=true
      - stage2.assist.decay_iterations=150
      - "stage2.teacher.teacher_loss_coef_range=[0.0, 1.0]"
      - env.action_mode=default_offset
      - env.action_scale=0.5
    reuse: learning_walk_default_offset_ground_assist_lambda0/dagger_mmppo
