"""Mixed precision for the networks: bf16 autocast on forward passes, everything downstream in fp32.

:func:`autocast_forward` wraps the forward of every network inside a TorchRL/tensordict module (the
``.module`` of each outermost ``TensorDictModule``) in ``torch.autocast(device, bfloat16)`` and casts
its floating outputs back to float32. The distributions, log-probabilities, losses and optimiser
states therefore stay in fp32 (spec section 11), parameters stay fp32 (state dicts are unchanged),
and modules not passed in (the AMP discriminator, whose gradient penalty must be fp32) are untouched.
bf16 needs no GradScaler; fp16 is not offered.

Example:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from tensordict.nn import TensorDictModule
    >>> m = TensorDictModule(torch.nn.Linear(3, 2), ["x"], ["y"])
    >>> autocast_forward([m], "cpu")
    1
    >>> m(TensorDict({"x": torch.randn(4, 3)}, [4]))["y"].dtype
    torch.float32
"""
from __future__ import annotations

import functools
from collections.abc import Iterable

import torch
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn
from torch.utils._pytree import tree_map

__all__ = ["autocast_forward", "PRECISIONS"]

PRECISIONS = {"fp32": None, "bf16": torch.bfloat16}


def _to_fp32(out):
    return tree_map(lambda t: t.float() if isinstance(t, torch.Tensor) and t.is_floating_point() else t, out)


def _autocast_call(forward, device_type: str, dtype: torch.dtype, *args, **kwargs):
    with torch.autocast(device_type, dtype=dtype):
        out = forward(*args, **kwargs)
    return _to_fp32(out)


def _wrap(module: nn.Module, device_type: str, dtype: torch.dtype) -> None:
    if getattr(module, "_mmppo_autocast", False):
        return
    module.forward = functools.partial(_autocast_call, module.forward, device_type, dtype)
    module._mmppo_autocast = True


def autocast_forward(modules: Iterable[nn.Module], device_type: str, dtype: torch.dtype = torch.bfloat16) -> int:
    """Run the networks inside ``modules`` under autocast; returns how many networks were wrapped.

    Each outermost ``TensorDictModule`` found in each module's tree (looking through
    ``TensorDictSequential`` and ``ProbabilisticActor`` into their steps) has its inner ``nn.Module``
    wrapped (an ``nn.Module`` given directly, outside any ``TensorDictModule``, is wrapped itself).
    """
    count = 0

    def visit(module: nn.Module) -> None:
        nonlocal count
        # a TensorDictSequential (ProbabilisticActor included) is a TensorDictModule whose .module
        # is the ModuleList of its steps, never called itself: look inside it instead
        if (isinstance(module, TensorDictModule) and not isinstance(module, TensorDictSequential)
                and isinstance(module.module, nn.Module)):
            if any(True for _ in module.module.parameters()):
                _wrap(module.module, device_type, dtype)
                count += 1
            return
        for child in module.children():
            visit(child)

    for module in modules:
        before = count
        visit(module)
        if count == before and not isinstance(module, TensorDictModule) and any(True for _ in module.parameters()):
            _wrap(module, device_type, dtype)
            count += 1
    return count
