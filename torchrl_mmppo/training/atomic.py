"""Crash-safe writes for every file of a run folder: write a temporary file, fsync, rename.

:func:`atomic_write_with` calls ``write(f)`` on a temporary file in the target's folder, flushes and
fsyncs it, ``os.replace``-s it over the target and fsyncs the folder. A ``kill -9`` (or a full disk)
at any moment leaves either the old file or the new one under the target's name, never an empty or
half-written one; the temporary file (``.<name>.<random>.tmp``) of an interrupted write is removed
when the writing process raises and ignored by readers otherwise. :func:`atomic_write` does the same
for ``str`` or ``bytes`` content. Checkpoints, ``config.yaml``, ``run.json``, ``eval.json``,
``metrics.csv``, ``report.md`` and the plots are all written through these two functions.

Example:
    >>> import tempfile
    >>> from pathlib import Path
    >>> path = Path(tempfile.mkdtemp()) / "config.yaml"
    >>> _ = atomic_write(path, "seed: 0\\n")
    >>> path.read_text()
    'seed: 0\\n'
    >>> sorted(p.name for p in path.parent.iterdir())   # no temporary file left behind
    ['config.yaml']
"""
from __future__ import annotations

import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import BinaryIO

__all__ = ["atomic_write", "atomic_write_with", "fsync_dir"]


def fsync_dir(path: str | Path) -> None:
    """fsync a folder so that a rename inside it survives a power cut (a no-op where unsupported)."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def atomic_write_with(path: str | Path, write: Callable[[BinaryIO], object]) -> Path:
    """Call ``write(f)`` on a temporary binary file next to ``path``, then atomically rename it onto ``path``.

    Example:
        >>> import json, tempfile
        >>> from pathlib import Path
        >>> path = Path(tempfile.mkdtemp()) / "run.json"
        >>> _ = atomic_write_with(path, lambda f: f.write(json.dumps({"stages": [1, 2]}).encode()))
        >>> json.loads(path.read_text())
        {'stages': [1, 2]}
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    fsync_dir(path.parent)
    return path


def atomic_write(path: str | Path, data: str | bytes) -> Path:
    """Write ``data`` (text is UTF-8 encoded) to ``path`` atomically; see the module docstring.

    Example:
        >>> import tempfile
        >>> from pathlib import Path
        >>> path = atomic_write(Path(tempfile.mkdtemp()) / "report.md", "# report\\n")
        >>> path.read_text()
        '# report\\n'
    """
    if isinstance(data, str):
        data = data.encode("utf-8")
    if not isinstance(data, (bytes, bytearray)):
        raise TypeError(f"atomic_write writes str or bytes, got {type(data).__name__}")
    return atomic_write_with(path, lambda f: f.write(data))
