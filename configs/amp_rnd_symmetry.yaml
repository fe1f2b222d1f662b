# Stage 2 with every add-on: AMP style reward, RND bonus, symmetry augmentation and mirror loss.
#   python -m torchrl_mmppo train --config configs/amp_rnd_symmetry.yaml
stage2:
  amp:
    enabled: true
    mix: interpolate
    style_weight: 0.3
    hidden_sizes: [256, 128]
  rnd:
    enabled: true
    weight: 0.2
    weight_schedule: linear
    final_weight: 0.0
    schedule_steps: 200000
  symmetry:
    augment: true
    mirror_loss_coeff: 0.1
