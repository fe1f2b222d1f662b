"""Low-rank adaptation (LoRA) of ``nn.Linear`` layers, for the DAgger network.

Why not ``peft``: it pulls ``transformers``, ``accelerate`` and the Hugging Face hub client into a
library that only needs a 60-line wrapper around ``nn.Linear``. We keep peft's vocabulary (``r``,
``lora_alpha`` as ``alpha``, ``target_modules``, ``merge``) so its users feel at home.

The one thing that matters for DAgger-MMPPO (spec section 9, item 1): a LoRA adapter only works if
the layer it wraps is actually *called*. ``nn.MultiheadAttention`` reads ``out_proj.weight``
directly inside its fused kernel, so wrapping its ``out_proj`` silently does nothing.
:func:`inject_lora` refuses to wrap such a layer; :class:`~torchrl_mmppo.modules.MMTransformer`
uses explicit ``q_proj``/``k_proj``/``v_proj``/``out_proj`` layers that are called.
"""
from __future__ import annotations

import contextlib
import math
from typing import Iterable, Iterator, Sequence

import torch
from torch import nn

__all__ = ["LoRALinear", "inject_lora", "lora_parameters", "merge_lora"]

ATTENTION_PROJECTIONS = ("q_proj", "k_proj", "v_proj", "out_proj")


