"""The two-stage training recipe: typed configs, the stage trainer, checkpoints, distributed helpers, reports."""
import importlib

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
__all__ = sorted(_EXPORTS)


def __getattr__(name):
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name], __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__():
    return __all__
