"""The typed sections of a stage's configuration, one dataclass per component (env, network, PPO,
DAgger teacher, AMP, RND, symmetry, curriculum, root assist). Every field is documented where it is declared;
each ``validate(path)`` raises :class:`~torchrl_mmppo.training.overrides.ConfigError` naming the
dotted key, with the valid values the components themselves define. :mod:`torchrl_mmppo.training.config`
assembles them into a :class:`~torchrl_mmppo.training.config.TrainConfig` (and re-exports them).

Example:
    >>> PPOConfig().validate("stage1.ppo")
    >>> try:
    ...     PPOConfig(schedule="step").validate("stage1.ppo")
    ... except ConfigError as err:
    ...     print(err)
    stage1.ppo.schedule='step': must be one of ['fixed', 'adaptive', 'linear', 'cosine']
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any, Optional

from torchrl_mmppo.schedules import LR_SCHEDULES, TEACHER_LOSS_COEF_DIRECTIONS, AdaptiveKLLR
from torchrl_mmppo.training.overrides import ConfigError
from torchrl_mmppo.training.overrides import check as _check
from torchrl_mmppo.training.overrides import check_choice as _check_choice

__all__ = ["EnvConfig", "NetworkConfig", "PPOConfig", "TeacherConfig", "AMPConfig", "RNDConfig", "SymmetryConfig",
           "CurriculumConfig", "RootAssistConfig"]


@dataclass
class EnvConfig:
    """Settings of :class:`~torchrl_mmppo.envs.HumanoidMimicEnv` (``fixed_base`` is set by the stage)."""

    num_envs: int = 32
    """Humanoids simulated in one batched env (per process)."""
    clips: Optional[list[str]] = None
    """Clip ids of the bundled CMU library to imitate; ``None`` = every bundled walking clip
    (``python -m torchrl_mmppo clips`` lists them)."""
    eval_clips: Optional[list[str]] = None
    """Held-out clips: removed from the training clips and evaluated separately at the end of the
    stage (``None``: no held-out split). E.g. ``--set env.eval_clips=[CMU_016_22]``."""
    motions: Optional[str] = None
    """Motion data instead of the bundled clips: a dm_control HDF5 file (``.h5``), a joint trajectory
    (``.npz``), an EPMOCAP1 file (``.bin``) or a folder of them (docs/data.md, "Your own clips");
    ``env.clips`` / ``env.eval_clips`` then name its clips. The run records each file's sha256."""
    ref_steps: int = 5
    """Future reference frames K in the reference observation."""
    history: int = 1
    """Observation history length H (1 = no history)."""
    no_ref_fraction: float = 0.0
    """Fraction of episodes without a reference (``ref_mask`` False)."""
    termination_error_threshold: float = 0.3
    """Episode terminates when the comic tracking error exceeds this (dm_control: 0.3)."""
    action_mode: str = "reference_residual"
    """What the policy's action means (:mod:`torchrl_mmppo.transforms.action_modes`):
    ``"reference_residual"``: ``s * a + pose_to_action(q_ref[t+1])``, a residual around the action holding the
    next reference pose; ``"default_offset"``: ``s * a + pose_to_action(q_default)``, joint targets around a fixed
    standing pose (Isaac Lab's convention); ``"absolute"``: ``a``, the env's raw action. Replaces the old
    ``residual_actions`` (true = ``reference_residual``, false = ``absolute``), still accepted as an alias."""
    action_scale: float = 1.0
    """``s`` of ``reference_residual`` and ``default_offset`` (unused by ``absolute``). Replaces ``residual_scale``
    (an alias)."""
    reward_weights: dict[str, float] = field(default_factory=dict)
    """``RewardWeights`` fields (``comic``, ``alive``, ``energy``, ``action_rate``); unset ones keep the env's defaults."""
    nthread: int = 2
    """Threads of the env's physics thread pool."""
    backend: str = "mujoco"
    """Physics backend: ``"mujoco"`` (``mujoco.batch``, CPU, float64) or ``"warp"`` (MuJoCo Warp, float32,
    extra ``gpu``), which runs on ``run.device`` so that physics, task, networks and buffers share it."""
    physics_profile: str = "dm_control"
    """Solver options of the physics (``envs/physics/profiles.py``): ``"dm_control"``, ``"fast"`` (mjlab's
    tracking settings), ``"fast_noself"`` (``"fast"`` without self-collision). Fixed for a run: ``--resume``
    refuses a change."""
    kwargs: dict[str, Any] = field(default_factory=dict)
    """Further keyword arguments passed verbatim to the env (e.g. ``fixed_base_lift``, ``min_steps``)."""

    def validate(self, path: str) -> None:
        _check(self.num_envs >= 1, f"{path}.num_envs", self.num_envs, "must be >= 1")
        _check(self.ref_steps >= 1, f"{path}.ref_steps", self.ref_steps, "must be >= 1")
        _check(self.history >= 1, f"{path}.history", self.history, "must be >= 1")
        _check(0.0 <= self.no_ref_fraction <= 1.0, f"{path}.no_ref_fraction", self.no_ref_fraction, "must be in [0, 1]")
        _check(self.termination_error_threshold > 0, f"{path}.termination_error_threshold",
               self.termination_error_threshold, "must be > 0")
        _check(self.nthread >= 1, f"{path}.nthread", self.nthread, "must be >= 1")
        from torchrl_mmppo.envs.physics import BACKENDS

        _check_choice(self.backend, BACKENDS, f"{path}.backend")
        from torchrl_mmppo.envs.physics.profiles import PHYSICS_PROFILES
        from torchrl_mmppo.transforms.action_modes import ACTION_MODES

        _check_choice(self.physics_profile, PHYSICS_PROFILES, f"{path}.physics_profile")
        _check_choice(self.action_mode, ACTION_MODES, f"{path}.action_mode")
        _check(self.action_scale > 0, f"{path}.action_scale", self.action_scale, "must be > 0")
        _check(self.motions is None or (isinstance(self.motions, str) and bool(self.motions)), f"{path}.motions",
               self.motions, "must be the path of a motion file or folder, or None (the bundled clips)")
        if self.eval_clips is not None:
            _check(len(self.eval_clips) >= 1, f"{path}.eval_clips", self.eval_clips, "must name at least one clip or be None")
            left = [c for c in (self.clips or []) if c not in self.eval_clips]
            _check(self.clips is None or bool(left), f"{path}.eval_clips", self.eval_clips,
                   f"holds out every training clip of {path}.clips={self.clips}: keep at least one to train on")
        assist_keys = sorted(k for k in self.kwargs if k.startswith("root_assist"))
        _check(not assist_keys, f"{path}.kwargs", self.kwargs,
               f"sets {assist_keys}: configure the root assist in the stage's assist section (assist.enabled, assist.gains)")
        from torchrl_mmppo.envs.humanoid_mimic import RewardWeights

        known = tuple(f.name for f in dataclasses.fields(RewardWeights))
        for name in self.reward_weights:
            _check(name in known, f"{path}.reward_weights", self.reward_weights, f"unknown term {name!r}; known: {list(known)}")


