"""PackTensors: a replay-buffer transform that stores a batch as one matrix, so a mini-batch is one gather."""
from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.envs.transforms import Transform

__all__ = ["PackTensors"]


class PackTensors(Transform):
    """Lays a batch's tensors out once as one ``[*B, F]`` matrix; a sample is one gather and views.

    A PPO mini-batch reads ~25 observation terms, actions, log-probs, values and advantages; a
    replay buffer gathers each of them separately. As the ``transform=`` of a TorchRL replay buffer,
    ``PackTensors`` packs, on ``extend`` (the inverse transform), every leaf of dtype ``dtype``
    (float32 by default) or bool into one matrix under ``packed_key``: each leaf is flattened over
    its feature dims and the leaves are concatenated, bools as 0/1. The storage therefore holds one
    matrix (plus any leaves of other dtypes, kept as they are). On ``sample`` (the forward transform)
    the gathered matrix is split back into the original keys, shapes and dtypes: float leaves are
    views of it, bool leaves ``view != 0``. The values are exactly the stored ones.

    The layout (keys, dtypes, shapes) is fixed by the first ``extend``; a later batch with another
    layout raises (use a new buffer). Only for replay buffers: as an env transform it raises.

    Args:
        dtype: the floating dtype packed (default ``torch.float32``).
        packed_key: the key of the matrix in the storage (default ``"packed"``).

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
        >>> data = TensorDict({("observation", "q"): torch.randn(8, 3), "mask": torch.rand(8) > 0.5,
        ...                    "step": torch.arange(8)}, [8])
        >>> rb = TensorDictReplayBuffer(storage=LazyTensorStorage(8), batch_size=4, transform=PackTensors())
        >>> _ = rb.extend(data)
        >>> sorted(rb.storage[:].keys())
        ['index', 'packed', 'step']
        >>> batch = rb.sample()
        >>> i = batch["step"]
        >>> torch.equal(batch["observation", "q"], data["observation", "q"][i]), batch["mask"].dtype
        (True, torch.bool)
    """

    def __init__(self, dtype: torch.dtype = torch.float32, packed_key: NestedKey = "packed"):
        if not dtype.is_floating_point:
            raise ValueError(f"PackTensors packs a floating dtype, got {dtype}")
        super().__init__(in_keys=[], out_keys=[])
        self.dtype = dtype
        self.packed_key = packed_key
        self._layout: tuple | None = None

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        nd = tensordict.batch_dims
        entries, parts, others = [], [], []
        for key, value in tensordict.items(include_nested=True, leaves_only=True):
            if isinstance(value, torch.Tensor) and value.dtype in (self.dtype, torch.bool):
                entries.append((key, value.dtype, tuple(value.shape[nd:])))
                parts.append(value.reshape(*tensordict.batch_size, -1).to(self.dtype))
            else:
                others.append(key)
        if _key_in(self.packed_key, [e[0] for e in entries] + others):
            raise KeyError(f"PackTensors: the batch already has the key {self.packed_key!r}; choose another packed_key")
        layout = tuple(entries)
        if self._layout is not None and layout != self._layout:
            raise ValueError(
                "PackTensors: this batch's (key, dtype, shape) layout differs from the one the buffer was filled "
                f"with ({len(layout)} vs {len(self._layout)} packed leaves); use a new replay buffer for a new layout"
            )
        self._layout = layout
        out = tensordict.select(*others) if others else TensorDict(batch_size=tensordict.batch_size,
                                                                   device=tensordict.device)
        if parts:
            out.set(self.packed_key, torch.cat(parts, -1))
        return out

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        packed = tensordict.get(self.packed_key, None)
        if packed is None or self._layout is None:
            return tensordict
        start = 0
        for key, dtype, shape in self._layout:
            width = 1
            for s in shape:
                width *= s
            value = packed.narrow(-1, start, width)
            value = value.unflatten(-1, shape) if shape else value.squeeze(-1)
            tensordict.set(key, value != 0 if dtype is torch.bool else value)
            start += width
        del tensordict[self.packed_key]
        return tensordict

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        raise RuntimeError("PackTensors is a replay-buffer transform (transform=...), not an env transform")

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        raise RuntimeError("PackTensors is a replay-buffer transform (transform=...), not an env transform")


def _key_in(key: NestedKey, keys) -> bool:
    """Whether ``key`` (str or tuple) is among ``keys``, with ``"a"`` and ``("a",)`` equal."""
    def norm(k):
        return k if isinstance(k, tuple) else (k,)

    return norm(key) in {norm(k) for k in keys}
