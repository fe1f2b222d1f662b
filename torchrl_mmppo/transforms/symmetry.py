"""Symmetry augmentation (spec section 8): double a batch with its left/right mirror image."""
from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.envs.transforms import Transform

from torchrl_mmppo.envs.mirror import MirrorOperator

__all__ = ["SymmetryAugment"]


class SymmetryAugment(Transform):
    """Returns ``[original; mirrored]`` (the batch DOUBLES along dim 0) with an ``"is_mirrored"`` flag.

    The mirrored half is ``mirror.mirror_tensordict(batch)``: the observation, reference and
    privileged terms (also under ``"next"``), ``action`` and ``loc`` and the AMP features are mirrored;
    ``scale_keys`` (default ``"scale"``) are permuted without sign flips (a standard deviation is
    positive). ``ref_mask``, ``action_log_prob``, ``state_value``, ``advantage``, ``value_target`` and
    done flags are reused unchanged: the mirror is an isometry of a diagonal Gaussian, so the old
    log-prob of the mirrored action under the mirrored old distribution equals the original one.

    ``"is_mirrored"`` (``[*B]`` bool) is False on the first half and True on the second. Entries under
    ``("dagger", ...)`` are copied unchanged into the mirrored half (so both halves keep the same
    keys); they are NOT a mirrored DAgger target, and by the key contract the imitation
    (``MMPPOLoss``) and DAgger (``DAggerLoRALoss``) terms use only rows with ``is_mirrored`` False, so
    mirrored rows never reach them. A batch that already carries ``is_mirrored`` True is refused
    (augmenting twice would mirror mirrored rows back).

    Usable as a plain callable on a mini-batch (``augment(rb.sample())``) and as a replay-buffer
    ``transform=`` of ``ReplayBuffer(storage=LazyTensorStorage(...), ...)``. TorchRL's
    ``TensorDictReplayBuffer`` writes the sample ``index`` into the batch AFTER its transform, which
    fails on a doubled batch; with that buffer, call the augment on the sample instead. As an env
    transform it is meaningless and raises.

    The action (``action_keys[0]``) and every observation group the operator has terms for must be in
    the batch (``KeyError`` naming the missing one otherwise); the other action keys are mirrored when
    present.

    Args:
        mirror: the embodiment's :class:`~torchrl_mmppo.envs.mirror.MirrorOperator` (``env.mirror``).
        action_keys: keys mirrored with ``M_a`` (default ``("action", "loc")``).
        scale_keys: keys permuted with ``M_a``'s permutation only (default ``("scale",)``).
        flag_key: the flag's key (default ``"is_mirrored"``).

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_mmppo.envs.mirror import MirrorOperator, TermMirror
        >>> op = MirrorOperator({"q": TermMirror([1, 0])}, action=TermMirror([1, 0], [1, -1]))
        >>> td = TensorDict({("observation", "q"): torch.tensor([[1.0, 2.0]]), "action": torch.tensor([[3.0, 4.0]])}, [1])
        >>> out = SymmetryAugment(op)(td)
        >>> out["action"], out["is_mirrored"]
        (tensor([[ 3.,  4.],
                [ 4., -3.]]), tensor([False,  True]))
    """

    def __init__(
        self,
        mirror: MirrorOperator,
        *,
        action_keys: Sequence[NestedKey] = ("action", "loc"),
        scale_keys: Sequence[NestedKey] = ("scale",),
        flag_key: NestedKey = "is_mirrored",
    ):
        super().__init__(in_keys=[], out_keys=[flag_key])
        if not isinstance(mirror, MirrorOperator):
            raise TypeError(f"SymmetryAugment needs a MirrorOperator, got {type(mirror).__name__}")
        self.mirror = mirror
        self.action_keys = tuple(action_keys)
        self.scale_keys = tuple(scale_keys)
        self.flag_key = flag_key

    def mirrored(self, tensordict: TensorDictBase) -> TensorDictBase:
        """The mirrored copy alone (same batch size), flagged True."""
        out = self.mirror.mirror_tensordict(tensordict, action_keys=self.action_keys)
        perm = self.mirror.action.perm
        for key in self.scale_keys:
            value = tensordict.get(key, None)
            if value is not None:
                out.set(key, value[..., perm.to(value.device)])
        out.set(self.flag_key, torch.ones(tensordict.batch_size, dtype=torch.bool, device=tensordict.device))
        return out

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if tensordict.batch_dims == 0:
            raise ValueError("SymmetryAugment needs a batch with at least one batch dimension")
        flag = tensordict.get(self.flag_key, None)
        if flag is not None and bool(flag.any()):
            raise ValueError(f"batch already holds mirrored rows ({self.flag_key!r} True); refusing to augment twice")
        self._check_keys(tensordict)
        original = tensordict.copy()
        original.set(self.flag_key, torch.zeros(tensordict.batch_size, dtype=torch.bool, device=tensordict.device))
        return torch.cat([original, self.mirrored(tensordict)], dim=0)

    def _check_keys(self, tensordict: TensorDictBase) -> None:
        """Every action key and every observation group the operator mirrors must be in the batch:
        a missing one would leave that part of the "mirrored" half un-mirrored."""
        keys = set(tensordict.keys(True))
        if self.action_keys and self.action_keys[0] not in keys:
            raise KeyError(
                f"SymmetryAugment: the batch has no {self.action_keys[0]!r} to mirror (action_keys="
                f"{list(self.action_keys)}); if the action lives under another key, pass it first in action_keys"
            )
        for group, terms in self.mirror.terms.items():
            if terms and group not in keys:
                raise KeyError(
                    f"SymmetryAugment: the batch has no {group!r} entries, but the mirror operator mirrors "
                    f"({group!r}, term) for the terms {sorted(terms)}"
                )

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        raise RuntimeError("SymmetryAugment changes the batch size; use it on training batches, not as an env transform")

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        raise RuntimeError("SymmetryAugment changes the batch size; use it on training batches, not as an env transform")
