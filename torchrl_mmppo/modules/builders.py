"""Actor and critic builders: TorchRL modules over the env's observation terms, MLP or transformer.

Both read the term names and shapes from the env's ``observation_spec`` (the groups of
docs/contract.md: ``"observation"``, ``"ref_observation"``, ``"privileged"``, ``"ref_mask"``), so
adding a term to the env needs no change here. Two backbones behind one builder:

- ``"mlp"``: the terms flattened and concatenated (masked reference terms replaced by zeros,
  whatever the env stored, and the mask appended as a 0/1 input), then
  a TorchRL :class:`~torchrl.modules.MLP` with ELU. Fast on CPU.
- ``"transformer"``: :class:`~torchrl_mmppo.modules.MMTransformer`, sized by a preset of
  :data:`TRANSFORMER_PRESETS` or a dict of its kwargs. Tokenisation: ``tokens="term"`` gives one
  token per term (the paper), ``tokens="group"`` one token per observation group (and history
  length), i.e. ``[CLS] obs [SEP] ref [SEP]`` with a single obs and a single ref token: on
  2 CPU cores that is ~5x cheaper than per-term tokens at d_model 64 (see the report numbers).
  The ``"cpu"`` presets use ``"group"``.

The actor's std is state-independent: tensordict's ``AddStateIndependentNormalScale`` holds a
learned log-std (parameter ``state_independent_scale``), ``scale = exp(log_std).clamp_min(min_std)``.
The actor's last layer is scaled by 0.01 so the initial mean is near zero (a common PPO choice).
"""
from __future__ import annotations

import math
from typing import Mapping, Sequence

import torch
from tensordict.nn import AddStateIndependentNormalScale, TensorDictModule
from torch import nn
from torchrl.data import Composite
from torchrl.modules import MLP, IndependentNormal, ProbabilisticActor, ValueOperator

from torchrl_mmppo.modules.mm_transformer import MMTransformer

__all__ = ["make_actor", "make_critic", "TermMLP", "TermTransformer", "GaussianPolicyNet", "TRANSFORMER_PRESETS"]

BACKBONES = ("mlp", "transformer")
TOKEN_MODES = ("term", "group")

#: Named transformer configurations: MMTransformer sizes plus the tokenisation mode.
#: ``"paper"`` is the published model (MMTransformer's defaults, one token per term);
#: ``"paper_group"`` the same sizes with one token per observation group, ``[CLS] obs [SEP] ref [SEP]``,
#: the token layout whose cost the reference implementation's measured update matches (5 tokens
#: per network against 15-19 per term on the humanoid: a third of the arithmetic; see
#: benchmarks/README.md); the ``"cpu"`` ones fit the CPU budget of ARCHITECTURE.md ("Networks on a
#: CPU budget").
TRANSFORMER_PRESETS: dict[str, dict] = {
    "paper": {"d_model": 256, "num_heads": 8, "num_layers": 2, "tokens": "term"},
    "paper_group": {"d_model": 256, "num_heads": 8, "num_layers": 2, "tokens": "group"},
    "cpu": {"d_model": 64, "num_heads": 4, "num_layers": 1, "tokens": "group"},
    "cpu_2layer": {"d_model": 64, "num_heads": 4, "num_layers": 2, "tokens": "group"},
    "cpu_term": {"d_model": 64, "num_heads": 4, "num_layers": 1, "tokens": "term"},
}


def _group_shapes(observation_spec: Composite, group: str) -> dict[str, tuple[int, ...]]:
    """term -> per-sample shape of the sub-Composite ``group`` (batch dims of the spec removed)."""
    sub = observation_spec[group]
    if not isinstance(sub, Composite):
        raise TypeError(f"observation_spec[{group!r}] must be a Composite of terms, got {type(sub).__name__}")
    nb = len(sub.shape)
    shapes = {}
    for name in sub.keys():
        leaf = sub[name]
        if isinstance(leaf, Composite):
            raise TypeError(f"observation_spec[{group!r}][{name!r}] is nested; expected a tensor term")
        shapes[name] = tuple(leaf.shape[nb:])
        if len(shapes[name]) not in (1, 2):
            raise ValueError(
                f"observation term ({group!r}, {name!r}) has per-sample shape {shapes[name]}; "
                "expected [d] or [H, d]"
            )
    if not shapes:
        raise ValueError(f"observation_spec[{group!r}] has no terms")
    return shapes


