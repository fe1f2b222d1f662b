"""torch thread counts for the two phases of an iteration: collection and learning.

Collection shares the cores with the physics thread pool, so it runs with ``run.num_threads``
(1 by default); during the learner phase that pool is idle and the update may use every core.

Example:
    >>> import torch
    >>> before = torch.get_num_threads()
    >>> with torch_threads(1):
    ...     torch.get_num_threads()
    1
    >>> torch.get_num_threads() == before
    True
    >>> learner_threads(3, world_size=4)
    3
"""
from __future__ import annotations

import contextlib
import os

import torch

__all__ = ["learner_threads", "torch_threads", "usable_cores"]


def usable_cores() -> int:
    """The cores this process may run on (its CPU affinity where the OS reports it)."""
    if hasattr(os, "sched_getaffinity"):
        return max(1, len(os.sched_getaffinity(0)))
    return max(1, os.cpu_count() or 1)


def learner_threads(setting: int | None, world_size: int = 1) -> int:
    """``setting`` itself, or for ``None`` the usable cores shared among ``world_size`` ranks."""
    if setting is not None:
        if setting < 1:
            raise ValueError(f"update_threads must be >= 1 or None, got {setting}")
        return int(setting)
    return max(1, usable_cores() // max(1, world_size))


@contextlib.contextmanager
def torch_threads(num_threads: int):
    """Run the block with ``torch.set_num_threads(num_threads)``; restore the previous count after."""
    before = torch.get_num_threads()
    if num_threads != before:
        torch.set_num_threads(num_threads)
    try:
        yield
    finally:
        if torch.get_num_threads() != before:
            torch.set_num_threads(before)
