# Issue 30: does a faster physics profile learn as well per frame? The walk preset (PPO from scratch,
# 256 x 32, fixed lr 3e-4, the failure curriculum, 5.53M frames) with the env's dm_control solver
# settings (the recipe study's walk arm, reused) against the same run with a faster profile
# (torchrl_mmppo/envs/physics/profiles.py: fast = mjlab's tracking solver settings, fast_noself = fast
# without self-collision). A profile becomes the recipe's default only if it is not worse per frame
# beyond the seeds' spread. Train: `python benchmarks/study.py physics_profiles --arms walk_fast_noself
# --seeds 0` (one core per run, resumable); report: `python benchmarks/study.py physics_profiles --report`.
preset: walk
speed: benchmarks/results/bench_train_profiles.json   # equal training time: each profile's trainer frames/s, one run
base: [env.nthread=1, run.update_threads=1]
clips: [CMU_016_22, CMU_016_31, CMU_069_01, CMU_069_20]
seeds: [0, 1]
budget: {iterations: 675, num_envs: 256, steps_per_env: 32}
eval: {every: 25, episodes: 1, final_episodes: 1, max_steps: null}
arms:
  walk:
    label: dm_control physics (the walk preset)
    reuse: recipe/walk
  walk_fast:
    label: fast physics
    overrides: [env.physics_profile=fast]
  walk_fast_noself:
    label: fast_noself physics
    overrides: [env.physics_profile=fast_noself]
