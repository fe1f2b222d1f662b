"""The deployable policy: raw flat observations in, the actuator command out, in one ``nn.Module``.

:class:`DeployedPolicy` wraps a trained policy network (the ``backbone`` of the student's, or the
merged DAgger network's, :class:`~torchrl_mmppo.modules.builders.GaussianPolicyNet`) with everything
that sits between the simulator and that network during training, so that the exported graph needs
nothing else:

1. the observation normaliser (``VecNormV2``'s frozen statistics): ``z = (x - loc) / scale``;
2. the split of each flat input into the network's terms (:class:`InputLayout`);
3. the deterministic action: the Gaussian mean ``loc`` (the std is not exported);
4. the action mode of the run (:mod:`torchrl_mmppo.transforms.action_modes`):
   ``reference_residual``: ``command = clip(scale * loc + reference_action, -1, 1)``;
   ``default_offset``: ``command = clip(scale * loc + default_action, -1, 1)`` (``default_action`` a
   constant of the module, also written in ``policy.json``); ``absolute``: ``clip(loc, -1, 1)``.

Inputs, in this order (``layout.input_names``): ``observation`` ``[B, D_obs]`` (float32, the raw
observation terms flattened row-major and concatenated in ``layout.observation`` order), then, when the
network reads a reference, ``ref_observation`` ``[B, D_ref]`` and ``ref_mask`` ``[B]`` (bool; False:
no reference, the reference values are ignored, any finite values will do), then, in ``reference_residual``
mode, ``reference_action`` ``[B, A]``. Output: ``action`` ``[B, A]`` in [-1, 1], the env's action.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Mapping, Sequence

import torch
from torch import nn

__all__ = ["InputLayout", "DeployedPolicy"]

Key = tuple[str, str]


@dataclass
class InputLayout:
    """Which raw terms the exported policy reads, in which order and with which per-sample shapes.

    ``observation`` and ``reference`` are ``[(key, shape), ...]`` in the network's input order;
    a term of shape ``(H, d)`` occupies ``H * d`` consecutive entries (row-major, oldest first).

    Example:
        >>> layout = InputLayout(observation=[(("observation", "q"), (4,)), (("observation", "v"), (2, 3))],
        ...                      action_dim=2)
        >>> [(t["key"], t["offset"], t["size"]) for t in layout.describe()[0]["terms"]]
        [(['observation', 'q'], 0, 4), (['observation', 'v'], 4, 6)]
        >>> layout.input_names
        ['observation']
    """

    observation: list[tuple[Key, tuple[int, ...]]]
    reference: list[tuple[Key, tuple[int, ...]]] = field(default_factory=list)
    has_mask: bool = False
    residual: bool = False
    action_dim: int = 0

    @property
    def input_names(self) -> list[str]:
        names = ["observation"]
        if self.reference:
            names.append("ref_observation")
        if self.has_mask:
            names.append("ref_mask")
        if self.residual:
            names.append("reference_action")
        return names

    @staticmethod
    def _terms(entries) -> list[dict]:
        out, offset = [], 0
        for key, shape in entries:
            size = math.prod(shape)
            out.append({"key": list(key), "offset": offset, "size": size, "shape": list(shape)})
            offset += size
        return out

    def size(self, group: str) -> int:
        entries = self.observation if group == "observation" else self.reference
        return sum(math.prod(s) for _, s in entries)

    def describe(self) -> list[dict]:
        """The inputs as JSON-ready dicts: name, dtype, shape (``"B"`` for the batch), terms with offsets."""
        inputs = [{"name": "observation", "dtype": "float32", "shape": ["B", self.size("observation")],
                   "terms": self._terms(self.observation)}]
        if self.reference:
            inputs.append({"name": "ref_observation", "dtype": "float32", "shape": ["B", self.size("reference")],
                           "terms": self._terms(self.reference)})
        if self.has_mask:
            inputs.append({"name": "ref_mask", "dtype": "bool", "shape": ["B"]})
        if self.residual:
            inputs.append({"name": "reference_action", "dtype": "float32", "shape": ["B", self.action_dim]})
        return inputs


class DeployedPolicy(nn.Module):
    """Normaliser + term split + network mean + residual action transform (see the module docstring).

    Args:
        backbone: the network computing the Gaussian mean from the terms, called positionally as in
            training: observation terms, reference terms, then the bool ``ref_mask``.
        layout: the input layout (term keys, shapes and order of ``backbone``'s inputs).
        normalizer: ``key -> (loc, scale)`` per term of the layout (the normalised term is
            ``(x - loc) / scale``), or ``None`` when the policy was trained on raw observations.
        residual_scale: ``reference_residual`` mode: the command is ``residual_scale * mean + reference_action``
            (``layout.residual`` must be True).
        default_action, offset_scale: ``default_offset`` mode: the command is ``offset_scale * mean +
            default_action`` (``[A]``, kept as a buffer). With neither, the mean is the command (``absolute``).
            Every command is clipped to [-1, 1] as the env does.

    Example:
        >>> import torch
        >>> from torchrl_mmppo.modules.builders import TermMLP
        >>> layout = InputLayout(observation=[(("observation", "q"), (4,))], reference=[(("ref_observation", "r"), (2, 3))],
        ...                      has_mask=True, residual=True, action_dim=2)
        >>> net = TermMLP({"q": (4,)}, {"r": (2, 3)}, True, out_features=2, hidden_sizes=(8,))
        >>> stats = {k: (torch.zeros(s), torch.ones(s)) for k, s in layout.observation + layout.reference}
        >>> policy = DeployedPolicy(net, layout, stats, residual_scale=1.0).eval()
        >>> obs, ref, mask, ref_action = torch.randn(5, 4), torch.randn(5, 6), torch.ones(5, dtype=torch.bool), torch.zeros(5, 2)
        >>> policy(obs, ref, mask, ref_action).shape
        torch.Size([5, 2])
        >>> layout.input_names
        ['observation', 'ref_observation', 'ref_mask', 'reference_action']
    """

    def __init__(self, backbone: nn.Module, layout: InputLayout,
                 normalizer: Mapping[Key, tuple[torch.Tensor, torch.Tensor]] | None, *,
                 residual_scale: float | None = None, default_action: torch.Tensor | None = None,
                 offset_scale: float | None = None):
        super().__init__()
        if layout.residual != (residual_scale is not None):
            raise ValueError(f"layout.residual={layout.residual} needs residual_scale set exactly when True, "
                             f"got residual_scale={residual_scale}")
        if (default_action is None) != (offset_scale is None) or (default_action is not None and layout.residual):
            raise ValueError("default_offset mode needs both default_action and offset_scale, and no residual")
        self.backbone = backbone
        self.layout = layout
        self.residual_scale = None if residual_scale is None else float(residual_scale)
        self.offset_scale = None if offset_scale is None else float(offset_scale)
        self.action_mode = ("reference_residual" if layout.residual else
                            "default_offset" if default_action is not None else "absolute")
        if default_action is not None:
            default_action = torch.as_tensor(default_action, dtype=torch.float32).reshape(-1)
            if default_action.numel() != layout.action_dim:
                raise ValueError(f"default_action has {default_action.numel()} entries, the action {layout.action_dim}")
            self.register_buffer("default_action", default_action.clone())
        else:
            self.default_action = None
        self._obs_sizes = [math.prod(s) for _, s in layout.observation]
        self._ref_sizes = [math.prod(s) for _, s in layout.reference]
        self._obs_shapes = [tuple(s) for _, s in layout.observation]
        self._ref_shapes = [tuple(s) for _, s in layout.reference]
        for group, entries in (("observation", layout.observation), ("ref", layout.reference)):
            loc, scale = self._flat_stats(entries, normalizer)
            self.register_buffer(f"{group}_loc", loc)
            self.register_buffer(f"{group}_scale", scale)

    @staticmethod
    def _flat_stats(entries: Sequence, normalizer) -> tuple[torch.Tensor, torch.Tensor]:
        locs, scales = [], []
        for key, shape in entries:
            if normalizer is None:
                loc, scale = torch.zeros(shape), torch.ones(shape)
            else:
                if key not in normalizer:
                    raise KeyError(f"the normaliser has no statistics for term {key!r}")
                loc, scale = normalizer[key]
            if tuple(loc.shape) != tuple(shape) or tuple(scale.shape) != tuple(shape):
                raise ValueError(f"normaliser statistics of {key!r} have shapes {tuple(loc.shape)} / "
                                 f"{tuple(scale.shape)}, expected {tuple(shape)}")
            locs.append(loc.detach().float().reshape(-1))
            scales.append(scale.detach().float().reshape(-1))
        if not locs:
            return torch.zeros(0), torch.ones(0)
        return torch.cat(locs), torch.cat(scales)

    def _split(self, flat: torch.Tensor, loc: torch.Tensor, scale: torch.Tensor, sizes, shapes) -> list[torch.Tensor]:
        z = (flat - loc) / scale
        return [part.reshape(part.shape[:-1] + shape) for part, shape in zip(z.split(sizes, dim=-1), shapes)]

    def forward(self, *inputs: torch.Tensor) -> torch.Tensor:
        names = self.layout.input_names
        if len(inputs) != len(names):
            raise ValueError(f"expected {len(names)} inputs {names}, got {len(inputs)}")
        given = dict(zip(names, inputs))
        terms = self._split(given["observation"], self.observation_loc, self.observation_scale,
                            self._obs_sizes, self._obs_shapes)
        if self.layout.reference:
            terms += self._split(given["ref_observation"], self.ref_loc, self.ref_scale,
                                 self._ref_sizes, self._ref_shapes)
        if self.layout.has_mask:
            terms.append(given["ref_mask"])
        loc = self.backbone(*terms)
        if self.residual_scale is not None:
            loc = self.residual_scale * loc + given["reference_action"]
        elif self.default_action is not None:
            loc = self.offset_scale * loc + self.default_action
        return loc.clamp(-1.0, 1.0)

    def describe_action(self) -> dict:
        """The action mode, the formula of the command and its constants (``policy.json``'s ``"action"``)."""
        if self.action_mode == "reference_residual":
            return {"action_mode": self.action_mode, "scale": self.residual_scale,
                    "formula": f"command = clip({self.residual_scale} * mean + reference_action, -1, 1)"}
        if self.action_mode == "default_offset":
            return {"action_mode": self.action_mode, "scale": self.offset_scale,
                    "formula": f"command = clip({self.offset_scale} * mean + default_action, -1, 1), default_action "
                               "folded into the module (the action holding the default standing pose)",
                    "default_action": [float(x) for x in self.default_action]}
        return {"action_mode": self.action_mode, "scale": 1.0, "formula": "command = clip(mean, -1, 1)"}
