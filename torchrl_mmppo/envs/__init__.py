"""Environment: HumanoidMimicEnv (batched CMU humanoid), MotionLibrary, mirror operators."""
import importlib

_EXPORTS = {
    "HumanoidMimicEnv": ".humanoid_mimic",
    "MotionLibrary": ".motions",
    "TermMirror": ".mirror",
    "MirrorOperator": ".mirror",
    "mirror_loss": ".mirror",
    "cmu_humanoid_mirror": ".cmu_mirror",
}
__all__ = sorted(_EXPORTS)


def __getattr__(name):
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name], __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__():
    return __all__