class LoRALinear(nn.Module):
    """An ``nn.Linear`` plus a trainable low-rank update: ``y = base(x) + (alpha / r) * B A x``.

    ``A`` (``lora_A``, ``[r, in_features]``) is initialised like peft (Kaiming-uniform),
    ``B`` (``lora_B``, ``[out_features, r]``) to zeros, so wrapping does not change the function.
    The base layer's parameters are frozen on construction (``requires_grad=False``); only
    ``lora_A`` and ``lora_B`` train. ``dropout`` applies to the adapter's input only.

    :meth:`merge` folds ``scaling * B @ A`` into the base weight (for deployment: one matmul, same
    outputs to float tolerance); :meth:`unmerge` takes it out again. While merged the adapter
    branch is skipped.

    The base layer is frozen, so where the layer reads the network's input (data, no gradient)
    ``base(x)`` is the same in every epoch over a batch: :meth:`given_base_output` lets a caller
    that computed it once hand it in (:class:`~torchrl_mmppo.modules.DAggerInputCache`).

    Args:
        base: the layer to adapt (kept as ``self.base``).
        r: the rank (> 0).
        alpha: peft's ``lora_alpha``; the update is scaled by ``alpha / r``.
        dropout: dropout probability on the adapter input.

    Example:
        >>> import torch
        >>> from torch import nn
        >>> layer = LoRALinear(nn.Linear(4, 3), r=2, alpha=4)
        >>> x = torch.randn(5, 4)
        >>> torch.equal(layer(x), layer.base(x))  # B = 0 at initialisation
        True
        >>> [n for n, p in layer.named_parameters() if p.requires_grad]
        ['lora_A', 'lora_B']
    """

    def __init__(self, base: nn.Linear, r: int = 8, alpha: float = 16, dropout: float = 0.0):
        super().__init__()
        if not isinstance(base, nn.Linear):
            raise TypeError(f"LoRALinear wraps an nn.Linear, got {type(base).__name__}")
        if not isinstance(r, int) or r <= 0:
            raise ValueError(f"LoRA rank r must be a positive int, got {r!r}")
        if not 0.0 <= dropout < 1.0:
            raise ValueError(f"LoRA dropout must be in [0, 1), got {dropout!r}")
        if isinstance(alpha, bool) or not isinstance(alpha, (int, float)) or not 0 < alpha < float("inf"):
            raise ValueError(f"LoRA alpha must be a finite number > 0 (the update is scaled by alpha / r), got {alpha!r}")
        self.base = base
        self.base.requires_grad_(False)
        self.r = r
        self.alpha = float(alpha)
        self.scaling = self.alpha / r
        factory = {"device": base.weight.device, "dtype": base.weight.dtype}
        self.lora_A = nn.Parameter(torch.empty(r, base.in_features, **factory))
        self.lora_B = nn.Parameter(torch.zeros(base.out_features, r, **factory))
        nn.init.kaiming_uniform_(self.lora_A, a=math.sqrt(5))
        self.lora_dropout = nn.Dropout(dropout) if dropout > 0 else nn.Identity()
        # a buffer, so a checkpoint of a merged layer loads back as merged (weights and flag agree)
        self.register_buffer("merge_state", torch.zeros((), dtype=torch.bool, device=base.weight.device))
        # a host-side copy of the flag: reading the buffer in forward would sync a GPU every call
        self._merged = False
        self._given_base_output: torch.Tensor | None = None

    @property
    def merged(self) -> bool:
        return self._merged

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)
        self._merged = bool(self.merge_state)

    @property
    def in_features(self) -> int:
        return self.base.in_features

    @property
    def out_features(self) -> int:
        return self.base.out_features

    def delta_weight(self) -> torch.Tensor:
        """The low-rank update ``scaling * B @ A``, shaped like the base weight."""
        return (self.lora_B @ self.lora_A) * self.scaling

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.dtype == torch.float32 and not x.requires_grad and torch.is_autocast_enabled(x.device.type):
            # autocast would cast x for the base layer and again for the adapter: cast it once (the
            # same values; with a gradient to x the two casts' gradients are summed in fp32, so not then)
            x = x.to(torch.get_autocast_dtype(x.device.type))
        out = self.base(x) if self._given_base_output is None else self._take_given_base_output(x)
        if self.merged:
            return out
        # scale the rank-r activation (not the output) and fuse the add into the second matmul:
        # two fewer elementwise passes over the layer's output, forward and backward
        h = (self.lora_dropout(x) @ self.lora_A.t()) * self.scaling
        return torch.addmm(out.reshape(-1, out.shape[-1]), h.reshape(-1, self.r), self.lora_B.t()).view(out.shape)

    @contextlib.contextmanager
    def given_base_output(self, base_output: torch.Tensor) -> Iterator[None]:
        """Within this context ``forward`` takes ``base_output`` as ``base(x)`` instead of computing it.

        For a layer whose input needs no gradient (the network's input): ``base(x)`` then depends on
        the data alone, so one computation over a batch serves every epoch while the adapter
        trains. ``forward`` refuses an input that requires grad (a layer after a trainable one:
        its ``base(x)`` changes as the parameters train) or of another batch shape.

        Example:
            >>> import torch
            >>> from torch import nn
            >>> layer = LoRALinear(nn.Linear(4, 3), r=2)
            >>> x = torch.randn(5, 4)
            >>> with torch.no_grad():
            ...     cached = layer.base(x)
            >>> with layer.given_base_output(cached):
            ...     y = layer(x)
            >>> torch.equal(y, layer(x))
            True
        """
        if self.merged:
            raise RuntimeError("LoRALinear.given_base_output: the layer is merged, so its base includes the adapter "
                               "and changes as it trains; unmerge() first")
        if base_output.requires_grad:
            raise ValueError("LoRALinear.given_base_output: base_output requires grad; the base layer is frozen, "
                             "so compute it under torch.no_grad()")
        previous, self._given_base_output = self._given_base_output, base_output
        try:
            yield
        finally:
            self._given_base_output = previous

    def _take_given_base_output(self, x: torch.Tensor) -> torch.Tensor:
        given = self._given_base_output
        if x.requires_grad:
            raise RuntimeError(
                "LoRALinear: a base output was given, but this layer's input requires grad, so base(x) "
                "changes as the earlier layers train; give it only to a layer that reads the network's input"
            )
        if given.shape != (*x.shape[:-1], self.out_features):
            raise ValueError(
                f"LoRALinear: the given base output has shape {tuple(given.shape)}, but the input "
                f"{tuple(x.shape)} needs {(*x.shape[:-1], self.out_features)}"
            )
        return given

    @torch.no_grad()
    def merge(self) -> None:
        """Fold the adapter into the base weight (no-op when already merged)."""
        if not self.merged:
            self.base.weight.add_(self.delta_weight())
            self.merge_state.fill_(True)
            self._merged = True

    @torch.no_grad()
    def unmerge(self) -> None:
        """Take the adapter back out of the base weight (no-op when not merged)."""
        if self.merged:
            self.base.weight.sub_(self.delta_weight())
            self.merge_state.fill_(False)
            self._merged = False

    def extra_repr(self) -> str:
        return f"r={self.r}, alpha={self.alpha}, merged={self.merged}"


def _matches(name: str, targets: Sequence[str]) -> bool:
    return any(name == t or name.endswith("." + t) for t in targets)


def _fused_attention_linears(module: nn.Module) -> set[int]:
    """ids of Linear layers owned by nn.MultiheadAttention, whose forward never calls them."""
    return {
        id(m.out_proj) for m in module.modules() if isinstance(m, nn.MultiheadAttention)
    }


