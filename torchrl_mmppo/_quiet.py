"""Silence one line of torchrl's own logging where we trigger it (not a global filter)."""
from __future__ import annotations

import contextlib
import logging

__all__ = ["quiet_storage_init"]


class _DropStorageInit(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        return not record.getMessage().startswith("Initialized LazyTensorStorage")


@contextlib.contextmanager
def quiet_storage_init():
    """Inside the block, torchrl's ``INFO Initialized LazyTensorStorage ...`` line is dropped.

    The trainer allocates its replay buffer's storage on the first ``extend``; torchrl announces that
    at INFO level, which cuts into the progress bar. Only that message of the ``torchrl`` logger is
    filtered, and only inside the block.

    Example:
        >>> from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
        >>> from tensordict import TensorDict
        >>> import torch
        >>> rb = TensorDictReplayBuffer(storage=LazyTensorStorage(4))
        >>> with quiet_storage_init():
        ...     _ = rb.extend(TensorDict({"x": torch.zeros(4)}, batch_size=[4]))
        >>> len(rb)
        4
    """
    log = logging.getLogger("torchrl")
    drop = _DropStorageInit()
    log.addFilter(drop)
    try:
        yield
    finally:
        log.removeFilter(drop)
