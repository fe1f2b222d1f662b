"""The multi-modal transformer (spec section 10): observation terms and reference terms as tokens."""
from __future__ import annotations

from typing import Mapping, Sequence

import torch
import torch.nn.functional as F
from torch import nn
from torchrl.data import Composite

__all__ = ["MMTransformer"]

class SwiGLUProjection(nn.Module):
    """``w_out(silu(w_gate x) * w_value x)``: the token projection for terms without history."""

    def __init__(self, in_features: int, d_model: int):
        super().__init__()
        self.w_gate = nn.Linear(in_features, d_model)
        self.w_value = nn.Linear(in_features, d_model)
        self.w_out = nn.Linear(d_model, d_model)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.w_out(F.silu(self.w_gate(x)) * self.w_value(x))


class TemporalConvEncoder(nn.Module):
    """Two Conv1d(kernel 3, 'same' padding) + GELU over the history axis, then flatten -> Linear.

    Input ``[N, H, d]`` (oldest first), output ``[N, d_model]``. Channels ``max(8, d_model // 4)``.
    """

    def __init__(self, in_features: int, history: int, d_model: int):
        super().__init__()
        channels = max(8, d_model // 4)
        self.conv = nn.Sequential(
            nn.Conv1d(in_features, channels, kernel_size=3, padding=1),
            nn.GELU(),
            nn.Conv1d(channels, channels, kernel_size=3, padding=1),
            nn.GELU(),
        )
        self.proj = nn.Linear(channels * history, d_model)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.proj(self.conv(x.transpose(1, 2)).flatten(1))


class SelfAttention(nn.Module):
    """Multi-head self-attention with explicit ``q_proj``/``k_proj``/``v_proj``/``out_proj`` layers.

    Every projection is an ``nn.Linear`` that is *called* in ``forward`` (so LoRA can wrap it),
    and the attention itself is ``F.scaled_dot_product_attention``. ``attn_mask`` is a boolean
    ``[N, 1, 1, L]`` key mask (True: the key takes part) or ``None``.
    """

    def __init__(self, d_model: int, num_heads: int, dropout: float = 0.0):
        super().__init__()
        if d_model % num_heads:
            raise ValueError(f"d_model ({d_model}) must be divisible by num_heads ({num_heads})")
        self.num_heads = num_heads
        self.dropout = dropout
        self.q_proj = nn.Linear(d_model, d_model)
        self.k_proj = nn.Linear(d_model, d_model)
        self.v_proj = nn.Linear(d_model, d_model)
        self.out_proj = nn.Linear(d_model, d_model)

    def _heads(self, x: torch.Tensor) -> torch.Tensor:
        n, length, d = x.shape
        return x.view(n, length, self.num_heads, d // self.num_heads).transpose(1, 2)

    def forward(self, x: torch.Tensor, attn_mask: torch.Tensor | None = None) -> torch.Tensor:
        n, length, d = x.shape
        q, k, v = self._heads(self.q_proj(x)), self._heads(self.k_proj(x)), self._heads(self.v_proj(x))
        dropout = self.dropout if self.training else 0.0
        if q.device.type == "cpu" and q.dtype in (torch.bfloat16, torch.float16):
            # CPU autocast: the attention itself in fp32, its output back in q's dtype. On CPU the
            # low-precision flash kernel is slower than fp32 at these sequence lengths (5-19 tokens;
            # its backward was 60% of a bf16 "paper" update), and fp32 is the more accurate.
            with torch.autocast("cpu", enabled=False):
                y = F.scaled_dot_product_attention(q.float(), k.float(), v.float(), attn_mask=attn_mask,
                                                   dropout_p=dropout).to(q.dtype)
        else:
            y = F.scaled_dot_product_attention(q, k, v, attn_mask=attn_mask, dropout_p=dropout)
        return self.out_proj(y.transpose(1, 2).reshape(n, length, d))


class EncoderLayer(nn.Module):
    """Pre-LN transformer layer: ``x + attn(LN(x))``, then ``x + FFN(LN(x))`` (GELU, ``ffn_ratio`` wide)."""

    def __init__(self, d_model: int, num_heads: int, ffn_ratio: int = 4, dropout: float = 0.0):
        super().__init__()
        self.norm1 = nn.LayerNorm(d_model)
        self.attn = SelfAttention(d_model, num_heads, dropout)
        self.norm2 = nn.LayerNorm(d_model)
        self.fc1 = nn.Linear(d_model, ffn_ratio * d_model)
        self.fc2 = nn.Linear(ffn_ratio * d_model, d_model)
        self.drop = nn.Dropout(dropout)

    def forward(self, x: torch.Tensor, attn_mask: torch.Tensor | None = None) -> torch.Tensor:
        x = x + self.drop(self.attn(self.norm1(x), attn_mask))
        return x + self.drop(self.fc2(self.drop(F.gelu(self.fc1(self.norm2(x))))))


def _as_shape(name: str, shape) -> tuple[int, ...]:
    shape = (int(shape),) if isinstance(shape, int) else tuple(int(s) for s in shape)
    if len(shape) not in (1, 2) or min(shape) <= 0:
        raise ValueError(f"term {name!r}: shape must be d or (H, d) with positive sizes, got {shape}")
    return shape


def _term_shapes(terms) -> dict[str, tuple[int, ...]]:
    """term -> per-sample shape, from a mapping of sizes or a Composite spec (batch dims removed)."""
    if isinstance(terms, Composite):
        nb = len(terms.shape)
        return {k: _as_shape(k, terms[k].shape[nb:]) for k in terms.keys()}
    return {k: _as_shape(k, v) for k, v in (terms or {}).items()}


class _Tokenizer(nn.Module):
    """Turns a group of terms (same history length) into one ``d_model`` token."""

    def __init__(self, terms: Sequence[str], shapes: Mapping[str, tuple[int, ...]], d_model: int):
        super().__init__()
        histories = {shapes[t][0] if len(shapes[t]) == 2 else 1 for t in terms}
        if len(histories) != 1:
            raise ValueError(
                f"terms {list(terms)} grouped into one token have different history lengths {histories}"
            )
        self.terms = tuple(terms)
        self.history = histories.pop()
        width = sum(shapes[t][-1] for t in terms)
        if self.history > 1:
            self.encoder = TemporalConvEncoder(width, self.history, d_model)
        else:
            self.encoder = SwiGLUProjection(width, d_model)

    def forward(self, flat: Mapping[str, torch.Tensor]) -> torch.Tensor:
        parts = [flat[t] for t in self.terms]
        x = parts[0] if len(parts) == 1 else torch.cat(parts, dim=-1)
        if self.history == 1 and x.ndim == 3:
            x = x.squeeze(1)
        return self.encoder(x)


def _all_or_none(valid: torch.Tensor) -> bool | None:
    """``True`` if every sample has a reference, ``False`` if none has, ``None`` if mixed or unknown.

    The answer only picks a cheaper but equivalent path. Under ``torch.vmap`` (TorchRL's GAE runs the
    critic vmapped) or ``torch.compile`` the values cannot be read, so the general masked path runs;
    so it does under ``torch.jit.trace`` (a deployment export), which would freeze the answer of the
    example batch into the graph.
    """
    if torch.compiler.is_compiling() or torch.jit.is_tracing():
        return None
    try:
        if bool(valid.all()):
            return True
        if not bool(valid.any()):
            return False
    except RuntimeError:  # data-dependent control flow inside vmap
        return None
    return None


class MMTransformer(nn.Module):
    """Multi-modal transformer encoder over observation terms and (optional) reference terms.

    Each term, or configured group of terms, becomes one token: terms with history ``H > 1``
    (shape ``[*B, H, d]``) go through a small Conv1d temporal encoder, the others (``[*B, d]``)
    through a SwiGLU projection; learned token embeddings are added (separate tables for
    observation and reference tokens). The sequence is ``[CLS] obs... [SEP] ref... [SEP]``;
    the two separators are distinct learned vectors. Pre-LN encoder layers whose attention has
    explicit ``q_proj``/``k_proj``/``v_proj``/``out_proj`` layers (LoRA targets) and
    ``F.scaled_dot_product_attention``; final LayerNorm; the CLS output goes through a linear
    ``head`` to ``out_features``.

    Reference handling (decided here): without a reference the sequence is ``[CLS] obs [SEP]``.
    A sample with ``ref_mask=False`` has its reference tokens AND the closing ``[SEP]`` removed
    by the key padding mask (and zeroed, so non-finite junk cannot leak), so its output equals
    the no-reference output to float tolerance. Whole-batch shortcuts: all masked -> the
    reference is dropped; all valid -> no mask is built (faster attention).

    Args:
        obs_terms: term -> ``d`` or ``(H, d)``, in token order (or a Composite spec of the terms).
        out_features: size of the head's output (A for an actor, 1 for a critic).

    Keyword Args:
        ref_terms: reference term -> ``d`` (or ``(K, d)``), or a Composite spec; ``None``: the model
            takes no reference.
        obs_groups / ref_groups: token name -> list of terms, to put several terms in one token
            (terms in a group must share their history length); every term must appear exactly
            once. Default: one token per term.
        d_model, num_heads, num_layers: sizes (the paper's 256, 8, 2 by default; CPU presets
            live in :data:`torchrl_mmppo.modules.builders.TRANSFORMER_PRESETS`).
        ffn_ratio: FFN width as a multiple of ``d_model`` (4).
        dropout: attention/FFN dropout (0.0, so rollouts and updates see the same function).

    Example:
        >>> import torch
        >>> net = MMTransformer({"joints": 56, "vel": (3, 56)}, 56, ref_terms={"ref_joints": 280},
        ...                     d_model=32, num_heads=4, num_layers=1)
        >>> obs = {"joints": torch.randn(5, 56), "vel": torch.randn(5, 3, 56)}
        >>> ref = {"ref_joints": torch.randn(5, 280)}
        >>> mask = torch.tensor([True, False, True, True, False])
        >>> out = net(obs, ref, mask)
        >>> out.shape
        torch.Size([5, 56])
        >>> torch.allclose(out[1], net(obs)[1], atol=1e-6)  # masked sample == no reference
        True
    """

    def __init__(
        self,
        obs_terms: Mapping[str, int | Sequence[int]],
        out_features: int,
        *,
        ref_terms: Mapping[str, int | Sequence[int]] | None = None,
        obs_groups: Mapping[str, Sequence[str]] | None = None,
        ref_groups: Mapping[str, Sequence[str]] | None = None,
        d_model: int = 256,
        num_heads: int = 8,
        num_layers: int = 2,
        ffn_ratio: int = 4,
        dropout: float = 0.0,
    ):
        super().__init__()
        self.obs_shapes = _term_shapes(obs_terms)
        self.ref_shapes = _term_shapes(ref_terms)
        if not self.obs_shapes:
            raise ValueError("MMTransformer needs at least one observation term")
        self.out_features = out_features
        self.d_model = d_model
        self.obs_tokenizers = self._tokenizers(self.obs_shapes, obs_groups, d_model, "obs")
        self.ref_tokenizers = self._tokenizers(self.ref_shapes, ref_groups, d_model, "ref")
        n_obs, n_ref = len(self.obs_tokenizers), len(self.ref_tokenizers)
        self.cls_token = nn.Parameter(torch.randn(1, 1, d_model) * 0.02)
        self.sep_tokens = nn.Parameter(torch.randn(2, d_model) * 0.02)
        self.obs_embedding = nn.Parameter(torch.randn(n_obs, d_model) * 0.02)
        self.ref_embedding = nn.Parameter(torch.randn(n_ref, d_model) * 0.02) if n_ref else None
        self.layers = nn.ModuleList(
            EncoderLayer(d_model, num_heads, ffn_ratio, dropout) for _ in range(num_layers)
        )
        self.norm = nn.LayerNorm(d_model)
        self.head = nn.Linear(d_model, out_features)

    @staticmethod
    def _tokenizers(shapes, groups, d_model, kind) -> nn.ModuleList:
        if groups is None:
            groups = {t: [t] for t in shapes}
        seen = [t for terms in groups.values() for t in terms]
        unknown = sorted(set(seen) - set(shapes))
        missing = sorted(set(shapes) - set(seen))
        duplicated = sorted({t for t in seen if seen.count(t) > 1})
        if unknown or missing or duplicated:
            raise ValueError(
                f"{kind}_groups must use every {kind} term exactly once: unknown {unknown}, "
                f"missing {missing}, duplicated {duplicated}"
            )
        return nn.ModuleList(_Tokenizer(terms, shapes, d_model) for terms in groups.values())

    @property
    def has_reference(self) -> bool:
        return bool(self.ref_shapes)

    @staticmethod
    def _flatten(terms, shapes, kind, batch_shape=None):
        flat = {}
        for name, shape in shapes.items():
            if name not in terms:
                raise KeyError(f"MMTransformer: missing {kind} term {name!r} (expected {sorted(shapes)})")
            x = terms[name]
            if x.ndim < len(shape) or tuple(x.shape[x.ndim - len(shape):]) != shape:
                raise ValueError(
                    f"MMTransformer: {kind} term {name!r} has shape {tuple(x.shape)}, "
                    f"expected [*B, {', '.join(map(str, shape))}]"
                )
            b = x.shape[: x.ndim - len(shape)]
            if batch_shape is None:
                batch_shape = b
            elif b != batch_shape:
                raise ValueError(
                    f"MMTransformer: {kind} term {name!r} has batch shape {tuple(b)}, "
                    f"expected {tuple(batch_shape)}"
                )
            flat[name] = x.reshape(-1, *shape)
        return flat, batch_shape

    def _tokens(self, tokenizers, flat, embedding) -> torch.Tensor:
        return torch.stack([tok(flat) for tok in tokenizers], dim=1) + embedding

    def forward(
        self,
        obs: Mapping[str, torch.Tensor],
        ref: Mapping[str, torch.Tensor] | None = None,
        ref_mask: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """``obs``: term -> ``[*B, d]``/``[*B, H, d]``; ``ref``: term -> ``[*B, d]`` or ``None``;
        ``ref_mask``: bool ``[*B]`` (``None``: every reference is valid). Returns ``[*B, out_features]``."""
        flat_obs, batch_shape = self._flatten(obs, self.obs_shapes, "observation")
        n = next(iter(flat_obs.values())).shape[0]  # a size the tracer records: exports take any batch size
        x = self._tokens(self.obs_tokenizers, flat_obs, self.obs_embedding)
        cls = self.cls_token.expand(n, 1, self.d_model)
        sep = self.sep_tokens.unsqueeze(0).expand(n, 2, self.d_model)
        valid = None
        if ref is not None and self.has_reference:
            if ref_mask is not None:
                if ref_mask.dtype != torch.bool or ref_mask.shape != batch_shape:
                    raise ValueError(
                        f"MMTransformer: ref_mask must be bool of shape {tuple(batch_shape)}, "
                        f"got {ref_mask.dtype} {tuple(ref_mask.shape)}"
                    )
                valid = ref_mask.reshape(n)
                shortcut = _all_or_none(valid)
                if shortcut is True:
                    valid = None
                elif shortcut is False:
                    ref = None
        elif ref is not None:
            raise ValueError("MMTransformer: a reference was given but the model has no ref_terms")
        if ref is None or not self.has_reference:
            seq = torch.cat([cls, x, sep[:, :1]], dim=1)
            attn_mask = None
        else:
            flat_ref, _ = self._flatten(ref, self.ref_shapes, "reference", batch_shape)
            r = self._tokens(self.ref_tokenizers, flat_ref, self.ref_embedding)
            seq = torch.cat([cls, x, sep[:, :1], r, sep[:, 1:]], dim=1)
            attn_mask = None
            if valid is not None:
                n_fixed = x.shape[1] + 2
                keep = torch.cat(
                    [valid.new_ones(n, n_fixed), valid.unsqueeze(1).expand(n, r.shape[1] + 1)], dim=1
                )
                seq = torch.where(keep.unsqueeze(-1), seq, torch.zeros((), dtype=seq.dtype))
                attn_mask = keep[:, None, None, :]
        for layer in self.layers:
            seq = layer(seq, attn_mask)
        out = self.head(self.norm(seq[:, 0]))
        return out.reshape(*batch_shape, self.out_features)

