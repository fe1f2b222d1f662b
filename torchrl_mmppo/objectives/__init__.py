"""Losses: MMPPOLoss (PPO + imitation), DAggerLoRALoss, AMPLoss, and the seed's SmoothL2Loss / L2Loss."""
import importlib

_EXPORTS = {
    "MMPPOLoss": ".mmppo",
    "SmoothL2Loss": ".mmppo",
    "L2Loss": ".mmppo",
    "DAggerLoRALoss": ".dagger",
    "AMPLoss": ".amp",
    "style_reward": ".amp",
    "gaussian_loc_scale": ".utils",
}
__all__ = sorted(_EXPORTS)


def __getattr__(name):
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name], __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__():
    return __all__
