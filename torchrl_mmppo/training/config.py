"""Typed configuration of the two-stage DAgger-MMPPO recipe: one dataclass per component, plus presets.

A :class:`TrainConfig` holds the run settings (:class:`RunConfig`), the network (:class:`NetworkConfig`)
and one :class:`StageConfig` per stage; a stage holds the environment, PPO, teacher (DAgger), AMP,
RND and symmetry settings. Every field is documented where it is declared.

Overrides are dotted keys, from the command line (``--set stage2.ppo.lr=3e-4``) or from a YAML file
with the same nesting. A key that starts with a stage field (``ppo.lr``, ``env.num_envs``,
``iterations``) applies to BOTH stages: ``--set ppo.lr=3e-4`` is ``stage1.ppo.lr`` and
``stage2.ppo.lr``. Values are converted to the field's declared type; an unknown key or an invalid
value raises :class:`ConfigError` naming the key and the value.

Example:
    >>> cfg = make_config("smoke", overrides=["ppo.lr=3e-4", "run.seed=3"])
    >>> cfg.stage1.ppo.lr, cfg.stage2.ppo.lr, cfg.run.seed
    (0.0003, 0.0003, 3)
    >>> try:
    ...     make_config("smoke", overrides=["ppo.clip_epsilon=1.5"])
    ... except ConfigError as err:
    ...     print(err)
    stage1.ppo.clip_epsilon=1.5: must be in (0, 1)
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Optional

import yaml

from torchrl_mmppo.schedules import LR_SCHEDULES, TEACHER_LOSS_COEF_DIRECTIONS, AdaptiveKLLR
from torchrl_mmppo.training.overrides import ConfigError, flatten, is_config, set_dotted, yaml_problem

__all__ = [
    "ConfigError",
    "EnvConfig",
    "NetworkConfig",
    "PPOConfig",
    "TeacherConfig",
    "AMPConfig",
    "RNDConfig",
    "SymmetryConfig",
    "CurriculumConfig",
    "RunConfig",
    "StageConfig",
    "TrainConfig",
    "PRESETS",
    "make_config",
    "apply_overrides",
    "config_to_dict",
    "config_from_dict",
    "save_config",
    "load_config",
    "read_yaml",
]


def _check(ok: bool, path: str, value: Any, what: str) -> None:
    if not ok:
        raise ConfigError(f"{path}={value!r}: {what}")


def _check_choice(value: Any, choices, path: str) -> None:
    """``value`` must be one of ``choices``: the valid values the component itself defines."""
    _check(value in choices, path, value, f"must be one of {list(choices)}")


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
    ref_steps: int = 5
    """Future reference frames K in the reference observation."""
    history: int = 1
    """Observation history length H (1 = no history)."""
    no_ref_fraction: float = 0.0
    """Fraction of episodes without a reference (``ref_mask`` False)."""
    termination_error_threshold: float = 0.3
    """Episode terminates when the comic tracking error exceeds this (dm_control: 0.3)."""
    residual_actions: bool = True
    """The policy outputs a residual around the action holding the next reference pose
    (``ReferenceResidualAction``); False: absolute joint targets, the env's raw action."""
    residual_scale: float = 1.0
    """Scale of the residual action."""
    reward_weights: dict[str, float] = field(default_factory=dict)
    """``RewardWeights`` fields (``comic``, ``alive``, ``energy``, ``action_rate``); unset ones keep the env's defaults."""
    nthread: int = 2
    """Threads of the env's physics thread pool."""
    backend: str = "mujoco"
    """Physics backend: ``"mujoco"`` (``mujoco.batch``, CPU, float64) or ``"warp"`` (MuJoCo Warp, float32,
    extra ``gpu``), which runs on ``run.device`` so that physics, task, networks and buffers share it."""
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
        _check(self.residual_scale > 0, f"{path}.residual_scale", self.residual_scale, "must be > 0")
        if self.eval_clips is not None:
            _check(len(self.eval_clips) >= 1, f"{path}.eval_clips", self.eval_clips, "must name at least one clip or be None")
            left = [c for c in (self.clips or []) if c not in self.eval_clips]
            _check(self.clips is None or bool(left), f"{path}.eval_clips", self.eval_clips,
                   f"holds out every training clip of {path}.clips={self.clips}: keep at least one to train on")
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
class RunConfig:
    """Run-level settings: seeding, precision, checkpoints, reporting."""

    seed: int = 0
    """Base seed; rank r of a multi-process run uses seed + 1000 * r for its env and sampling."""
    precision: str = "fp32"
    """``"fp32"`` or ``"bf16"`` (autocast on forward passes; losses and AMP gradient penalty in fp32)."""
    device: str = "cpu"
    """``"cpu"``, ``"cuda"`` or ``"auto"`` (CUDA where available): networks, collector storage, replay
    buffer, GAE, losses, AMP, RND and symmetry run there; with ``env.backend=warp`` the env too."""
    num_threads: Optional[int] = 1
    """torch intra-op threads (``None``: torch's default). 1 by default: the env's physics runs its
    own thread pool (``env.nthread``), and on a small machine two pools oversubscribe the cores
    (measured on 2 cores: ~1.5 s per quick-start iteration with 1 thread, >10 s with torch's 2)."""
    update_threads: Optional[int] = None
    """torch intra-op threads for the learner phase of each iteration (GAE, losses, optimisers), set
    after collection and reset to ``num_threads`` before the next one: the physics pool is idle
    then, so the update can use every core. ``None``: the cores this process may run on divided by
    the number of ranks. On a machine shared with other busy processes set it to ``num_threads``."""
    checkpoint_interval: int = 10
    """Iterations between checkpoints (the last iteration is always saved). A checkpoint holds the
    episodes in flight too, so a resumed run continues exactly and the interval does not change training."""
    keep_checkpoints: int = 3
    """Checkpoints kept per stage (older ones are deleted)."""
    eval_episodes: int = 1
    """Evaluation episodes per clip at the end of each stage (0: no evaluation). Actions are
    deterministic and every episode of a clip starts at its first frame, so more episodes repeat the
    same one (up to thread-level physics nondeterminism)."""
    eval_max_steps: Optional[int] = None
    """Cap on the length of an evaluation episode (control steps); ``None``: every episode may run to
    its clip's end. An episode cut by the cap before its clip's end does not count as a success."""
    render: bool = True
    """Render a film strip of agent vs reference at the end (skipped with a note if no GL)."""
    render_steps: int = 90
    """Control steps of the rendered episode (3 s at 0.03 s per step)."""
    progress: bool = True
    """Show a tqdm progress bar (rank 0)."""
    stages: list[int] = field(default_factory=lambda: [1, 2])
    """Stages a ``train`` run trains when ``--stage`` is not given: ``[1, 2]`` (DAgger-MMPPO) or
    ``[2]`` (stage 2 alone: PPO from scratch when the teacher is off)."""

    def validate(self, path: str) -> None:
        _check(self.stages in ([1, 2], [1], [2]), f"{path}.stages", self.stages, "must be [1, 2], [1] or [2]")
        from torchrl_mmppo.training.precision import PRECISIONS

        _check_choice(self.precision, PRECISIONS, f"{path}.precision")
        _check(self.device in ("cpu", "cuda", "auto"), f"{path}.device", self.device, "must be one of ['cpu', 'cuda', 'auto']")
        _check(self.num_threads is None or self.num_threads >= 1, f"{path}.num_threads", self.num_threads, "must be >= 1 or None")
        _check(self.update_threads is None or self.update_threads >= 1, f"{path}.update_threads", self.update_threads,
               "must be >= 1 or None")
        _check(self.checkpoint_interval >= 1, f"{path}.checkpoint_interval", self.checkpoint_interval, "must be >= 1")
        _check(self.keep_checkpoints >= 1, f"{path}.keep_checkpoints", self.keep_checkpoints, "must be >= 1")
        _check(self.eval_episodes >= 0, f"{path}.eval_episodes", self.eval_episodes, "must be >= 0")
        _check(self.eval_max_steps is None or self.eval_max_steps >= 1, f"{path}.eval_max_steps", self.eval_max_steps,
               "must be >= 1 or None (to the clip's end)")
        _check(self.render_steps >= 1, f"{path}.render_steps", self.render_steps, "must be >= 1")


