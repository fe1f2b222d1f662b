"""Typed configuration of the two-stage DAgger-MMPPO recipe: one dataclass per component, plus presets.

A :class:`TrainConfig` holds the run settings (:class:`RunConfig`), the network (:class:`NetworkConfig`)
and one :class:`StageConfig` per stage; a stage holds the environment, PPO, teacher (DAgger), AMP,
RND, symmetry and curriculum settings (their sections live in :mod:`torchrl_mmppo.training.sections`
and are re-exported here). Every field is documented where it is declared. The dotted-override
machinery is :mod:`torchrl_mmppo.training.overrides`; this module keeps the presets and the YAML I/O.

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

import copy
import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Optional

import yaml

from torchrl_mmppo.training.overrides import ConfigError, flatten, is_config, rename_legacy_keys, set_dotted, yaml_problem
from torchrl_mmppo.training.overrides import check as _check
from torchrl_mmppo.training.overrides import check_choice as _check_choice
from torchrl_mmppo.training.sections import (
    AMPConfig,
    CurriculumConfig,
    EnvConfig,
    NetworkConfig,
    PPOConfig,
    RNDConfig,
    RootAssistConfig,
    SymmetryConfig,
    TeacherConfig,
)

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
    "RootAssistConfig",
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
    assist: RootAssistConfig = field(default_factory=RootAssistConfig)
    normalizer_handoff_weight: float = 1.0
    """A stage started from a stage-1 checkpoint (stage 2) starts its observation normaliser from stage 1's
    statistics, their observation count multiplied by this (in [0, 1]): 1 keeps them worth all of stage 1's
    frames, so for a long time they outweigh the new stage's data (under full physics the reference root
    position spreads up to 10x wider than on the fixed base, the root angular velocity up to 8x); 0.01
    lets stage 2's own statistics take over after about 1% of stage 1's frames; 0 starts them afresh
    from stage 2's first step."""

    critic_handoff: bool = True
    """A stage started from a stage-1 checkpoint (stage 2) starts its critic from stage 1's (``True``) or from
    a fresh initialisation (``False``; the actor, the normaliser and the DAgger network still come from stage 1).
    Stage 1's critic learned the values of a fixed base that never falls; under full physics episodes end
    within ~2 s, so its first stage-2 estimates are too high for every state."""

    def validate(self, path: str) -> None:
        _check(self.iterations >= 1, f"{path}.iterations", self.iterations, "must be >= 1")
        _check(0.0 <= self.normalizer_handoff_weight <= 1.0, f"{path}.normalizer_handoff_weight",
               self.normalizer_handoff_weight, "must be in [0, 1]")
        for name in ("env", "ppo", "teacher", "amp", "rnd", "symmetry", "curriculum", "assist"):
            getattr(self, name).validate(f"{path}.{name}")
        _check(not (self.assist.enabled and self.fixed_base), f"{path}.assist.enabled", self.assist.enabled,
               f"the root assist acts on the floating base, but {path}.fixed_base=true holds the root on the reference: "
               f"set {path}.assist.enabled=false (or {path}.fixed_base=false)")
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


# the demo's clips: the two shortest bundled walks (1.95 s and 2.13 s) to train on, the next two held out
DEMO_CLIPS = ("CMU_016_27", "CMU_016_30")
DEMO_HELD_OUT = ("CMU_016_26", "CMU_016_28")


def _quickstart() -> TrainConfig:
    """The main job (``make demo``): two-stage DAgger-MMPPO on the two shortest bundled walks, <= 15 min on 2 CPU cores.

    What it can learn in its budget rather than 36 clips it cannot: the two shortest walks, with the next
    two held out and evaluated apart. 256 humanoids x 32 steps per iteration, the ``fast`` physics profile
    (mjlab's solver settings), a fixed lr of 3e-4 and the failure curriculum. The hand-off is the best
    measured one (``benchmarks/README.md``): a short stage 1 with the root held at the reference height
    (feet on the floor), then stage 2 on the assisted floating base (the assist fading out over 20
    iterations) with the imitation weight lambda_I decaying to 0. 10 + 140 iterations, 1.23M frames.
    """
    cfg = TrainConfig(preset="quickstart")
    cfg.run.checkpoint_interval = 25
    cfg.stage1.iterations = 10
    cfg.stage2.iterations = 140
    for stage in (cfg.stage1, cfg.stage2):
        stage.env.clips = list(DEMO_CLIPS + DEMO_HELD_OUT)
        stage.env.eval_clips = list(DEMO_HELD_OUT)
        stage.env.num_envs = 256
        stage.env.physics_profile = "fast"
        stage.ppo.steps_per_env = 32
        stage.ppo.lr = 3e-4
        stage.ppo.schedule = "fixed"
        stage.curriculum.enabled = True
    cfg.stage1.env.kwargs = {"fixed_base_lift": 0.0}
    cfg.stage2.assist.enabled = True
    cfg.stage2.assist.decay_iterations = 20
    cfg.stage2.teacher.teacher_loss_coef_range = (0.0, 1.0)
    return cfg


def _clips36() -> TrainConfig:
    """The demo until 2026-12-22: both stages (150 + 150 iterations of 64 x 32 frames) on all 36 bundled
    clips, ~8 min on 2 CPU cores; stage 2 falls after ~1.7 s on every clip. The base of the older studies."""
    cfg = TrainConfig(preset="clips36")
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
    """PPO from scratch on full physics tracking the four benchmark walks, <= 2 h on 2 CPU cores (resumable).

    256 humanoids x 32 steps per iteration (the env's most efficient size), a fixed learning rate
    of 3e-4 and the failure curriculum (half of the episodes start where the policy recently fell):
    the recipe study's ``walk`` arm (``benchmarks/recipe_study.py``). Its two seeds, each on one core,
    ended with eval success 1.00 / 0.50 (mean 0.75) and root-relative MPJPE 41 / 64 mm after these
    675 iterations (``benchmarks/README.md``).
    """
    cfg = TrainConfig(preset="walk")
    cfg.run.stages = [2]
    cfg.run.checkpoint_interval = 25
    cfg.run.eval_episodes = 2
    s = cfg.stage2
    s.iterations = 675  # 5.53M frames
    s.teacher.enabled = False
    s.env.clips = list(BENCHMARK_CLIPS)
    s.env.num_envs = 256
    s.ppo.steps_per_env = 32
    s.ppo.schedule = "fixed"
    s.ppo.lr = 3e-4
    s.curriculum.enabled = True  # half the starts where the policy recently fell
    return cfg


PRESETS = {"quickstart": _quickstart, "smoke": _smoke, "walk": _walk, "clips36": _clips36}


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
    for key, value in rename_legacy_keys(flatten(dict(overrides))).items():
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
    """Inverse of :func:`config_to_dict` (validated).

    A key missing from ``data`` takes its preset's value, except the settings whose value before they
    existed is known: a config saved before ``env.physics_profile`` existed ran dm_control's physics
    (whatever its preset uses today), and renamed keys are read under their new names.
    """
    preset = data.get("preset", "quickstart")
    cfg = PRESETS[preset]() if preset in PRESETS else TrainConfig()
    data = copy.deepcopy(data)
    for stage in ("stage1", "stage2"):
        env = data.get(stage, {}).get("env") if isinstance(data.get(stage), dict) else None
        if isinstance(env, dict):
            env.setdefault("physics_profile", "dm_control")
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
