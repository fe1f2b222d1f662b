"""Lazy public names for the subpackages, so ``import torchrl_mmppo.objectives`` does not load MuJoCo."""
from __future__ import annotations

import importlib


def lazy_exports(package: str, exports: dict[str, str]):
    """Return ``(__getattr__, __dir__, __all__)`` resolving each name from its submodule on first use.

    Example:
        >>> getattr_, dir_, all_ = lazy_exports("torchrl_mmppo.objectives", {"MMPPOLoss": ".mmppo"})
        >>> getattr_("MMPPOLoss").__name__
        'MMPPOLoss'
    """
    names = sorted(exports)

    def __getattr__(name: str):
        if name in exports:
            return getattr(importlib.import_module(exports[name], package), name)
        raise AttributeError(f"module {package!r} has no attribute {name!r}")

    def __dir__():
        return names

    return __getattr__, __dir__, names
