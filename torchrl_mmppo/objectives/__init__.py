"""Losses: MMPPOLoss (PPO + imitation), DAggerLoRALoss, AMPLoss, and the seed's SmoothL2Loss / L2Loss."""
from torchrl_mmppo._lazy import lazy_exports

_EXPORTS = {
    "MMPPOLoss": ".mmppo",
    "SmoothL2Loss": ".mmppo",
    "L2Loss": ".mmppo",
    "DAggerLoRALoss": ".dagger",
    "AMPLoss": ".amp",
    "style_reward": ".amp",
    "gaussian_loc_scale": ".utils",
}
__getattr__, __dir__, __all__ = lazy_exports(__name__, _EXPORTS)
