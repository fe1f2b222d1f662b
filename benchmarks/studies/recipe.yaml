# The recipe study: which settings make PPO from scratch track whole clips (benchmarks/README.md).
# Each arm is one lever on the walk preset (or, for the first five, on the quick-start preset with a
# fixed lr of 3e-4), one thread per run so that two share the 2 cores.
# `python benchmarks/recipe_study.py --arms ARM --seeds 0 1 --iterations N` runs it (benchmarks/study.py).
preset: walk
base: [env.nthread=1, run.update_threads=1]
clips: [CMU_016_22, CMU_016_31, CMU_069_01, CMU_069_20]
seeds: [0, 1]
budget: {iterations: 400, num_envs: 256, steps_per_env: 32}
eval: {every: 25, episodes: 1, final_episodes: 1, max_steps: null}
arms:
  base256: {preset: clips36, overrides: [ppo.schedule=fixed, ppo.lr=3e-4]}
  base64: {preset: clips36, overrides: [ppo.schedule=fixed, ppo.lr=3e-4, env.num_envs=64]}
  adaptive_kl: {preset: clips36, overrides: [ppo.schedule=adaptive, ppo.lr=3e-4, ppo.desired_kl=0.01, ppo.min_lr=5e-5]}
  gamma0.98: {preset: clips36, overrides: [ppo.schedule=fixed, ppo.lr=3e-4, ppo.gamma=0.98]}
  epochs2: {preset: clips36, overrides: [ppo.schedule=fixed, ppo.lr=3e-4, ppo.num_epochs=2]}
  walk: {}
  walk_no_curriculum: {overrides: [curriculum.enabled=false]}
  # the assisted floating base: a PD wrench on the root toward the reference, fading out over 300 iterations
  walk_assist: {overrides: [stage2.assist.enabled=true, stage2.assist.decay_iterations=300]}
  # one lever each on top of the preset, first measured at 150 iterations (1.23M frames)
  walk_std0.15: {overrides: ["network.actor_kwargs={init_std: 0.15}"]}   # initial action std 0.3 -> 0.15
  walk_gamma0.98: {overrides: [ppo.gamma=0.98]}   # a ~1.5 s horizon at 33 Hz instead of ~0.6 s
  walk_assist100: {overrides: [stage2.assist.enabled=true, stage2.assist.decay_iterations=100]}
  # a looser termination early (0.6), tightened linearly to the env's 0.3 over 100 iterations
  walk_termination: {overrides: [curriculum.termination_start=0.6, curriculum.termination_iterations=100]}
  walk_epochs10: {overrides: [ppo.num_epochs=10]}   # twice the gradient steps per frame
  walk_lr1e-3: {overrides: [ppo.lr=1e-3]}
  walk_lambda0.98: {overrides: [ppo.lmbda=0.98]}   # GAE lambda 0.95 -> 0.98: longer credit, noisier advantages
  walk_minibatches8: {overrides: [ppo.num_minibatches=8]}   # 1024-frame mini-batches, twice the gradient steps
  walk_no_value_clip: {overrides: [ppo.clip_value=false]}   # plain squared value error
  walk_residual0.5: {overrides: [env.residual_scale=0.5]}   # half the residual range around the reference pose
  walk_reward_scale1: {overrides: [ppo.reward_scale=1.0]}   # unscaled rewards in GAE (0.1 by default)
  walk_entropy0.005: {overrides: [ppo.entropy_coeff=0.005]}   # an entropy bonus (summed over the 56 dims)
  walk_alive0.2: {overrides: ["env.reward_weights={alive: 0.2}"]}   # a survival bonus per step beside CoMic's ~0.4
