"""A recorder of the torch operations that synchronise the host with a GPU, usable on the CPU.

On a CUDA device these operations wait for the GPU to finish its queued work before the host goes
on: reading a value (``.item()``, ``bool(t)``, ``int(t)``, ``float(t)``, which all reach
``aten._local_scalar_dense``), results whose size depends on the data (``nonzero``, boolean-mask
indexing and assignment, ``masked_select``, ``unique``, ``repeat_interleave`` without an output size)
and copies to the host (``.tolist()``, ``.numpy()``, ``.cpu()``). On the CPU none of them costs
anything, which is why a step path can grow one unnoticed; :class:`HostSyncRecorder` records every
call of them (a ``TorchDispatchMode`` sees each aten operation, the host copies are patched), so a
test on the CPU fails where the step path would synchronise on a GPU
(``tests/envs/test_host_sync.py``).
"""
from __future__ import annotations

import traceback

import torch
from torch.utils._python_dispatch import TorchDispatchMode

__all__ = ["HostSyncRecorder"]

aten = torch.ops.aten

_ALWAYS = {
    aten._local_scalar_dense.default, aten.is_nonzero.default, aten.equal.default,
    aten.nonzero.default, aten.nonzero.out, aten.argwhere.default, aten.masked_select.default,
    aten._unique.default, aten._unique2.default, aten.unique_dim.default, aten.unique_consecutive.default,
    aten.repeat_interleave.Tensor,
}
_INDEXING = {aten.index.Tensor, aten.index_put.default, aten.index_put_.default, aten._index_put_impl_.default}
_HOST_COPIES = ("tolist", "numpy", "cpu")


def _has_bool_index(args) -> bool:
    indices = args[1] if len(args) > 1 else ()
    return any(isinstance(i, torch.Tensor) and i.dtype in (torch.bool, torch.uint8) for i in indices or ())


def _where() -> str:
    """The innermost frame of this repository's code (or of any library) that made the call."""
    frames = [f for f in traceback.extract_stack()[:-3] if "host_sync.py" not in f.filename]
    ours = [f for f in frames if "torchrl_mmppo" in f.filename or ("torchrl/" in f.filename and "_compile" not in f.filename and "tensordict" not in f.filename)]
    f = (ours or frames)[-1]
    return f"{f.filename.split('site-packages/')[-1]}:{f.lineno} ({f.line})"


class HostSyncRecorder(TorchDispatchMode):
    """``with HostSyncRecorder() as rec: ...``; then ``rec.calls`` lists ``(op, where)`` of every synchronising call.

    ``where`` is the innermost frame of this package (else of TorchRL) that made the call.

    Example:
        >>> x = torch.tensor([0.0, 1.0, 2.0])
        >>> with HostSyncRecorder() as rec:
        ...     y = torch.where(x > 0, x, -x).clamp(max=1.5)   # stays on the device
        >>> rec.calls
        []
        >>> with HostSyncRecorder() as rec:
        ...     _ = bool((x > 1).any()), x[x > 0]               # a value read, a data-dependent shape
        >>> [op for op, _ in rec.calls]
        ['aten._local_scalar_dense.default', 'aten.index.Tensor']
    """

    def __init__(self):  # noqa: D107
        super().__init__()
        self.calls: list[tuple[str, str]] = []
        self._saved = {}

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        if func in _ALWAYS or (func in _INDEXING and _has_bool_index(args)):
            self.calls.append((str(func), _where()))
        return func(*args, **kwargs)

    def __enter__(self):
        for name in _HOST_COPIES:
            original = getattr(torch.Tensor, name)
            self._saved[name] = original

            def patched(tensor, *a, _name=name, _original=original, **k):
                self.calls.append((f"Tensor.{_name}", _where()))
                return _original(tensor, *a, **k)

            setattr(torch.Tensor, name, patched)
        return super().__enter__()

    def __exit__(self, *exc):
        for name, original in self._saved.items():
            setattr(torch.Tensor, name, original)
        self._saved.clear()
        return super().__exit__(*exc)
