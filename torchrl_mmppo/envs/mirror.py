"""Left/right mirror operators on TensorDict observation terms and actions (embodiment-agnostic).

A :class:`TermMirror` mirrors one feature vector along its last dimension: ``y = x[..., perm] * sign``
(a permutation that swaps left and right entries, and sign flips for lateral components), plus an
optional constant ``offset`` for affine encodings (e.g. an action rescaled from an asymmetric joint range). A
:class:`MirrorOperator` holds one per observation term (``M_o``), per reference term (``M_ref``), per
privileged term, for the AMP features, and for the action (``M_a``). The CMU humanoid's operator is
built by :func:`torchrl_mmppo.envs.cmu_mirror.cmu_humanoid_mirror`; tests build small synthetic ones.
"""
from __future__ import annotations

from collections.abc import Mapping, Sequence

import torch
from tensordict import TensorDictBase

__all__ = ["TermMirror", "MirrorOperator"]


class TermMirror:
    """Mirror of one feature vector: ``x[..., perm] * sign + offset`` on the last dimension.

    Args:
        perm: index permutation of length ``d`` (entry ``i`` of the output reads entry ``perm[i]``).
        sign: ``+1`` / ``-1`` per output entry (defaults to all ``+1``).
        offset: constant added per output entry (defaults to zeros). A mirror is an involution only
            if ``offset[perm] * sign == -offset``; the constructor checks it.

    Example:
        >>> import torch
        >>> m = TermMirror.from_pairs(4, swap=[(0, 1)], negate=[3])
        >>> m(torch.tensor([1.0, 2.0, 3.0, 4.0]))
        tensor([ 2.,  1.,  3., -4.])
    """

    def __init__(
        self,
        perm: Sequence[int] | torch.Tensor,
        sign: Sequence[float] | torch.Tensor | None = None,
        offset: Sequence[float] | torch.Tensor | None = None,
    ):
        perm = torch.as_tensor(perm, dtype=torch.long)
        if perm.ndim != 1 or sorted(perm.tolist()) != list(range(perm.numel())):
            raise ValueError(f"perm must be a permutation of range({perm.numel()}), got {perm.tolist()}")
        sign = torch.ones(perm.numel()) if sign is None else torch.as_tensor(sign, dtype=torch.float32)
        if sign.shape != perm.shape or not bool(((sign == 1) | (sign == -1)).all()):
            raise ValueError(f"sign must hold +1/-1 for each of the {perm.numel()} entries")
        offset = torch.zeros(perm.numel()) if offset is None else torch.as_tensor(offset, dtype=torch.float32)
        if offset.shape != perm.shape:
            raise ValueError(f"offset must have {perm.numel()} entries, got shape {tuple(offset.shape)}")
        if not torch.allclose(offset[perm] * sign, -offset, atol=1e-6):
            raise ValueError("offset makes the mirror not an involution: need offset[perm] * sign == -offset")
        self.perm, self.sign, self.offset = perm, sign, offset

    @classmethod
    def identity(cls, dim: int) -> "TermMirror":
        return cls(torch.arange(dim))

    @classmethod
    def from_pairs(cls, dim: int, swap: Sequence[tuple[int, int]] = (), negate: Sequence[int] = ()) -> "TermMirror":
        """Swap the entries of each pair in ``swap`` and negate the (output) entries in ``negate``."""
        perm = list(range(dim))
        for i, j in swap:
            perm[i], perm[j] = j, i
        sign = [1.0] * dim
        for i in negate:
            sign[i] = -1.0
        return cls(perm, sign)

    @classmethod
    def tiled(cls, base: "TermMirror", repeats: int) -> "TermMirror":
        """The same mirror applied to ``repeats`` concatenated copies (e.g. K future frames, or 3D points)."""
        d = base.dim
        perm = torch.cat([base.perm + k * d for k in range(repeats)])
        return cls(perm, base.sign.repeat(repeats), base.offset.repeat(repeats))

    @property
    def dim(self) -> int:
        return self.perm.numel()

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        if x.shape[-1] != self.dim:
            raise ValueError(f"TermMirror of dim {self.dim} got a tensor whose last dim is {x.shape[-1]}")
        y = x[..., self.perm.to(x.device)] * self.sign.to(device=x.device, dtype=x.dtype)
        if bool(self.offset.any()):
            y = y + self.offset.to(device=x.device, dtype=x.dtype)
        return y

    def __repr__(self) -> str:
        return f"TermMirror(dim={self.dim})"


class MirrorOperator:
    """Mirror operators for every observation group and the action of one embodiment.

    Args:
        observation: term name -> :class:`TermMirror` for ``("observation", term)``.
        action: :class:`TermMirror` for the action (``M_a``).
        ref_observation: term name -> mirror for ``("ref_observation", term)``.
        privileged: term name -> mirror for ``("privileged", term)``.
        amp: mirror of the AMP feature vector, if any.

    :meth:`mirror_tensordict` returns a mirrored copy of a TensorDict: every term present in the
    groups above, the action keys (``action``, ``loc``) are mirrored; every other entry (``ref_mask``,
    old log-prob, value, advantage, return, done flags) is shared unchanged. Terms present in the data
    but missing from the operator raise ``KeyError`` (a silently un-mirrored term is a wrong answer).

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> op = MirrorOperator({"q": TermMirror.from_pairs(2, swap=[(0, 1)])}, action=TermMirror([1, 0]))
        >>> td = TensorDict({("observation", "q"): torch.tensor([[1.0, 2.0]]), "action": torch.tensor([[3.0, 4.0]])}, [1])
        >>> op.mirror_tensordict(td)["observation", "q"]
        tensor([[2., 1.]])
    """

    groups = ("observation", "ref_observation", "privileged")

    def __init__(
        self,
        observation: Mapping[str, TermMirror],
        action: TermMirror,
        ref_observation: Mapping[str, TermMirror] | None = None,
        privileged: Mapping[str, TermMirror] | None = None,
        amp: TermMirror | None = None,
    ):
        self.terms = {
            "observation": dict(observation),
            "ref_observation": dict(ref_observation or {}),
            "privileged": dict(privileged or {}),
        }
        self.action = action
        self.amp = amp

    def mirror_action(self, action: torch.Tensor) -> torch.Tensor:
        return self.action(action)

    def mirror_group(self, group: str, td: TensorDictBase) -> TensorDictBase:
        """Mirror every term of one group (a sub-TensorDict of term tensors)."""
        out = td.empty()
        for term, value in td.items():
            if term not in self.terms[group]:
                raise KeyError(
                    f"no mirror for term ({group!r}, {term!r}); the operator knows {sorted(self.terms[group])}"
                )
            out.set(term, self.terms[group][term](value))
        return out

    def mirror_tensordict(
        self,
        td: TensorDictBase,
        action_keys: Sequence = ("action", "loc"),
        amp_keys: Sequence = ("amp_observation", ("next", "amp_observation")),
    ) -> TensorDictBase:
        out = td.copy()
        for group in self.groups:
            if group in td.keys():
                out.set(group, self.mirror_group(group, td.get(group)))
            if ("next", group) in td.keys(True):
                out.set(("next", group), self.mirror_group(group, td.get(("next", group))))
        for key in action_keys:
            if key in td.keys(True):
                out.set(key, self.action(td.get(key)))
        if self.amp is not None:
            for key in amp_keys:
                if key in td.keys(True):
                    out.set(key, self.amp(td.get(key)))
        return out
