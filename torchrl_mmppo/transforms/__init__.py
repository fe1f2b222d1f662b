"""Transforms: RNDTransform, SymmetryAugment, StyleRewardTransform (AMP), PackTensors and RowGatherStorage (replay buffers), ObservationNormalizer, the action modes (ReferenceResidualAction, DefaultOffsetAction, AbsoluteAction)."""
from torchrl_mmppo._lazy import lazy_exports

_EXPORTS = {
    "RNDTransform": ".rnd",
    "SymmetryAugment": ".symmetry",
    "PackTensors": ".pack",
    "RowGatherStorage": ".pack",
    "StyleRewardTransform": ".amp_reward",
    "ObservationNormalizer": ".normalize",
    "ReferenceResidualAction": ".action_modes",
    "DefaultOffsetAction": ".action_modes",
    "AbsoluteAction": ".action_modes",
    "make_action_mode": ".action_modes",
    "ACTION_MODES": ".action_modes",
}
__getattr__, __dir__, __all__ = lazy_exports(__name__, _EXPORTS)
