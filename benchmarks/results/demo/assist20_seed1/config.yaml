preset: quickstart
run:
  seed: 1
  precision: fp32
  device: cpu
  num_threads: 1
  update_threads: 1
  checkpoint_interval: 25
  keep_checkpoints: 3
  eval_episodes: 1
  eval_max_steps: null
  render: true
  render_steps: 90
  progress: false
  stages:
  - 1
  - 2
network:
  backbone: mlp
  actor_kwargs: {}
  critic_kwargs: {}
stage1:
  iterations: 10
  fixed_base: true
  env:
    num_envs: 256
    clips:
    - CMU_016_27
    - CMU_016_30
    - CMU_016_26
    - CMU_016_28
    eval_clips:
    - CMU_016_26
    - CMU_016_28
    motions: null
    ref_steps: 5
    history: 1
    no_ref_fraction: 0.0
    termination_error_threshold: 0.3
    action_mode: reference_residual
    action_scale: 1.0
    reward_weights: {}
    nthread: 1
    backend: mujoco
    physics_profile: fast
    kwargs:
      fixed_base_lift: 0.0
  ppo:
    steps_per_env: 32
    num_epochs: 5
    num_minibatches: 4
    gamma: 0.95
    lmbda: 0.95
    reward_scale: 0.1
    clip_epsilon: 0.2
    clip_value: true
    entropy_coeff: 0.0
    critic_coeff: 1.0
    loss_critic_type: l2
    normalize_advantage: true
    lr: 0.0003
    schedule: fixed
    desired_kl: 0.01
    adaptive_decide: minibatch
    min_lr: 0.0001
    max_lr: 0.01
    max_grad_norm: 1.0
  teacher:
    enabled: false
    teacher_coef: 0.9
    teacher_coef_range:
    - 0.1
    - 0.9
    teacher_coef_decay: 0.98
    teacher_coef_decay_interval: 1
    teacher_loss_coef: 1.0
    teacher_loss_coef_range:
    - 0.05
    - 1.0
    teacher_loss_coef_decay: 0.98
    teacher_loss_coef_decay_interval: 1
    teacher_loss_coef_direction: decay
    teacher_coef_mode: kl
    teacher_supervising_intervals: 0
    teacher_updating_intervals: 0
    teacher_apply_interval: 5
    teacher_update_interval: 1
    teacher_lr: 0.0005
    max_grad_norm: 1.0
    lora_r: 8
    lora_alpha: 16.0
    lora_dropout: 0.0
  amp:
    enabled: false
    loss_type: lsgan
    gradient_penalty_coeff: null
    style_weight: 0.5
    reward_scale: 1.0
    mix: interpolate
    lr: 0.001
    update_interval: 1
    pretrain_steps: 0
    num_minibatches: 4
    hidden_sizes:
    - 256
    - 256
  rnd:
    enabled: false
    weight: 0.5
    weight_schedule: constant
    final_weight: 0.0
    schedule_steps: 100000
    lr: 0.001
  symmetry:
    augment: false
    mirror_loss_coeff: 0.0
  curriculum:
    enabled: true
    bin_frames: 30
    lead_frames: 15
    uniform_mix: 0.5
    decay: 0.95
    termination_start: null
    termination_iterations: 0
  assist:
    enabled: false
    gains: null
    start: 1.0
    decay_iterations: 100
  normalizer_handoff_weight: 1.0
  critic_handoff: true
stage2:
  iterations: 140
  fixed_base: false
  env:
    num_envs: 256
    clips:
    - CMU_016_27
    - CMU_016_30
    - CMU_016_26
    - CMU_016_28
    eval_clips:
    - CMU_016_26
    - CMU_016_28
    motions: null
    ref_steps: 5
    history: 1
    no_ref_fraction: 0.0
    termination_error_threshold: 0.3
    action_mode: reference_residual
    action_scale: 1.0
    reward_weights: {}
    nthread: 1
    backend: mujoco
    physics_profile: fast
    kwargs: {}
  ppo:
    steps_per_env: 32
    num_epochs: 5
    num_minibatches: 4
    gamma: 0.95
    lmbda: 0.95
    reward_scale: 0.1
    clip_epsilon: 0.2
    clip_value: true
    entropy_coeff: 0.0
    critic_coeff: 1.0
    loss_critic_type: l2
    normalize_advantage: true
    lr: 0.0003
    schedule: fixed
    desired_kl: 0.01
    adaptive_decide: minibatch
    min_lr: 0.0001
    max_lr: 0.01
    max_grad_norm: 1.0
  teacher:
    enabled: true
    teacher_coef: 0.9
    teacher_coef_range:
    - 0.1
    - 0.9
    teacher_coef_decay: 0.98
    teacher_coef_decay_interval: 1
    teacher_loss_coef: 1.0
    teacher_loss_coef_range:
    - 0.0
    - 1.0
    teacher_loss_coef_decay: 0.98
    teacher_loss_coef_decay_interval: 1
    teacher_loss_coef_direction: decay
    teacher_coef_mode: kl
    teacher_supervising_intervals: 0
    teacher_updating_intervals: 0
    teacher_apply_interval: 5
    teacher_update_interval: 1
    teacher_lr: 0.0005
    max_grad_norm: 1.0
    lora_r: 8
    lora_alpha: 16.0
    lora_dropout: 0.0
  amp:
    enabled: false
    loss_type: lsgan
    gradient_penalty_coeff: null
    style_weight: 0.5
    reward_scale: 1.0
    mix: interpolate
    lr: 0.001
    update_interval: 1
    pretrain_steps: 0
    num_minibatches: 4
    hidden_sizes:
    - 256
    - 256
  rnd:
    enabled: false
    weight: 0.5
    weight_schedule: constant
    final_weight: 0.0
    schedule_steps: 100000
    lr: 0.001
  symmetry:
    augment: false
    mirror_loss_coeff: 0.0
  curriculum:
    enabled: true
    bin_frames: 30
    lead_frames: 15
    uniform_mix: 0.5
    decay: 0.95
    termination_start: null
    termination_iterations: 0
  assist:
    enabled: true
    gains: null
    start: 1.0
    decay_iterations: 20
  normalizer_handoff_weight: 1.0
  critic_handoff: true
