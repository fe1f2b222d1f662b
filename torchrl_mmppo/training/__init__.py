"""The two-stage training recipe: typed configs, the stage trainer, checkpoints, distributed helpers, reports."""
from torchrl_mmppo._lazy import lazy_exports

_EXPORTS = {
    "ConfigError": ".config",
    "TrainConfig": ".config",
    "StageConfig": ".config",
    "EnvConfig": ".config",
    "NetworkConfig": ".config",
    "PPOConfig": ".config",
    "TeacherConfig": ".config",
    "AMPConfig": ".config",
    "RNDConfig": ".config",
    "SymmetryConfig": ".config",
    "RunConfig": ".config",
    "make_config": ".config",
    "load_config": ".config",
    "StageTrainer": ".trainer",
    "RunError": ".trainer",
    "CheckpointManager": ".checkpoint",
    "CheckpointError": ".checkpoint",
    "DistContext": ".distributed",
    "MetricsLogger": ".report",
    "train_run": ".run",
    "evaluate_run": ".run",
    "render_run": ".run",
    "evaluate_checkpoint": ".evaluate",
    "render_checkpoint": ".evaluate",
}
__getattr__, __dir__, __all__ = lazy_exports(__name__, _EXPORTS)
