"""Transforms: RNDTransform, SymmetryAugment, StyleRewardTransform (AMP), PackTensors and RowGatherStorage (replay buffers), ObservationNormalizer, ReferenceResidualAction."""
from torchrl_mmppo._lazy import lazy_exports

_EXPORTS = {
    "RNDTransform": ".rnd",
    "SymmetryAugment": ".symmetry",
    "PackTensors": ".pack",
    "RowGatherStorage": ".pack",
    "StyleRewardTransform": ".amp_reward",
    "ObservationNormalizer": ".normalize",
    "ReferenceResidualAction": ".residual_action",
}
__getattr__, __dir__, __all__ = lazy_exports(__name__, _EXPORTS)