@dataclass
class StageConfig:
    """One training stage: its length and every component's settings."""

    iterations: int = 100
    """Learning iterations (collect + update) of this stage."""
    fixed_base: bool = False
    """Stage 1 holds the root fixed in the air with state substitution; stage 2 is full physics."""
    env: EnvConfig = field(default_factory=EnvConfig)
    ppo: PPOConfig = field(default_factory=PPOConfig)
    teacher: TeacherConfig = field(default_factory=TeacherConfig)
    amp: AMPConfig = field(default_factory=AMPConfig)
    rnd: RNDConfig = field(default_factory=RNDConfig)
    symmetry: SymmetryConfig = field(default_factory=SymmetryConfig)
    curriculum: CurriculumConfig = field(default_factory=CurriculumConfig)

    def validate(self, path: str) -> None:
        _check(self.iterations >= 1, f"{path}.iterations", self.iterations, "must be >= 1")
        for name in ("env", "ppo", "teacher", "amp", "rnd", "symmetry", "curriculum"):
            getattr(self, name).validate(f"{path}.{name}")
        frames = self.env.num_envs * self.ppo.steps_per_env
        _check(frames >= self.ppo.num_minibatches, f"{path}.ppo.num_minibatches", self.ppo.num_minibatches,
               f"must be <= frames per batch ({frames} = env.num_envs * ppo.steps_per_env)")