def _has(observation_spec: Composite, key: str) -> bool:
    return key in observation_spec.keys()


class _TermInputs(nn.Module):
    """Splits the positional inputs of a TensorDictModule into (obs terms, ref terms, ref_mask)."""

    def __init__(self, obs_shapes, ref_shapes, has_mask: bool):
        super().__init__()
        self.obs_shapes = dict(obs_shapes)
        self.ref_shapes = dict(ref_shapes)
        self.has_mask = has_mask

    def split(self, tensors):
        n_obs, n_ref = len(self.obs_shapes), len(self.ref_shapes)
        if len(tensors) != n_obs + n_ref + int(self.has_mask):
            raise ValueError(
                f"expected {n_obs} observation, {n_ref} reference and {int(self.has_mask)} mask "
                f"inputs, got {len(tensors)} tensors"
            )
        obs = tensors[:n_obs]
        ref = tensors[n_obs:n_obs + n_ref]
        mask = tensors[-1] if self.has_mask else None
        if mask is not None:
            first, shape = obs[0], next(iter(self.obs_shapes.values()))
            batch = first.shape[: first.ndim - len(shape)]
            if mask.shape == batch + (1,):
                mask = mask.squeeze(-1)
            if mask.shape != batch:
                raise ValueError(f"ref_mask has shape {tuple(mask.shape)}, expected the batch shape {tuple(batch)}")
            if mask.dtype != torch.bool:
                mask = mask != 0
        return obs, ref, mask


def _int_bits(x: torch.Tensor) -> torch.Tensor:
    """``x``'s bit pattern as integers (so +0.0 and -0.0 differ, and NaN equals itself)."""
    return x.view({2: torch.int16, 4: torch.int32, 8: torch.int64}[x.element_size()])


def _adjacent_block(tensors: Sequence[torch.Tensor], extra: int) -> torch.Tensor | None:
    """The ``[N, sum(widths) + extra]`` view that 2-D ``tensors`` form when they are adjacent column
    slices, in order, of one row-major matrix (``extra`` more columns of it after the last); else None."""
    first = tensors[0]
    if first.ndim != 2 or first.stride(-1) != 1 or first.device.type != "cpu":
        return None
    n, row, start = first.shape[0], first.stride(0), first.storage_offset()
    base, width = first.untyped_storage().data_ptr(), 0
    for t in tensors:
        if (t.ndim != 2 or t.shape[0] != n or t.dtype != first.dtype or t.stride(-1) != 1
                or (n > 1 and t.stride(0) != row) or t.storage_offset() != start + width
                or t.untyped_storage().data_ptr() != base):
            return None
        width += t.shape[1]
    width += extra
    if n == 0 or (n > 1 and width > row):
        return None
    if start + (n - 1) * row + width > first.untyped_storage().nbytes() // first.element_size():
        return None
    return first.as_strided((n, width), (row, 1), start)


def _packed_view(obs: Sequence[torch.Tensor], ref: Sequence[torch.Tensor],
                 keep: torch.Tensor | None) -> torch.Tensor | None:
    """``cat([*obs, *where(keep, ref, 0), keep])`` (no ``keep``: ``cat([*obs, *ref])``) as a view of the
    matrix the terms are adjacent columns of, when that matrix holds exactly those values; else None.

    Only eager CPU inputs without gradient (a view of one tensor would carry no gradient to the
    others): under ``torch.compile``, tracing or ``vmap`` the general path runs.
    """
    terms = list(obs) + list(ref)
    if not terms or torch.compiler.is_compiling() or torch.jit.is_tracing():
        return None
    if any(t.requires_grad or _is_batched(t) for t in terms):
        return None
    block = _adjacent_block(terms, 0 if keep is None else 1)
    if block is None or keep is None:
        return block
    if keep.shape != (block.shape[0], 1):
        return None
    if not torch.equal(_int_bits(block[:, -1]), _int_bits(keep.to(block.dtype).squeeze(-1))):
        return None
    if ref:  # the masked rows' reference must already be zero (what the env stores there)
        n_obs = sum(t.shape[1] for t in obs)
        dropped = (~keep.squeeze(-1)).nonzero().squeeze(-1)
        if dropped.numel() and bool((block[:, n_obs:-1].index_select(0, dropped) != 0).any()):
            return None
    return block