@dataclass
class NetworkConfig:
    """Actor-critic networks (shared by both stages: stage 2 starts from the stage-1 weights)."""

    backbone: str = "mlp"
    """``"mlp"`` (fast on CPU) or ``"transformer"`` (the paper's multi-modal transformer)."""
    actor_kwargs: dict[str, Any] = field(default_factory=dict)
    """Extra keyword arguments of ``make_actor`` (hidden sizes, d_model, layers, ...)."""
    critic_kwargs: dict[str, Any] = field(default_factory=dict)
    """Extra keyword arguments of ``make_critic``."""

    def validate(self, path: str) -> None:
        from torchrl_mmppo.modules.builders import BACKBONES

        _check_choice(self.backbone, BACKBONES, f"{path}.backbone")


@dataclass
class PPOConfig:
    """PPO (``MMPPOLoss``), GAE, mini-batching, optimiser and learning-rate schedule."""

    steps_per_env: int = 32
    """Control steps collected per env per iteration (frames per batch = num_envs * steps_per_env)."""
    num_epochs: int = 5
    """Passes over each batch."""
    num_minibatches: int = 4
    """Mini-batches per epoch."""
    gamma: float = 0.95
    """Discount."""
    lmbda: float = 0.95
    """GAE lambda."""
    reward_scale: float = 0.1
    """Rewards are multiplied by this before GAE (after RND / AMP mixing) so value targets are O(1):
    with per-step rewards ~0.5 and gamma 0.95 unscaled targets are ~10, which the critic's Adam
    steps need thousands of updates to reach. Logged rewards are unscaled."""
    clip_epsilon: float = 0.2
    """PPO ratio clip (and value clip)."""
    clip_value: bool = True
    """Clip the value loss around the old value."""
    entropy_coeff: float = 0.0
    """Entropy bonus weight."""
    critic_coeff: float = 1.0
    """Value loss weight."""
    loss_critic_type: str = "l2"
    """Value loss: ``"l2"`` (rsl_rl's squared error, the recipe's), ``"l1"`` or ``"smooth_l1"`` (TorchRL's default)."""
    normalize_advantage: bool = True
    """Normalise advantages over the whole batch after GAE (per-mini-batch normalisation is off)."""
    lr: float = 3e-4
    """Initial learning rate of the actor-critic optimiser (Adam)."""
    schedule: str = "fixed"
    """``"fixed"``, ``"adaptive"`` (KL rule), ``"linear"`` or ``"cosine"`` (over the stage's iterations).
    Fixed by default: with 56 action dims and 5 epochs x 4 mini-batches an update that learns ends
    at a KL of 0.02-0.07 to the behaviour policy, so rsl_rl's rule with its 0.01 target only ever
    lowers the lr (``benchmarks/kl_within_update.py``; ``benchmarks/README.md``)."""
    desired_kl: float = 0.01
    """Target KL of the adaptive schedule (the KL is summed over the action dims)."""
    adaptive_decide: str = "minibatch"
    """When the adaptive schedule decides: ``"minibatch"`` (rsl_rl's rule: the lr climbs during each
    update and falls back at its end) or ``"iteration"`` (once per update, from its last KL)."""
    min_lr: float = 1e-4
    """Floor of the adaptive schedule (and end value of linear/cosine)."""
    max_lr: float = 1e-2
    """Cap of the adaptive schedule."""
    max_grad_norm: float = 1.0
    """Gradient-norm clip of the actor-critic update."""

    def validate(self, path: str) -> None:
        for name in ("steps_per_env", "num_epochs", "num_minibatches"):
            _check(getattr(self, name) >= 1, f"{path}.{name}", getattr(self, name), "must be >= 1")
        _check(0.0 < self.gamma <= 1.0, f"{path}.gamma", self.gamma, "must be in (0, 1]")
        _check(0.0 <= self.lmbda <= 1.0, f"{path}.lmbda", self.lmbda, "must be in [0, 1]")
        _check(self.reward_scale > 0, f"{path}.reward_scale", self.reward_scale, "must be > 0")
        _check(0.0 < self.clip_epsilon < 1.0, f"{path}.clip_epsilon", self.clip_epsilon, "must be in (0, 1)")
        _check(self.entropy_coeff >= 0, f"{path}.entropy_coeff", self.entropy_coeff, "must be >= 0")
        _check(self.critic_coeff >= 0, f"{path}.critic_coeff", self.critic_coeff, "must be >= 0")
        _check(self.loss_critic_type in ("l1", "l2", "smooth_l1"), f"{path}.loss_critic_type", self.loss_critic_type,
               "must be one of ['l1', 'l2', 'smooth_l1']")
        _check(self.lr > 0, f"{path}.lr", self.lr, "must be > 0")
        _check_choice(self.schedule, LR_SCHEDULES, f"{path}.schedule")
        _check(self.desired_kl > 0, f"{path}.desired_kl", self.desired_kl, "must be > 0")
        _check_choice(self.adaptive_decide, AdaptiveKLLR.DECISIONS, f"{path}.adaptive_decide")
        _check(self.max_lr > 0, f"{path}.max_lr", self.max_lr, "must be > 0")
        _check(0 < self.min_lr <= self.max_lr, f"{path}.min_lr", self.min_lr, f"must be in (0, max_lr={self.max_lr}]")
        if self.schedule == "adaptive":
            _check(self.min_lr <= self.lr <= self.max_lr, f"{path}.lr", self.lr,
                   f"must be in [min_lr={self.min_lr}, max_lr={self.max_lr}] for the adaptive schedule")
        _check(self.max_grad_norm > 0, f"{path}.max_grad_norm", self.max_grad_norm, "must be > 0")