@dataclass
class TrainConfig:
    """The whole recipe: run settings, networks, stage 1 (fixed base, PPO) and stage 2 (DAgger-MMPPO).

    Build one with :func:`make_config` (preset, then YAML, then dotted overrides); a bad value raises
    :class:`ConfigError` naming the field.

    Example:
        >>> cfg = make_config("smoke", overrides=["stage2.ppo.lr=3e-4"])
        >>> cfg.stage2.ppo.lr, cfg.stage1.fixed_base
        (0.0003, True)
    """

    preset: str = "quickstart"
    """Name of the preset this config started from (informational)."""
    run: RunConfig = field(default_factory=RunConfig)
    network: NetworkConfig = field(default_factory=NetworkConfig)
    stage1: StageConfig = field(default_factory=lambda: StageConfig(fixed_base=True))
    stage2: StageConfig = field(default_factory=lambda: StageConfig(teacher=TeacherConfig(enabled=True)))

    def validate(self) -> "TrainConfig":
        _check_finite(self, "")
        self.run.validate("run")
        self.network.validate("network")
        self.stage1.validate("stage1")
        self.stage2.validate("stage2")
        return self

    def stage(self, index: int) -> StageConfig:
        if index not in (1, 2):
            raise ConfigError(f"stage={index!r}: must be 1 or 2")
        return self.stage1 if index == 1 else self.stage2


def _check_finite(obj: Any, path: str) -> None:
    """Every float field (and float in a tuple/list field) of a config tree is finite: ``inf`` and ``nan``
    pass the range checks of the ``validate`` methods (``inf > 0``) but never make a sensible setting."""
    for f in dataclasses.fields(obj):
        value, key = getattr(obj, f.name), f"{path}{f.name}"
        if is_config(value):
            _check_finite(value, key + ".")
            continue
        items = value if isinstance(value, (list, tuple)) else [value]
        for item in items:
            if isinstance(item, float) and not math.isfinite(item):
                raise ConfigError(f"{key}={value!r}: must be a finite number")


def _quickstart() -> TrainConfig:
    """Both stages on the bundled walking clips in ~10-15 min on 2 CPU cores (MLP backbone)."""
    cfg = TrainConfig(preset="quickstart")
    cfg.run.checkpoint_interval = 25
    cfg.stage1.iterations = 150
    cfg.stage2.iterations = 150
    for stage in (cfg.stage1, cfg.stage2):
        stage.env.num_envs = 64
        stage.ppo.steps_per_env = 32
        stage.ppo.lr = 3e-4
        stage.ppo.schedule = "fixed"
    return cfg


def _smoke() -> TrainConfig:
    """Both stages end to end in well under a minute: tiny batches, a few iterations."""
    cfg = TrainConfig(preset="smoke")
    cfg.run.checkpoint_interval = 2
    cfg.run.eval_episodes = 1
    cfg.run.eval_max_steps = 30
    cfg.run.render_steps = 12
    cfg.network.actor_kwargs = {}
    for stage in (cfg.stage1, cfg.stage2):
        stage.iterations = 3
        stage.env.num_envs = 8
        stage.ppo.steps_per_env = 16
        stage.ppo.num_epochs = 2
        stage.ppo.num_minibatches = 2
    cfg.stage2.teacher.teacher_apply_interval = 1
    return cfg


# the learning benchmark's four walks (2.5-4.5 s each), the `walk` preset's clips
BENCHMARK_CLIPS = ("CMU_016_22", "CMU_016_31", "CMU_069_01", "CMU_069_20")


def _walk() -> TrainConfig:
    """PPO from scratch on full physics tracking the four benchmark walks, ~2 h on 2 CPU cores (resumable).

    256 humanoids x 32 steps per iteration (the env's most efficient size) and a fixed learning rate
    of 3e-4: the settings of the recipe study's base arm (``benchmarks/recipe_study.py``), which in a
    first probe tracked 2 of the 4 clips to their end after 3.3M frames. Its 2-hour result is not
    measured yet (``benchmarks/README.md``).
    """
    cfg = TrainConfig(preset="walk")
    cfg.run.stages = [2]
    cfg.run.checkpoint_interval = 25
    cfg.run.eval_episodes = 2
    s = cfg.stage2
    s.iterations = 1100  # 9.0M frames
    s.teacher.enabled = False
    s.env.clips = list(BENCHMARK_CLIPS)
    s.env.num_envs = 256
    s.ppo.steps_per_env = 32
    s.ppo.schedule = "fixed"
    s.ppo.lr = 3e-4
    return cfg


