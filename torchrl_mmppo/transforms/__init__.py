"""Transforms: RNDTransform, SymmetryAugment, StyleRewardTransform (AMP)."""
import importlib

_EXPORTS = {
    "RNDTransform": ".rnd",
    "SymmetryAugment": ".symmetry",
    "StyleRewardTransform": ".amp_reward",
}
__all__ = sorted(_EXPORTS)


def __getattr__(name):
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name], __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__():
    return __all__