@dataclass
class TeacherConfig:
    """The DAgger teacher of stage 2 (spec sections 3-5); ``enabled=False`` is plain PPO (stage 1)."""

    enabled: bool = False
    """Train with the LoRA DAgger network (needs a stage-1 actor)."""
    teacher_coef: float = 0.9
    """Initial rho: the DAgger target is ``rho * mu_D + (1 - rho) * mu_S``."""
    teacher_coef_range: tuple[float, float] = (0.1, 0.9)
    """(rho_min, rho_max) of the linear anneal."""
    teacher_coef_decay: Optional[float] = 0.98
    """Anneal factor d: every interval, ``rho -= (1 - d) * (rho_max - rho_min)``; ``None``: constant rho."""
    teacher_coef_decay_interval: int = 1
    """Iterations between rho anneal steps."""
    teacher_loss_coef: float = 1.0
    """Initial lambda_I, the weight of the imitation loss."""
    teacher_loss_coef_range: tuple[float, float] = (0.05, 1.0)
    """(lambda_min, lambda_max)."""
    teacher_loss_coef_decay: Optional[float] = 0.98
    """Decay factor of lambda_I per interval; ``None``: constant lambda_I."""
    teacher_loss_coef_decay_interval: int = 1
    """Iterations between lambda_I decay steps."""
    teacher_loss_coef_direction: str = "decay"
    """``"decay"``: ``lambda <- max(min, lambda * d)``; ``"increase"``: linear growth toward the max."""
    teacher_coef_mode: str = "kl"
    """Imitation loss: ``kl``, ``original_kl``, ``norm``, ``mse`` or ``huber``."""
    teacher_supervising_intervals: int = 0
    """No imitation term for iterations k < this."""
    teacher_updating_intervals: int = 0
    """No DAgger update for iterations k < this."""
    teacher_apply_interval: int = 5
    """Imitation applies on iterations with (k + 1) % this == 0."""
    teacher_update_interval: int = 1
    """DAgger update on iterations with (k + 1) % this == 0."""
    teacher_lr: float = 5e-4
    """AdamW learning rate of the LoRA parameters."""
    max_grad_norm: float = 1.0
    """Gradient-norm clip of the DAgger update."""
    lora_r: int = 8
    """LoRA rank."""
    lora_alpha: float = 16.0
    """LoRA alpha (scaling alpha / r)."""
    lora_dropout: float = 0.0
    """LoRA dropout (0 keeps rollouts and updates on the same function)."""

    def validate(self, path: str) -> None:
        lo, hi = self.teacher_coef_range
        _check(0.0 <= lo <= hi <= 1.0, f"{path}.teacher_coef_range", self.teacher_coef_range,
               "must satisfy 0 <= min <= max <= 1")
        _check(lo <= self.teacher_coef <= hi, f"{path}.teacher_coef", self.teacher_coef,
               f"must be in teacher_coef_range {self.teacher_coef_range}")
        lo, hi = self.teacher_loss_coef_range
        _check(0.0 <= lo <= hi, f"{path}.teacher_loss_coef_range", self.teacher_loss_coef_range,
               "must satisfy 0 <= min <= max")
        _check(lo <= self.teacher_loss_coef <= hi, f"{path}.teacher_loss_coef", self.teacher_loss_coef,
               f"must be in teacher_loss_coef_range {self.teacher_loss_coef_range}")
        for name in ("teacher_coef_decay", "teacher_loss_coef_decay"):
            value = getattr(self, name)
            _check(value is None or 0.0 <= value <= 1.0, f"{path}.{name}", value, "must be in [0, 1] or None")
        from torchrl_mmppo.objectives.mmppo import TEACHER_COEF_MODES

        _check_choice(self.teacher_loss_coef_direction, TEACHER_LOSS_COEF_DIRECTIONS, f"{path}.teacher_loss_coef_direction")
        _check_choice(self.teacher_coef_mode, TEACHER_COEF_MODES, f"{path}.teacher_coef_mode")
        for name in ("teacher_coef_decay_interval", "teacher_loss_coef_decay_interval", "teacher_apply_interval",
                     "teacher_update_interval", "lora_r"):
            _check(getattr(self, name) >= 1, f"{path}.{name}", getattr(self, name), "must be >= 1")
        for name in ("teacher_supervising_intervals", "teacher_updating_intervals"):
            _check(getattr(self, name) >= 0, f"{path}.{name}", getattr(self, name), "must be >= 0")
        _check(self.teacher_lr > 0, f"{path}.teacher_lr", self.teacher_lr, "must be > 0")
        _check(self.max_grad_norm > 0, f"{path}.max_grad_norm", self.max_grad_norm, "must be > 0")
        _check(0.0 <= self.lora_dropout < 1.0, f"{path}.lora_dropout", self.lora_dropout, "must be in [0, 1)")
        _check(self.lora_alpha > 0, f"{path}.lora_alpha", self.lora_alpha, "must be > 0")