PRESETS = {"quickstart": _quickstart, "smoke": _smoke, "walk": _walk}


def config_to_dict(cfg: Any) -> dict:
    """A plain, YAML-friendly dict (tuples become lists)."""

    def plain(v):
        if is_config(v):
            return {f.name: plain(getattr(v, f.name)) for f in dataclasses.fields(v)}
        if isinstance(v, (list, tuple)):
            return [plain(x) for x in v]
        if isinstance(v, dict):
            return {k: plain(x) for k, x in v.items()}
        return v

    return plain(cfg)


_STAGE_FIELDS = {f.name for f in dataclasses.fields(StageConfig)}


def apply_overrides(cfg: TrainConfig, overrides: dict[str, Any] | list[str]) -> TrainConfig:
    """Apply dotted overrides (a mapping, or ``"key=value"`` strings) in place and validate.

    A key whose first part is a stage field (``ppo``, ``env``, ``iterations``, ...) applies to both stages.
    """
    if isinstance(overrides, (list, tuple)):
        pairs = {}
        for item in overrides:
            if "=" not in item:
                raise ConfigError(f"override {item!r}: expected key=value (e.g. ppo.lr=3e-4)")
            k, v = item.split("=", 1)
            pairs[k.strip()] = v.strip()
        overrides = pairs
    for key, value in flatten(dict(overrides)).items():
        if key.split(".")[0] in _STAGE_FIELDS:
            set_dotted(cfg, f"stage1.{key}", value)
            set_dotted(cfg, f"stage2.{key}", value)
        else:
            set_dotted(cfg, key, value)
    return cfg.validate()


def make_config(preset: str = "quickstart", *, yaml_path: str | Path | None = None,
                overrides: dict[str, Any] | list[str] | None = None) -> TrainConfig:
    """Build a validated config: preset, then the YAML file, then the dotted overrides."""
    if preset not in PRESETS:
        raise ConfigError(f"preset={preset!r}: must be one of {sorted(PRESETS)}")
    cfg = PRESETS[preset]()
    if yaml_path is not None:
        apply_overrides(cfg, read_yaml(yaml_path))
    if overrides:
        apply_overrides(cfg, overrides)
    return cfg.validate()




def read_yaml(path: str | Path) -> dict:
    """The mapping of a YAML config file (clear errors for a missing file or a non-mapping)."""
    path = Path(path)
    if path.is_dir():
        raise ConfigError(f"config file {str(path)!r} is a directory; pass a YAML file (e.g. configs/amp_rnd_symmetry.yaml)")
    if not path.is_file():
        raise ConfigError(f"config file {str(path)!r} does not exist")
    try:
        data = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as err:
        raise ConfigError(f"config file {str(path)!r} is not valid YAML: {yaml_problem(err)}") from err
    except UnicodeDecodeError as err:
        raise ConfigError(f"config file {str(path)!r} is not a text file ({err})") from err
    if not isinstance(data, dict):
        raise ConfigError(f"config file {str(path)!r}: expected a mapping at the top level, got {type(data).__name__}")
    return data


def config_from_dict(data: dict) -> TrainConfig:
    """Inverse of :func:`config_to_dict` (validated)."""
    preset = data.get("preset", "quickstart")
    cfg = PRESETS[preset]() if preset in PRESETS else TrainConfig()
    return apply_overrides(cfg, {k: v for k, v in data.items()})


def save_config(cfg: TrainConfig, path: str | Path) -> None:
    """Write ``cfg`` as YAML, atomically (a crash leaves the previous file or the new one, never a torn one)."""
    from torchrl_mmppo.training.atomic import atomic_write

    atomic_write(path, yaml.safe_dump(config_to_dict(cfg), sort_keys=False))


def load_config(path: str | Path) -> TrainConfig:
    """Load a resolved ``config.yaml`` written by :func:`save_config`.

    Every section must be there: an empty or cut-short file would otherwise fill the missing
    sections from a preset and silently describe another run.
    """
    data = read_yaml(path)
    missing = [f.name for f in dataclasses.fields(TrainConfig) if f.name not in data]
    if missing:
        what = "is empty" if not data else f"lacks the section(s) {missing}"
        raise ConfigError(f"config file {str(path)!r} {what}: not a complete config.yaml written by `train`")
    return config_from_dict(data)
