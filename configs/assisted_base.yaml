# Stage 2 on the assisted floating base: a PD wrench on the root toward the reference (the env's
# default gains), its scale falling linearly from 1 to 0 over stage 2's first 100 iterations, so the
# stage-1 teacher stays relevant while balance is learned. Evaluation runs without it.
#   python -m torchrl_mmppo train --config configs/assisted_base.yaml
stage2:
  assist:
    enabled: true
    gains: null        # [kp, kd, kp_rot, kd_rot]; null: default_root_assist_gains (2 Hz, dampings capped)
    start: 1.0
    decay_iterations: 100