@dataclass
class AMPConfig:
    """Adversarial motion prior (spec section 6): a discriminator and a style reward mixed before GAE."""

    enabled: bool = False
    """Add the AMP style reward."""
    loss_type: str = "lsgan"
    """``"lsgan"`` or ``"bce"``."""
    gradient_penalty_coeff: Optional[float] = None
    """Weight of the expert gradient penalty; ``None``: 10 for lsgan, 5 for bce."""
    style_weight: float = 0.5
    """``mix="interpolate"``: ``r = (1 - w) r_task + w r_style``."""
    reward_scale: float = 1.0
    """``mix="add"``: ``r = r_task + scale * r_style``."""
    mix: str = "interpolate"
    """How the style reward enters the reward: ``"interpolate"`` or ``"add"``."""
    lr: float = 1e-3
    """Adam learning rate of the discriminator."""
    update_interval: int = 1
    """Train the discriminator every this many iterations."""
    pretrain_steps: int = 0
    """Always train the discriminator for iterations k < this."""
    num_minibatches: int = 4
    """Discriminator mini-batches per update."""
    hidden_sizes: tuple[int, ...] = (256, 256)
    """Discriminator MLP hidden sizes."""

    def validate(self, path: str) -> None:
        from torchrl_mmppo.objectives.amp import LOSS_TYPES

        _check_choice(self.loss_type, LOSS_TYPES, f"{path}.loss_type")
        _check(self.gradient_penalty_coeff is None or self.gradient_penalty_coeff >= 0,
               f"{path}.gradient_penalty_coeff", self.gradient_penalty_coeff, "must be >= 0 or None")
        _check(0.0 <= self.style_weight <= 1.0, f"{path}.style_weight", self.style_weight, "must be in [0, 1]")
        _check(self.reward_scale >= 0, f"{path}.reward_scale", self.reward_scale, "must be >= 0")
        from torchrl_mmppo.transforms.amp_reward import MIXING_MODES

        _check_choice(self.mix, [m for m in MIXING_MODES if m is not None], f"{path}.mix")
        _check(self.lr > 0, f"{path}.lr", self.lr, "must be > 0")
        for name in ("update_interval", "num_minibatches"):
            _check(getattr(self, name) >= 1, f"{path}.{name}", getattr(self, name), "must be >= 1")
        _check(self.pretrain_steps >= 0, f"{path}.pretrain_steps", self.pretrain_steps, "must be >= 0")


