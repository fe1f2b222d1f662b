"""torch.distributed helpers for multi-process training (``torchrun``; gloo on CPU, NCCL on GPU).

Every rank collects its own data with its own seed; these helpers keep the learners in lock-step:
parameters are broadcast from rank 0 once at the start, gradients of every optimiser (actor-critic,
DAgger, AMP, RND) are averaged before each step, and scalars such as the adaptive-LR KL are averaged
so every rank takes the same learning-rate decision. Without an initialised process group every
helper is a no-op, so single-process code calls them unconditionally.

Example:
    >>> import torch
    >>> ctx = DistContext.from_env()  # no torchrun variables: a single process
    >>> ctx.world_size, ctx.rank, ctx.is_rank0
    (1, 0, True)
    >>> p = torch.nn.Parameter(torch.ones(2)); p.grad = torch.full((2,), 3.0)
    >>> ctx.all_reduce_grads([p]); p.grad
    tensor([3., 3.])
"""
from __future__ import annotations

import os
from collections.abc import Iterable
from dataclasses import dataclass

import torch
import torch.distributed as dist

__all__ = ["DistContext"]


def _resolve_device(device: str, local_rank: int) -> torch.device:
    """``run.device`` as a torch device: ``"auto"`` is CUDA where available; CUDA without a GPU is an error."""
    if device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    dev = torch.device(device)
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise RuntimeError("run.device='cuda' but CUDA is not available: set run.device=cpu, or run.device=auto "
                               "to use a GPU only where there is one")
        dev = torch.device("cuda", local_rank)
        torch.cuda.set_device(dev)
    return dev


@dataclass
class DistContext:
    """Rank, world size and device of this process, with collective helpers (no-ops when world_size is 1)."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    device: torch.device = torch.device("cpu")
    initialized_here: bool = False

    @classmethod
    def from_env(cls, device: str = "cpu") -> "DistContext":
        """Initialise from torchrun's ``RANK``/``WORLD_SIZE``/``LOCAL_RANK`` (gloo on CPU, NCCL on CUDA).

        ``device="auto"`` picks CUDA when available. A single process (no ``WORLD_SIZE`` or 1) gets a
        context without a process group.
        """
        world = int(os.environ.get("WORLD_SIZE", "1"))
        rank = int(os.environ.get("RANK", "0"))
        local = int(os.environ.get("LOCAL_RANK", "0"))
        dev = _resolve_device(device, local)
        if world == 1:
            return cls(0, 1, 0, dev, False)
        here = False
        if not dist.is_initialized():
            dist.init_process_group(backend="nccl" if dev.type == "cuda" else "gloo", rank=rank, world_size=world)
            here = True
        return cls(dist.get_rank(), dist.get_world_size(), local, dev, here)

    @classmethod
    def single(cls, device: str = "cpu") -> "DistContext":
        """One process and no process group on ``device`` (``"cpu"``, ``"cuda"``, ``"auto"``): a trainer built without a context.

        Example:
            >>> DistContext.single("cpu").device, DistContext.single("auto").world_size
            (device(type='cpu'), 1)
        """
        return cls(device=_resolve_device(device, 0))

    @property
    def is_rank0(self) -> bool:
        return self.rank == 0

    @property
    def active(self) -> bool:
        return self.world_size > 1 and dist.is_initialized()

    def broadcast_parameters(self, modules: Iterable[torch.nn.Module]) -> None:
        """Copy every parameter and floating buffer of ``modules`` from rank 0 to all ranks."""
        if not self.active:
            return
        for module in modules:
            for tensor in list(module.parameters()) + [b for b in module.buffers() if b.is_floating_point()]:
                dist.broadcast(tensor.data, src=0)

    def broadcast_tensors(self, tensors: Iterable[torch.Tensor]) -> None:
        if not self.active:
            return
        for tensor in tensors:
            dist.broadcast(tensor.data, src=0)

    def all_reduce_grads(self, params: Iterable[torch.nn.Parameter]) -> None:
        """Average ``.grad`` of ``params`` across ranks (one flattened all-reduce; missing grads count as 0)."""
        if not self.active:
            return
        params = [p for p in params if p.requires_grad]
        if not params:
            return
        flat = torch.cat([(p.grad if p.grad is not None else torch.zeros_like(p)).reshape(-1) for p in params])
        dist.all_reduce(flat, op=dist.ReduceOp.SUM)
        flat /= self.world_size
        offset = 0
        for p in params:
            n = p.numel()
            chunk = flat[offset: offset + n].view_as(p)
            if p.grad is None:
                p.grad = chunk.clone()
            else:
                p.grad.copy_(chunk)
            offset += n

    def mean(self, value: float | torch.Tensor) -> float:
        """Average a scalar across ranks (e.g. the KL of the adaptive learning-rate rule)."""
        if not self.active:
            return float(value)
        t = torch.as_tensor(float(value), dtype=torch.float64, device=self.device)
        dist.all_reduce(t, op=dist.ReduceOp.SUM)
        return float(t) / self.world_size

    def barrier(self) -> None:
        if self.active:
            dist.barrier()

    def close(self) -> None:
        if self.initialized_here and dist.is_initialized():
            dist.destroy_process_group()
            self.initialized_here = False
