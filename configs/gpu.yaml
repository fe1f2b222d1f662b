# One GPU: MuJoCo Warp physics (extra `gpu`) and the whole trainer on the device: env, networks,
# collector storage, replay buffer, GAE, losses, AMP/RND/symmetry. 4096 humanoids x 24 steps =
# 98,304 frames per iteration (the reference recipe's 4096 Isaac Lab envs; mjlab's tracking setup).
#   python -m torchrl_mmppo train --config configs/gpu.yaml
run:
  device: auto
  num_threads: null
  update_threads: null
env:
  backend: warp
  num_envs: 4096
ppo:
  steps_per_env: 24
  num_minibatches: 4
stage1:
  iterations: 500
stage2:
  iterations: 1500