@dataclass
class RNDConfig:
    """Random network distillation (spec section 7): an intrinsic reward added before GAE."""

    enabled: bool = False
    """Add the RND intrinsic reward."""
    weight: float = 0.5
    """Initial weight of the intrinsic reward."""
    weight_schedule: str = "constant"
    """``"constant"``, ``"step"`` or ``"linear"`` (over env steps)."""
    final_weight: float = 0.0
    """Weight reached by the step/linear schedules."""
    schedule_steps: int = 100_000
    """Env steps at which the step schedule switches / the linear schedule ends."""
    lr: float = 1e-3
    """Adam learning rate of the predictor."""

    def validate(self, path: str) -> None:
        _check(self.weight >= 0, f"{path}.weight", self.weight, "must be >= 0")
        _check(self.final_weight >= 0, f"{path}.final_weight", self.final_weight, "must be >= 0")
        from torchrl_mmppo.transforms.rnd import WEIGHT_SCHEDULES

        _check_choice(self.weight_schedule, WEIGHT_SCHEDULES, f"{path}.weight_schedule")
        _check(self.schedule_steps >= 1, f"{path}.schedule_steps", self.schedule_steps, "must be >= 1")
        _check(self.lr > 0, f"{path}.lr", self.lr, "must be > 0")


@dataclass
class SymmetryConfig:
    """Left/right symmetry (spec section 8)."""

    augment: bool = False
    """Double every mini-batch with its mirrored copy (``SymmetryAugment``)."""
    mirror_loss_coeff: float = 0.0
    """Weight of the equivariance mirror loss in ``MMPPOLoss`` (0 = off)."""

    def validate(self, path: str) -> None:
        _check(self.mirror_loss_coeff >= 0, f"{path}.mirror_loss_coeff", self.mirror_loss_coeff, "must be >= 0")


