"""The AMP discriminator: an MLP scoring a transition pair ``[phi(s_t), phi(s_{t+1})]`` with one logit."""
from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn
from torchrl.envs.transforms import RunningMeanStd
from torchrl.modules import MLP

__all__ = ["Discriminator"]


class Discriminator(nn.Module):
    """AMP discriminator ``D(phi_t, phi_t1) -> logit`` with a running input normaliser.

    Both halves of the pair are normalised by ONE running mean/std over the ``feature_dim`` AMP
    features (TorchRL's :class:`~torchrl.envs.transforms.RunningMeanStd`, kept in ``state_dict``);
    the same statistics serve policy and expert pairs, and :meth:`update_normalizer` is fed both
    (``AMPLoss`` does this on every training call). The normalised pair ``[n(phi_t), n(phi_t1)]``
    (``2 * feature_dim`` entries) goes through an MLP (TorchRL's :class:`~torchrl.modules.MLP`) to one
    logit. :meth:`logits` takes the already-normalised pair: it is the function the gradient penalty
    differentiates.

    Args:
        feature_dim: number of AMP features ``F`` per state.
        hidden: hidden layer widths (default ``(1024, 512)``, as in Peng et al. 2021).
        activation: activation class between hidden layers.
        normalize: keep and apply the running normaliser (``False``: raw features go to the MLP).
        clip: clip normalised features to ``[-clip, clip]`` (``None``: no clipping).

    Example:
        >>> import torch
        >>> disc = Discriminator(6, hidden=(32,))
        >>> disc.update_normalizer(torch.randn(64, 6), torch.randn(64, 6))
        >>> disc(torch.randn(10, 6), torch.randn(10, 6)).shape
        torch.Size([10, 1])
    """

    def __init__(
        self,
        feature_dim: int,
        hidden: Sequence[int] = (1024, 512),
        activation: type[nn.Module] = nn.ReLU,
        normalize: bool = True,
        clip: float | None = None,
    ):
        super().__init__()
        if feature_dim <= 0:
            raise ValueError(f"feature_dim must be positive, got {feature_dim}")
        self.feature_dim = int(feature_dim)
        self.clip = clip
        self.normalizer = RunningMeanStd(shape=(self.feature_dim,)) if normalize else None
        self.mlp = MLP(
            in_features=2 * self.feature_dim,
            out_features=1,
            num_cells=list(hidden),
            activation_class=activation,
        )

    def _check(self, x: torch.Tensor, name: str) -> None:
        if x.shape[-1] != self.feature_dim:
            raise ValueError(
                f"Discriminator expects {name} with last dim {self.feature_dim} (AMP features), "
                f"got shape {tuple(x.shape)}"
            )

    @torch.no_grad()
    def update_normalizer(self, *features: torch.Tensor) -> None:
        """Add feature batches (``[..., F]`` each: policy and expert, ``phi_t`` and ``phi_t1``) to the running stats."""
        if self.normalizer is None:
            return
        for i, x in enumerate(features):
            self._check(x, f"features[{i}]")
            self.normalizer.update(x.detach().reshape(-1, self.feature_dim))

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        """Normalise one feature tensor ``[..., F]`` with the running statistics (identity if disabled)."""
        self._check(x, "features")
        if self.normalizer is None:
            return x.float()
        out = self.normalizer.normalize(x)
        return out if self.clip is None else out.clamp(-self.clip, self.clip)

    def normalize_pair(self, phi_t: torch.Tensor, phi_t1: torch.Tensor) -> torch.Tensor:
        """The MLP's input ``[n(phi_t), n(phi_t1)]`` of shape ``[..., 2F]``."""
        return torch.cat([self.normalize(phi_t), self.normalize(phi_t1)], dim=-1)

    def logits(self, normalized_pair: torch.Tensor) -> torch.Tensor:
        """The logit ``[..., 1]`` of an already-normalised pair ``[..., 2F]``."""
        if normalized_pair.shape[-1] != 2 * self.feature_dim:
            raise ValueError(
                f"Discriminator.logits expects a normalised pair with last dim {2 * self.feature_dim}, "
                f"got shape {tuple(normalized_pair.shape)}"
            )
        return self.mlp(normalized_pair)

    def forward(self, phi_t: torch.Tensor, phi_t1: torch.Tensor) -> torch.Tensor:
        return self.logits(self.normalize_pair(phi_t, phi_t1))