def _is_batched(t: torch.Tensor) -> bool:
    return torch._C._functorch.is_batchedtensor(t) or torch._C._functorch.is_functionaltensor(t)


class TermMLP(_TermInputs):
    """MLP over concatenated terms: ``MLP([obs..., where(mask, ref, 0)..., mask])`` (ELU by default).

    Positional inputs: the observation terms in ``obs_shapes`` order, then the reference terms,
    then the bool ``ref_mask`` (when ``has_mask``). History terms ``[*B, H, d]`` are flattened.

    Example:
        >>> import torch
        >>> net = TermMLP({"q": (4,)}, {"ref_q": (8,)}, True, out_features=2, hidden_sizes=(16,))
        >>> net(torch.randn(3, 4), torch.randn(3, 8), torch.tensor([True, False, True])).shape
        torch.Size([3, 2])
    """

    def __init__(
        self,
        obs_shapes: Mapping[str, tuple[int, ...]],
        ref_shapes: Mapping[str, tuple[int, ...]],
        has_mask: bool,
        *,
        out_features: int,
        hidden_sizes: Sequence[int] = (256, 256),
        activation_class: type[nn.Module] = nn.ELU,
    ):
        super().__init__(obs_shapes, ref_shapes, has_mask)
        self._obs_ndim = [len(s) for s in self.obs_shapes.values()]
        self._ref_ndim = [len(s) for s in self.ref_shapes.values()]
        in_features = sum(math.prod(s) for s in self.obs_shapes.values())
        in_features += sum(math.prod(s) for s in self.ref_shapes.values()) + int(has_mask)
        self.mlp = MLP(
            in_features=in_features,
            out_features=out_features,
            num_cells=list(hidden_sizes),
            activation_class=activation_class,
        )

    def forward(self, *tensors: torch.Tensor) -> torch.Tensor:
        return self.mlp(self.flat_input(*tensors))

    def flat_input(self, *tensors: torch.Tensor) -> torch.Tensor:
        """The MLP's input ``[obs..., where(mask, ref, 0)..., mask]``, built with at most one copy.

        When the terms are adjacent column views of one matrix (a mini-batch of
        :class:`~torchrl_mmppo.transforms.PackTensors` packed in this network's ``in_keys`` order)
        and that matrix already holds these values (the mask's 0/1 column, bit for bit, right after
        the reference; the masked rows' reference zero, as the env stores it; both checked), the
        input is a view of it and nothing is copied. Otherwise one concatenation, then the masked
        rows' reference zeroed in place. Either way the values are those of the formula above;
        the one difference the view can make is a masked zero stored as -0.0 (``x * 0.0`` of a
        negative ``x``) where ``where`` writes +0.0, which changes no sum, product or activation
        by more than the sign of an exact zero.
        """
        obs, ref, mask = self.split(tensors)
        parts = [x.flatten(x.ndim - nd) if nd > 1 else x for x, nd in zip(obs, self._obs_ndim)]
        ref = [x.flatten(x.ndim - nd) if nd > 1 else x for x, nd in zip(ref, self._ref_ndim)]
        keep = None if mask is None else mask.unsqueeze(-1)
        view = _packed_view(parts, ref, keep)
        if view is not None:
            return view
        n_obs = sum(x.shape[-1] for x in parts)
        if keep is None:
            return torch.cat(parts + ref, dim=-1)
        x = torch.cat(parts + ref + [keep.to(parts[0].dtype)], dim=-1)
        if ref:
            x[..., n_obs:x.shape[-1] - 1].masked_fill_(~keep, 0.0)
        return x


