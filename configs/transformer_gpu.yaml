# The paper-size multi-modal transformer actor-critic (d_model 256, 2 layers, 8 heads) with larger
# batches: for a GPU (run.device=cuda). LoRA then adapts the attention projections (q, k, v, out).
#   python -m torchrl_mmppo train --config configs/transformer_gpu.yaml
run:
  device: auto
  precision: bf16
network:
  backbone: transformer
  actor_kwargs: {transformer: paper}
  critic_kwargs: {transformer: paper}
stage1:
  iterations: 1500
stage2:
  iterations: 3000
env:
  num_envs: 256
ppo:
  steps_per_env: 24
  num_minibatches: 4
