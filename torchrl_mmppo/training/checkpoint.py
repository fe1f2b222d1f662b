"""Atomic, rotating training checkpoints and the RNG state they carry.

:class:`CheckpointManager` writes ``ckpt_<iteration>.pt`` files into one folder. A write goes to a
temporary file in the same folder, is flushed and fsync'ed, then ``os.replace``-d over the final name
(and the folder is fsync'ed), so a ``kill -9`` at any moment leaves either the previous checkpoint or
the new one, never a half-written file under a checkpoint name. Only the last ``keep`` are kept.

A checkpoint is one ``torch.save``'d dict: whatever the trainer puts in (weights, optimisers,
normalisers, schedules, counters) plus :func:`rng_state` (torch, numpy, python; CUDA where present).
Loading a damaged file raises :class:`CheckpointError` naming the file and the earlier checkpoints.

Example:
    >>> import tempfile, torch
    >>> d = tempfile.mkdtemp()
    >>> mgr = CheckpointManager(d, keep=2)
    >>> for it in range(3):
    ...     _ = mgr.save({"iteration": it, "w": torch.full((2,), float(it))}, it)
    >>> [p.name for p in mgr.list()]
    ['ckpt_00000001.pt', 'ckpt_00000002.pt']
    >>> mgr.load_latest()["iteration"]
    2
"""
from __future__ import annotations

import random
import re
from pathlib import Path
from typing import Any

import numpy as np
import torch

from torchrl_mmppo.training.atomic import atomic_write_with

__all__ = ["CheckpointError", "CheckpointManager", "atomic_torch_save", "rng_state", "set_rng_state"]

_NAME = re.compile(r"^ckpt_(\d+)\.pt$")


class CheckpointError(RuntimeError):
    """A missing, unreadable or incomplete checkpoint."""


def atomic_torch_save(obj: Any, path: str | Path) -> Path:
    """``torch.save`` to a temporary file next to ``path``, fsync, then ``os.replace`` onto ``path``."""
    return atomic_write_with(path, lambda f: torch.save(obj, f))


def rng_state() -> dict[str, Any]:
    """Global RNG states of python, numpy and torch (CPU, and every CUDA device when available)."""
    state = {"python": random.getstate(), "numpy": np.random.get_state(), "torch": torch.get_rng_state()}
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict[str, Any]) -> None:
    """Restore what :func:`rng_state` returned."""
    random.setstate(state["python"])
    np.random.set_state(state["numpy"])
    torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


class CheckpointManager:
    """Rotating checkpoints in one folder (see the module docstring).

    Args:
        directory: folder of the checkpoints (created when missing).
        keep: how many of the latest checkpoints to keep (>= 1).

    Example:
        >>> import tempfile
        >>> manager = CheckpointManager(tempfile.mkdtemp(), keep=2)
        >>> for k in range(3):
        ...     _ = manager.save({"iteration": k}, iteration=k)
        >>> [p.name for p in manager.list()]
        ['ckpt_00000001.pt', 'ckpt_00000002.pt']
    """

    def __init__(self, directory: str | Path, keep: int = 3):
        if keep < 1:
            raise ValueError(f"keep must be >= 1, got {keep}")
        self.directory = Path(directory)
        self.keep = keep

    def path_for(self, iteration: int) -> Path:
        return self.directory / f"ckpt_{iteration:08d}.pt"

    def list(self) -> list[Path]:
        """Checkpoints present, oldest first (temporary files of interrupted writes are ignored)."""
        if not self.directory.is_dir():
            return []
        found = [(int(m.group(1)), p) for p in self.directory.iterdir() if (m := _NAME.match(p.name))]
        return [p for _, p in sorted(found)]

    def latest(self) -> Path | None:
        found = self.list()
        return found[-1] if found else None

    def save(self, state: dict[str, Any], iteration: int) -> Path:
        """Write ``state`` atomically as the checkpoint of ``iteration`` and prune old ones."""
        path = atomic_torch_save(state, self.path_for(iteration))
        for old in self.list()[: -self.keep]:
            old.unlink(missing_ok=True)
        for stale in self.directory.glob(".ckpt_*.tmp"):
            stale.unlink(missing_ok=True)
        return path

    @staticmethod
    def load(path: str | Path, map_location: str | torch.device = "cpu") -> dict[str, Any]:
        """Load one checkpoint; a truncated or corrupt file raises :class:`CheckpointError`."""
        path = Path(path)
        if not path.is_file():
            raise CheckpointError(f"checkpoint {str(path)!r} does not exist")
        try:
            state = torch.load(path, map_location=map_location, weights_only=False)
        except Exception as err:  # torch raises several types for damaged zip archives
            earlier = [p.name for p in CheckpointManager(path.parent).list() if p != path]
            raise CheckpointError(
                f"checkpoint {str(path)!r} is corrupt or truncated ({type(err).__name__}: {err}); "
                f"delete it to resume from an earlier one {earlier}" if earlier else
                f"checkpoint {str(path)!r} is corrupt or truncated ({type(err).__name__}: {err}); "
                "no earlier checkpoint exists in that folder"
            ) from err
        if not isinstance(state, dict) or "iteration" not in state:
            raise CheckpointError(f"checkpoint {str(path)!r} is not a training checkpoint (no 'iteration' entry)")
        return state

    def load_latest(self, map_location: str | torch.device = "cpu") -> dict[str, Any]:
        latest = self.latest()
        if latest is None:
            raise CheckpointError(f"no checkpoint (ckpt_*.pt) in {str(self.directory)!r}")
        return self.load(latest, map_location)
