"""Losses: MMPPOLoss (PPO + imitation), DAggerLoRALoss, DAggerMMPPOLoss (the two composed), AMPLoss, the seed's SmoothL2Loss / L2Loss, ReuseValueGAE."""
from torchrl_mmppo._lazy import lazy_exports

_EXPORTS = {
    "MMPPOLoss": ".mmppo",
    "SmoothL2Loss": ".mmppo",
    "L2Loss": ".mmppo",
    "DAggerLoRALoss": ".dagger",
    "DAggerMMPPOLoss": ".composite",
    "AMPLoss": ".amp",
    "style_reward": ".amp",
    "mirror_loss": ".mirror",
    "gaussian_loc_scale": ".utils",
    "ReuseValueGAE": ".value",
}
__getattr__, __dir__, __all__ = lazy_exports(__name__, _EXPORTS)