@dataclass
class CurriculumConfig:
    """Where episodes start and when they end, adapted during the stage (:mod:`torchrl_mmppo.training.curriculum`)."""

    enabled: bool = False
    """Start episodes more often where the policy recently fell (``FailureCurriculum``)."""
    bin_frames: int = 30
    """Start frames per curriculum bin (30 = 1 s of a clip)."""
    lead_frames: int = 15
    """A fall at frame f counts for the start bin of frame f - lead_frames."""
    uniform_mix: float = 0.5
    """Share of starts kept uniform over every clip's valid starts (1 = no curriculum)."""
    decay: float = 0.95
    """Decay of the fall counts per iteration."""
    termination_start: Optional[float] = None
    """Termination threshold at the stage's first iteration, tightened linearly to
    ``env.termination_error_threshold``; ``None``: the env's threshold throughout."""
    termination_iterations: int = 0
    """Iterations over which the threshold goes from ``termination_start`` to the env's."""

    def validate(self, path: str) -> None:
        _check(self.bin_frames >= 1, f"{path}.bin_frames", self.bin_frames, "must be >= 1")
        _check(self.lead_frames >= 0, f"{path}.lead_frames", self.lead_frames, "must be >= 0")
        _check(0.0 < self.uniform_mix <= 1.0, f"{path}.uniform_mix", self.uniform_mix, "must be in (0, 1]")
        _check(0.0 < self.decay <= 1.0, f"{path}.decay", self.decay, "must be in (0, 1]")
        _check(self.termination_start is None or (math.isfinite(self.termination_start) and self.termination_start > 0),
               f"{path}.termination_start", self.termination_start, "must be a positive number or None")
        _check(self.termination_iterations >= 0, f"{path}.termination_iterations", self.termination_iterations,
               "must be >= 0")


@dataclass
class RootAssistConfig:
    """The assisted floating base (:mod:`torchrl_mmppo.envs.root_assist`): a PD wrench on the root toward the
    reference, its scale decaying linearly to 0 over the stage (full-physics stages only; evaluation runs without it).

    Example:
        >>> a = RootAssistConfig(enabled=True, start=1.0, decay_iterations=4)
        >>> [a.scale(k) for k in range(6)]
        [1.0, 0.75, 0.5, 0.25, 0.0, 0.0]
        >>> RootAssistConfig().scale(0)  # disabled
        0.0
    """

    enabled: bool = False
    """Apply the root assist on this stage (``env.root_assist_scale`` set before every iteration's collection)."""
    gains: Optional[list[float]] = None
    """``[kp, kd, kp_rot, kd_rot]`` at scale 1 (N/m, N s/m, N m/rad, N m s/rad); ``None``: the env's defaults
    (``default_root_assist_gains``: 2 Hz for the walker's mass and inertia, dampings capped for stability)."""
    start: float = 1.0
    """Scale at the stage's first iteration, in [0, 1]."""
    decay_iterations: int = 100
    """Iterations over which the scale falls linearly from ``start`` to 0 (``start * max(0, 1 - k / decay_iterations)``
    on iteration ``k``), then stays 0."""

    def scale(self, iteration: int) -> float:
        """The assist's scale on iteration ``iteration`` (0 when disabled): derived from the iteration, so a
        resumed run applies the same scales as an uninterrupted one."""
        if not self.enabled:
            return 0.0
        return float(self.start) * max(0.0, 1.0 - int(iteration) / self.decay_iterations)

    def validate(self, path: str) -> None:
        _check(0.0 <= self.start <= 1.0, f"{path}.start", self.start, "must be in [0, 1]")
        _check(self.decay_iterations >= 1, f"{path}.decay_iterations", self.decay_iterations, "must be >= 1")
        if self.gains is not None:
            from torchrl_mmppo.envs.root_assist import check_root_assist_gains

            try:
                check_root_assist_gains(self.gains)
            except ValueError:
                _check(False, f"{path}.gains", self.gains, "must be None or 4 finite numbers >= 0 [kp, kd, kp_rot, kd_rot]")
