"""Environment: HumanoidMimicEnv (TorchRL), MimicTask (the task in torch), physics backends, MotionLibrary, mirrors."""
from torchrl_mmppo._lazy import lazy_exports

_EXPORTS = {
    "HumanoidMimicEnv": ".humanoid_mimic",
    "MimicTask": ".mimic_task",
    "make_physics": ".physics",
    "MotionLibrary": ".motions",
    "TermMirror": ".mirror",
    "MirrorOperator": ".mirror",
    "cmu_humanoid_mirror": ".cmu_mirror",
}
__getattr__, __dir__, __all__ = lazy_exports(__name__, _EXPORTS)