def inject_lora(
    module: nn.Module,
    *,
    r: int = 8,
    alpha: float = 16,
    dropout: float = 0.05,
    target_modules: Iterable[str] = ATTENTION_PROJECTIONS,
) -> list[str]:
    """Replace matching ``nn.Linear`` layers of ``module`` by :class:`LoRALinear`, in place.

    A layer matches when its qualified name equals one of ``target_modules`` or ends with
    ``"." + target`` (peft's rule), so both short names (``"q_proj"``) and full names
    (``"backbone.mlp.0"``) work. Afterwards EVERY parameter of ``module`` that is not a LoRA
    ``A``/``B`` matrix is frozen (``requires_grad=False``), including parameters outside the
    matched layers (e.g. a policy's log-std).

    Raises:
        ValueError: nothing matched (the message lists the Linear layers there are), or a match is
            the ``out_proj`` of an ``nn.MultiheadAttention`` (its fused forward bypasses the layer,
            so an adapter there would be silently inert).

    Returns:
        The qualified names of the replaced layers, in module order.

    Example:
        >>> from torch import nn
        >>> net = nn.Sequential(nn.Linear(4, 8), nn.ELU(), nn.Linear(8, 2))
        >>> inject_lora(net, r=2, target_modules=("0", "2"))
        ['0', '2']
        >>> sorted(n for n, p in net.named_parameters() if p.requires_grad)
        ['0.lora_A', '0.lora_B', '2.lora_A', '2.lora_B']
    """
    targets = (target_modules,) if isinstance(target_modules, str) else tuple(target_modules)
    if not targets:
        raise ValueError("inject_lora: target_modules is empty")
    fused = _fused_attention_linears(module)
    adapted = {id(m.base) for m in module.modules() if isinstance(m, LoRALinear)}
    matched: list[tuple[str, nn.Linear]] = []
    linear_names: list[str] = []
    for name, child in module.named_modules():
        if not isinstance(child, nn.Linear) or id(child) in adapted:
            continue
        linear_names.append(name)
        if _matches(name, targets):
            if id(child) in fused:
                raise ValueError(
                    f"inject_lora: {name!r} is the out_proj of an nn.MultiheadAttention, whose fused "
                    "forward reads the weight directly, so a LoRA adapter there would never be used. "
                    "Use MMTransformer (explicit q/k/v/out projections) instead."
                )
            matched.append((name, child))
    if not matched:
        shown = ", ".join(linear_names[:20]) + (" ..." if len(linear_names) > 20 else "")
        raise ValueError(
            f"inject_lora: no nn.Linear matched target_modules={targets}; "
            f"the module's (not yet adapted) Linear layers are: [{shown}]"
        )
    for name, child in matched:
        parent_name, _, attr = name.rpartition(".")
        parent = module.get_submodule(parent_name) if parent_name else module
        setattr(parent, attr, LoRALinear(child, r=r, alpha=alpha, dropout=dropout))
    module.requires_grad_(False)
    for p in lora_parameters(module):
        p.requires_grad_(True)
    return [name for name, _ in matched]


def lora_parameters(module: nn.Module) -> list[nn.Parameter]:
    """All LoRA ``A`` and ``B`` matrices in ``module`` (what the DAgger optimizer trains).

    Example:
        >>> from torch import nn
        >>> net = nn.Sequential(nn.Linear(4, 4))
        >>> _ = inject_lora(net, r=2, target_modules=("0",))
        >>> [tuple(p.shape) for p in lora_parameters(net)]
        [(2, 4), (4, 2)]
    """
    params: list[nn.Parameter] = []
    for m in module.modules():
        if isinstance(m, LoRALinear):
            params.extend((m.lora_A, m.lora_B))
    return params


def merge_lora(module: nn.Module) -> nn.Module:
    """Merge every :class:`LoRALinear` of ``module`` into its base weight, in place; returns ``module``.

    The merged function equals the adapted one in eval mode (LoRA dropout off).

    Example:
        >>> import torch
        >>> from torch import nn
        >>> net = nn.Sequential(nn.Linear(4, 4))
        >>> _ = inject_lora(net, r=2, dropout=0.0, target_modules=("0",))
        >>> with torch.no_grad():
        ...     _ = net[0].lora_B.normal_()
        >>> x = torch.randn(3, 4)
        >>> before = net(x)
        >>> torch.allclose(merge_lora(net)(x), before, atol=1e-6)
        True
    """
    for m in module.modules():
        if isinstance(m, LoRALinear):
            m.merge()
    return module