class TermTransformer(_TermInputs):
    """:class:`MMTransformer` behind the same positional interface as :class:`TermMLP`.

    Example:
        >>> import torch
        >>> net = TermTransformer({"q": (4,)}, {"ref_q": (8,)}, True, out_features=2,
        ...                       d_model=16, num_heads=2, num_layers=1)
        >>> net(torch.randn(3, 4), torch.randn(3, 8), torch.tensor([True, False, True])).shape
        torch.Size([3, 2])
    """

    def __init__(self, obs_shapes, ref_shapes, has_mask: bool, *, out_features: int, **transformer_kwargs):
        super().__init__(obs_shapes, ref_shapes, has_mask)
        self.transformer = MMTransformer(
            self.obs_shapes, out_features, ref_terms=self.ref_shapes or None, **transformer_kwargs
        )

    @property
    def head(self) -> nn.Linear:
        return self.transformer.head

    def forward(self, *tensors: torch.Tensor) -> torch.Tensor:
        obs, ref, mask = self.split(tensors)
        obs = dict(zip(self.obs_shapes, obs))
        ref = dict(zip(self.ref_shapes, ref)) if self.ref_shapes else None
        return self.transformer(obs, ref, mask)


class GaussianPolicyNet(nn.Module):
    """``backbone(*terms) -> loc``, plus a state-independent scale: returns ``(loc, scale)`` in one pass.

    Example:
        >>> import torch
        >>> net = GaussianPolicyNet(torch.nn.Linear(3, 2), 2, init_std=0.3)
        >>> loc, scale = net(torch.randn(4, 3))
        >>> scale[0]
        tensor([0.3000, 0.3000], grad_fn=<SelectBackward0>)
    """

    def __init__(self, backbone: nn.Module, action_dim: int, *, init_std: float = 0.3, min_std: float = 1e-3):
        super().__init__()
        if not init_std > min_std > 0:
            raise ValueError(f"need init_std > min_std > 0, got init_std={init_std}, min_std={min_std}")
        self.backbone = backbone
        self.scale = AddStateIndependentNormalScale(
            action_dim, scale_mapping="exp", scale_lb=min_std, init_value=math.log(init_std)
        )

    def forward(self, *tensors: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.scale(self.backbone(*tensors))


def _resolve_transformer(transformer) -> dict:
    if isinstance(transformer, str):
        if transformer not in TRANSFORMER_PRESETS:
            raise ValueError(f"unknown transformer preset {transformer!r}; known: {sorted(TRANSFORMER_PRESETS)}")
        return dict(TRANSFORMER_PRESETS[transformer])
    return dict(transformer)


def _token_groups(shapes: Mapping[str, tuple[int, ...]], tokens: str, kind: str):
    """``"term"``: None (one token per term); ``"group"``: one token per (obs group, history length)."""
    if tokens not in TOKEN_MODES:
        raise ValueError(f"unknown tokens mode {tokens!r}; expected one of {TOKEN_MODES}")
    if tokens == "term" or not shapes:
        return None
    groups: dict[str, list[str]] = {}
    for name, shape in shapes.items():
        prefix = name.split("/", 1)[0] if "/" in name else kind
        key = prefix if len(shape) == 1 else f"{prefix}_history{shape[0]}"
        groups.setdefault(key, []).append(name)
    return groups


def _build_backbone(backbone, obs_shapes, ref_shapes, has_mask, out_features, hidden_sizes,
                    activation_class, transformer, obs_token_groups, ref_token_groups):
    if backbone == "mlp":
        return TermMLP(obs_shapes, ref_shapes, has_mask, out_features=out_features,
                       hidden_sizes=hidden_sizes, activation_class=activation_class)
    if backbone == "transformer":
        kwargs = _resolve_transformer(transformer)
        tokens = kwargs.pop("tokens", "term")
        if obs_token_groups is None:
            obs_token_groups = _token_groups(obs_shapes, tokens, "observation")
        if ref_token_groups is None:
            ref_token_groups = _token_groups(ref_shapes, tokens, "ref_observation")
        kwargs.update(obs_groups=obs_token_groups, ref_groups=ref_token_groups)
        return TermTransformer(obs_shapes, ref_shapes, has_mask, out_features=out_features, **kwargs)
    raise ValueError(f"unknown backbone {backbone!r}; expected one of {BACKBONES}")


def _last_linear(module: nn.Module) -> nn.Linear:
    if isinstance(module, TermTransformer):
        return module.head
    return [m for m in module.modules() if isinstance(m, nn.Linear)][-1]


def _inputs(observation_spec, obs_groups, use_reference, obs_key_ref, mask_key):
    if not isinstance(observation_spec, Composite):
        raise TypeError(f"observation_spec must be a Composite, got {type(observation_spec).__name__}")
    obs_keys, obs_shapes = [], {}
    for group in obs_groups:
        if not _has(observation_spec, group):
            raise KeyError(f"observation_spec has no group {group!r}; it has {list(observation_spec.keys())}")
        for term, shape in _group_shapes(observation_spec, group).items():
            name = term if len(obs_groups) == 1 else f"{group}/{term}"
            obs_shapes[name] = shape
            obs_keys.append((group, term))
    ref_keys, ref_shapes, has_mask = [], {}, False
    if use_reference and _has(observation_spec, obs_key_ref):
        for term, shape in _group_shapes(observation_spec, obs_key_ref).items():
            ref_shapes[term] = shape
            ref_keys.append((obs_key_ref, term))
        has_mask = _has(observation_spec, mask_key)
    in_keys = obs_keys + ref_keys + ([mask_key] if has_mask else [])
    return in_keys, obs_shapes, ref_shapes, has_mask


def _action_dim(action_spec) -> int:
    if isinstance(action_spec, Composite):
        action_spec = action_spec["action"]
    if len(action_spec.shape) == 0:
        raise ValueError(f"action_spec must have a trailing action dimension, got shape {tuple(action_spec.shape)}")
    return int(action_spec.shape[-1])


def make_actor(
    observation_spec: Composite,
    action_spec,
    *,
    backbone: str = "mlp",
    hidden_sizes: Sequence[int] = (256, 256),
    activation_class: type[nn.Module] = nn.ELU,
    transformer: str | Mapping = "paper",
    obs_token_groups: Mapping[str, Sequence[str]] | None = None,
    ref_token_groups: Mapping[str, Sequence[str]] | None = None,
    init_std: float = 0.3,
    min_std: float = 1e-3,
    use_reference: bool = True,
    obs_group: str = "observation",
    ref_group: str = "ref_observation",
    ref_mask_key: str = "ref_mask",
) -> ProbabilisticActor:
    """The student policy: a TorchRL ``ProbabilisticActor`` (IndependentNormal) over the env's terms.

    Reads ``(obs_group, term)`` for every term of ``observation_spec[obs_group]``,
    ``(ref_group, term)`` for every reference term (when the spec has that group and
    ``use_reference``) and ``ref_mask_key`` (when in the spec); writes ``loc``, ``scale``,
    ``action`` and ``action_log_prob``. One forward of the network gives ``loc`` and ``scale``.

    Args:
        observation_spec: the env's observation spec (batched or not).
        action_spec: the action spec (or a Composite holding ``"action"``); its last dim is A.
        backbone: ``"mlp"`` or ``"transformer"``.
        hidden_sizes, activation_class: the MLP backbone (default (256, 256), ELU).
        transformer: a preset name of :data:`TRANSFORMER_PRESETS` (``"paper"``, ``"paper_group"``,
            ``"cpu"``, ``"cpu_2layer"``, ``"cpu_term"``) or a dict of :class:`MMTransformer` kwargs, optionally
            with ``"tokens"``: ``"term"`` (default) or ``"group"``.
        obs_token_groups, ref_token_groups: explicit transformer tokens (token name -> terms);
            they override the preset's ``tokens`` mode.
        init_std: initial action std (0.3 suits position-controlled joints with actions in [-1, 1]).
        min_std: floor of the std.

    Example:
        >>> import torch
        >>> from torchrl.data import Bounded, Composite, Unbounded, Categorical
        >>> spec = Composite(
        ...     observation=Composite(joints=Unbounded(shape=(4, 56)), gravity=Unbounded(shape=(4, 3)), shape=(4,)),
        ...     ref_observation=Composite(ref_joints=Unbounded(shape=(4, 280)), shape=(4,)),
        ...     ref_mask=Categorical(2, shape=(4,), dtype=torch.bool), shape=(4,))
        >>> actor = make_actor(spec, Bounded(-1, 1, shape=(4, 56)))
        >>> td = actor(spec.rand())
        >>> td["loc"].shape, td["scale"].shape, td["action_log_prob"].shape
        (torch.Size([4, 56]), torch.Size([4, 56]), torch.Size([4]))
    """
    in_keys, obs_shapes, ref_shapes, has_mask = _inputs(
        observation_spec, (obs_group,), use_reference, ref_group, ref_mask_key
    )
    action_dim = _action_dim(action_spec)
    net = _build_backbone(backbone, obs_shapes, ref_shapes, has_mask, action_dim, hidden_sizes,
                          activation_class, transformer, obs_token_groups, ref_token_groups)
    with torch.no_grad():
        last = _last_linear(net)
        last.weight.mul_(0.01)
        last.bias.zero_()
    policy = GaussianPolicyNet(net, action_dim, init_std=init_std, min_std=min_std)
    module = TensorDictModule(policy, in_keys=in_keys, out_keys=["loc", "scale"])
    return ProbabilisticActor(
        module,
        in_keys=["loc", "scale"],
        spec=action_spec,
        distribution_class=IndependentNormal,
        return_log_prob=True,
    )


def make_critic(
    observation_spec: Composite,
    *,
    backbone: str = "mlp",
    hidden_sizes: Sequence[int] = (256, 256),
    activation_class: type[nn.Module] = nn.ELU,
    transformer: str | Mapping = "paper",
    obs_groups: Sequence[str] | None = None,
    obs_token_groups: Mapping[str, Sequence[str]] | None = None,
    ref_token_groups: Mapping[str, Sequence[str]] | None = None,
    use_reference: bool = True,
    ref_group: str = "ref_observation",
    ref_mask_key: str = "ref_mask",
) -> ValueOperator:
    """The critic: a TorchRL ``ValueOperator`` writing ``state_value`` ``[*B, 1]``.

    Reads the terms of ``obs_groups`` (default ``("privileged",)`` when the spec has that group,
    else ``("observation",)``; pass e.g. ``("observation", "privileged")`` for both, then the
    transformer tokens are named ``"group/term"``), the reference terms and the ``ref_mask``.

    Example:
        >>> import torch
        >>> from torchrl.data import Composite, Unbounded, Categorical
        >>> spec = Composite(
        ...     privileged=Composite(com_vel=Unbounded(shape=(3,))),
        ...     ref_observation=Composite(ref_joints=Unbounded(shape=(280,))),
        ...     ref_mask=Categorical(2, shape=(), dtype=torch.bool))
        >>> critic = make_critic(spec, backbone="transformer", transformer="cpu")
        >>> critic(spec.rand())["state_value"].shape
        torch.Size([1])
    """
    if obs_groups is None:
        obs_groups = ("privileged",) if _has(observation_spec, "privileged") else ("observation",)
    in_keys, obs_shapes, ref_shapes, has_mask = _inputs(
        observation_spec, tuple(obs_groups), use_reference, ref_group, ref_mask_key
    )
    net = _build_backbone(backbone, obs_shapes, ref_shapes, has_mask, 1, hidden_sizes,
                          activation_class, transformer, obs_token_groups, ref_token_groups)
    return ValueOperator(net, in_keys=in_keys, out_keys=["state_value"])
