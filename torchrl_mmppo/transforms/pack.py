"""PackTensors: a replay-buffer transform that stores a batch as one matrix, so a mini-batch is one gather;
RowGatherStorage: a LazyTensorStorage that gathers a mini-batch's rows with ``index_select``."""
from __future__ import annotations

from typing import Sequence

import torch
from tensordict import TensorDict, TensorDictBase, is_tensor_collection
from tensordict.utils import NestedKey
from torchrl.data import LazyTensorStorage
from torchrl.envs.transforms import Transform

__all__ = ["PackTensors", "RowGatherStorage"]


class RowGatherStorage(LazyTensorStorage):
    """A TorchRL ``LazyTensorStorage`` whose ``get`` gathers rows with ``index_select``.

    ``LazyTensorStorage.get(index)`` indexes the stored TensorDict with the sampler's index tensor
    (``td[index]``, advanced indexing: ``aten::index`` per leaf). For a 1-D integer index along the
    storage's first dimension this is the same gather as ``index_select(0, index)``, which PyTorch's CPU
    kernel runs 5-7x faster on the wide matrices of a :class:`PackTensors` buffer (1024 rows of a
    4096 x 600 matrix: 0.11 ms against 0.7 ms here). The values are the same, copied; any other index
    (a slice, an int, a bool mask, several dims) goes to ``LazyTensorStorage.get``.

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import TensorDictReplayBuffer
        >>> data = TensorDict({"x": torch.randn(8, 3), "step": torch.arange(8)}, [8])
        >>> rb = TensorDictReplayBuffer(storage=RowGatherStorage(8), batch_size=4, transform=PackTensors())
        >>> _ = rb.extend(data)
        >>> batch = rb.sample()
        >>> torch.equal(batch["x"], data["x"][batch["step"]])
        True
    """

    def get(self, index):
        if (isinstance(index, torch.Tensor) and index.ndim == 1 and index.dtype in (torch.int64, torch.int32)
                and self.initialized and is_tensor_collection(self._storage)):
            storage = self._storage if self._is_full else self._storage[: self._len_along_dim0]
            if storage.device is not None:
                index = index.to(storage.device)  # as td[index] does; index_select wants them on one device
            return storage.apply(lambda x: x.index_select(0, index), batch_size=[index.numel()])
        return super().get(index)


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

    ``blocks``: key lists each packed as a matrix of its own, in the list's order (keys the batch
    lacks, or an earlier block took, are skipped; the other leaves form one more matrix), so a
    sample is one gather per matrix. With a network's ``in_keys`` (``blocks=[actor.in_keys]``) its
    mini-batch input is one contiguous matrix, which a
    :class:`~torchrl_mmppo.modules.builders.TermMLP` (the actor, and the DAgger network that
    copies it) takes as it is instead of concatenating the terms on every forward (see its
    ``flat_input``; the values are the same).

    Args:
        dtype: the floating dtype packed (default ``torch.float32``).
        packed_key: the key of the matrix in the storage (default ``"packed"``).
        blocks: key lists packed as matrices of their own (default: none, one matrix).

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

    def __init__(self, dtype: torch.dtype = torch.float32, packed_key: NestedKey = "packed",
                 blocks: Sequence[Sequence[NestedKey]] = ()):
        if not dtype.is_floating_point:
            raise ValueError(f"PackTensors packs a floating dtype, got {dtype}")
        if isinstance(blocks, (str, tuple)) and blocks and not isinstance(blocks[0], (list, tuple)):
            raise TypeError("PackTensors: blocks is a sequence of key sequences, e.g. [actor.in_keys]")
        super().__init__(in_keys=[], out_keys=[])
        self.dtype = dtype
        self.packed_key = packed_key
        self.blocks = tuple(tuple(_norm(k) for k in block) for block in blocks)
        self._layout: tuple | None = None

    def _groups(self, tensordict: TensorDictBase) -> list[tuple[NestedKey, list]]:
        """(storage key, [(key, value), ...]) of each matrix: one per block (its keys in its order, those
        the batch has and no earlier block took), then the rest; no blocks: the packed key alone."""
        leaves = {_norm(k): (k, v) for k, v in tensordict.items(include_nested=True, leaves_only=True)}
        if not self.blocks:
            return [(self.packed_key, list(leaves.values()))]
        groups = []
        for i, block in enumerate(self.blocks):
            taken = [leaves.pop(k) for k in dict.fromkeys(block) if k in leaves and _packable(leaves[k][1], self.dtype)]
            groups.append(((*_norm(self.packed_key), str(i)), taken))
        return groups + [((*_norm(self.packed_key), "rest"), list(leaves.values()))]

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        nd = tensordict.batch_dims
        if _key_in(self.packed_key, [k for k, _ in tensordict.items()]) or _key_in(
                self.packed_key, tensordict.keys(include_nested=True, leaves_only=True)):
            raise KeyError(f"PackTensors: the batch already has the key {self.packed_key!r}; choose another packed_key")
        layout, matrices, others = [], [], []
        for storage_key, leaves in self._groups(tensordict):
            entries, parts = [], []
            for key, value in leaves:
                if _packable(value, self.dtype):
                    entries.append((key, value.dtype, tuple(value.shape[nd:])))
                    parts.append(value.reshape(*tensordict.batch_size, -1).to(self.dtype))
                else:
                    others.append(key)
            layout.append((storage_key, tuple(entries)))
            matrices.append(torch.cat(parts, -1) if parts else None)
        layout = tuple(layout)
        if self._layout is not None and layout != self._layout:
            raise ValueError(
                "PackTensors: this batch's (key, dtype, shape) layout differs from the one the buffer was filled "
                f"with ({_count(layout)} vs {_count(self._layout)} packed leaves); use a new replay buffer for a new layout"
            )
        self._layout = layout
        out = tensordict.select(*others) if others else TensorDict(batch_size=tensordict.batch_size,
                                                                   device=tensordict.device)
        for (storage_key, _), matrix in zip(layout, matrices):
            if matrix is not None:
                out.set(storage_key, matrix)
        return out

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if self._layout is None or tensordict.get(self.packed_key, None) is None:
            return tensordict
        for storage_key, entries in self._layout:
            packed = tensordict.get(storage_key, None)
            start = 0
            for key, dtype, shape in entries if packed is not None else ():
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


def _packable(value, dtype: torch.dtype) -> bool:
    return isinstance(value, torch.Tensor) and value.dtype in (dtype, torch.bool)


def _count(layout) -> int:
    return sum(len(entries) for _, entries in layout)


def _norm(key: NestedKey) -> tuple:
    return key if isinstance(key, tuple) else (key,)


def _key_in(key: NestedKey, keys) -> bool:
    """Whether ``key`` (str or tuple) is among ``keys``, with ``"a"`` and ``("a",)`` equal."""
    return _norm(key) in {_norm(k) for k in keys}
