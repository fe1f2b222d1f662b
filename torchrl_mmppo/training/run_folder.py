"""The run folder's bookkeeping: ``run.json`` (what was asked, and the history of changes), the lock
file that keeps two processes from training into one folder, and telling a run folder from any other.

``run.json`` holds ``stages``, ``init_from``, ``world_size`` and ``history``: one entry per
``--resume`` that changed the configuration (``--set``, ``--config``, ``--precision``), with the
dotted keys changed (``[old, new]``) and where each stage stood. It is written atomically; a
damaged one raises :class:`RunError` naming the file.

:class:`RunLock` creates ``run.lock`` (holding the owner's pid, host and start time) atomically and
exclusively. A second process that finds the lock of a live process refuses to start; a lock left
by a process that no longer exists (``kill -9``, a power cut) is detected, reported and cleared.

Example:
    >>> import tempfile
    >>> from pathlib import Path
    >>> root = Path(tempfile.mkdtemp())
    >>> write_run_json(root, {"stages": [1, 2], "init_from": None, "world_size": 1, "history": []})
    >>> read_run_json(root)["stages"]
    [1, 2]
    >>> with RunLock(root) as lock:
    ...     lock.owner()["pid"] == os.getpid()
    True
    >>> (root / "run.lock").exists()
    False
"""
from __future__ import annotations

import json
import logging
import os
import shutil
import socket
import time
from pathlib import Path
from typing import Any

from torchrl_mmppo.training.atomic import atomic_write
from torchrl_mmppo.training.trainer import RunError

__all__ = ["RUN_ENTRIES", "RunLock", "read_run_json", "write_run_json", "is_run_folder", "clear_run_folder",
           "resumed_at", "history_rows", "as_trained"]

logger = logging.getLogger(__name__)

#: What a run writes into its folder (``--overwrite`` deletes exactly these).
RUN_ENTRIES = ("config.yaml", "run.json", "stage1", "stage2", "plots", "media", "report.md", "eval", "renders")


def is_run_folder(root: str | Path) -> bool:
    """True when ``root`` holds any of a run's entries (:data:`RUN_ENTRIES`).

    Example:
        >>> import tempfile
        >>> is_run_folder(tempfile.mkdtemp())
        False
    """
    root = Path(root)
    return any((root / name).exists() for name in RUN_ENTRIES)


def clear_run_folder(root: str | Path) -> list[str]:
    """Delete a run's entries from ``root`` (nothing else in it); return the names deleted.

    Example:
        >>> import tempfile
        >>> from pathlib import Path
        >>> root = Path(tempfile.mkdtemp())
        >>> (root / "report.md").write_text("old")
        3
        >>> (root / "notes.txt").write_text("mine")
        4
        >>> clear_run_folder(root), sorted(p.name for p in root.iterdir())
        (['report.md'], ['notes.txt'])
    """
    root = Path(root)
    removed = []
    for name in RUN_ENTRIES:
        path = root / name
        if path.is_dir() and not path.is_symlink():
            shutil.rmtree(path)
        elif path.exists() or path.is_symlink():
            path.unlink()
        else:
            continue
        removed.append(name)
    return removed


def read_run_json(root: str | Path) -> dict[str, Any]:
    """The run's ``run.json``; a missing, empty or damaged file raises :class:`RunError` naming it.

    Example:
        >>> import tempfile
        >>> from pathlib import Path
        >>> root = Path(tempfile.mkdtemp())
        >>> (root / "run.json").write_text("")
        0
        >>> try:
        ...     read_run_json(root)
        ... except RunError as err:
        ...     print("run.json' is empty" in str(err))
        True
    """
    path = Path(root) / "run.json"
    if not path.is_file():
        raise RunError(f"{str(path)!r} does not exist: {str(root)!r} is not a run folder written by `train`")
    fix = ('rewrite it, e.g. {"stages": [1, 2], "init_from": null, "world_size": 1} for a two-stage run, '
           "or start a new run")
    try:
        data = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        what = "empty" if path.stat().st_size == 0 else f"not valid JSON ({err})"
        raise RunError(f"{str(path)!r} is {what}; it records which stages the run trains: {fix}") from err
    stages = data.get("stages") if isinstance(data, dict) else None
    if not (isinstance(stages, list) and stages and all(s in (1, 2) for s in stages)):
        raise RunError(f"{str(path)!r}: expected a mapping with 'stages' a list of 1 and/or 2, got {data!r}; {fix}")
    data.setdefault("init_from", None)
    data.setdefault("world_size", 1)
    data.setdefault("history", [])
    return data


def write_run_json(root: str | Path, data: dict[str, Any]) -> None:
    """Write ``run.json`` atomically."""
    atomic_write(Path(root) / "run.json", json.dumps(data, indent=2) + "\n")


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # exists, owned by another user
        return True
    return True


class RunLock:
    """An exclusive ``run.lock`` in a run folder, holding the owner's pid (see the module docstring).

    Use as a context manager, or :meth:`acquire` / :meth:`release`. :meth:`acquire` raises
    :class:`RunError` naming the pid when a live process holds the lock.

    Example:
        >>> import tempfile
        >>> lock = RunLock(tempfile.mkdtemp()).acquire()
        >>> try:
        ...     RunLock(lock.root).acquire()
        ... except RunError as err:
        ...     print("in use by process" in str(err))
        True
        >>> lock.release()
    """

    def __init__(self, root: str | Path):
        self.root = Path(root)
        self.path = self.root / "run.lock"
        self._held = False

    def owner(self) -> dict[str, Any] | None:
        """The lock file's ``{"pid", "host", "started"}``, or None when absent or unreadable."""
        try:
            data = json.loads(self.path.read_text())
        except (OSError, ValueError):
            return None
        return data if isinstance(data, dict) and isinstance(data.get("pid"), int) else None

    def _create(self) -> bool:
        """Create the lock file with its content in one step (link of a finished temp file)."""
        self.root.mkdir(parents=True, exist_ok=True)
        tmp = self.root / f".run.lock.{os.getpid()}.tmp"
        info = {"pid": os.getpid(), "host": socket.gethostname(), "started": time.strftime("%Y-%m-%dT%H:%M:%S%z")}
        with open(tmp, "w") as f:
            f.write(json.dumps(info))
        try:
            os.link(tmp, self.path)  # fails if the lock exists: exclusive, and never seen half-written
            return True
        except FileExistsError:
            return False
        finally:
            tmp.unlink(missing_ok=True)

    def check(self) -> None:
        """Raise :class:`RunError` if a live process holds the lock (read-only: a stale lock stays)."""
        owner = self.owner()
        if owner is None:
            return
        here = owner.get("host") == socket.gethostname()
        if not here or _pid_alive(owner["pid"]):
            where = "" if here else f" on host {owner.get('host')!r}"
            raise RunError(
                f"{str(self.root)!r} is in use by process {owner['pid']}{where} (lock file {str(self.path)!r}, "
                f"since {owner.get('started')}): wait for it to finish, or, if that process is gone, delete the lock file"
            )

    def acquire(self) -> "RunLock":
        for _ in range(3):
            if self._create():
                self._held = True
                return self
            self.check()
            owner = self.owner()
            if owner is not None:
                logger.warning("clearing the stale lock %s of process %d, which no longer exists",
                               self.path, owner["pid"])
            else:
                logger.warning("clearing the unreadable lock file %s", self.path)
            self.path.unlink(missing_ok=True)
        raise RunError(f"could not take the lock {str(self.path)!r}: another process keeps re-creating it")

    def release(self) -> None:
        if self._held:
            owner = self.owner()
            if owner is not None and owner["pid"] == os.getpid():
                self.path.unlink(missing_ok=True)
            self._held = False

    def __enter__(self) -> "RunLock":
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()


def resumed_at(progress: dict[str, int], iterations: dict[int, int]) -> str:
    """Where a ``--resume`` recorded with ``progress`` (``{"stage1": iterations done, ...}``) took effect, in words.

    ``iterations`` is each stage's iteration count; iterations are numbered from 0, as in ``metrics.csv``.

    Example:
        >>> resumed_at({"stage1": 2}, {1: 3, 2: 3}), resumed_at({"stage1": 3}, {1: 3, 2: 3}), resumed_at({}, {1: 3})
        ('stage 1, iteration 2', "stage 2's start", "stage 1's start")
    """
    stages = sorted(iterations)
    started = sorted(int(k.removeprefix("stage")) for k in progress)
    if not started:
        return f"stage {stages[0]}'s start"
    s = started[-1]
    done = int(progress[f"stage{s}"])
    later = [t for t in stages if t > s]
    if done >= iterations.get(s, done + 1):
        return f"stage {later[0]}'s start" if later else f"the end of stage {s} (nothing trained after it)"
    return f"stage {s}, iteration {done}"


def history_rows(history: list[dict], iterations: dict[int, int]) -> list[tuple[str, str, str]]:
    """``(where it took effect, key, "old -> new")`` for every change recorded in ``run.json``'s ``history``
    (and every configuration recovered from a checkpoint), oldest first.

    Example:
        >>> history_rows([{"progress": {"stage1": 2}, "changes": {"run.seed": [0, 5]}}], {1: 3})
        [('stage 1, iteration 2', 'run.seed', '0 -> 5')]
    """
    rows = []
    for entry in history:
        where = resumed_at(entry.get("progress", {}), iterations)
        rows += [(where, key, f"{old!r} -> {new!r}" if isinstance(old, str) or isinstance(new, str) else f"{old} -> {new}")
                 for key, (old, new) in entry.get("changes", {}).items()]
        if entry.get("recovered_config"):
            rows.append((where, "config.yaml", f"recovered: {entry['recovered_config']}"))
    return rows


def as_trained(history: list[dict], key: str, final: Any, iterations: dict[int, int]) -> str:
    """The value of ``key`` as the run trained with it: ``final`` when never changed on ``--resume``, else
    each value with where it took effect.

    Example:
        >>> as_trained([{"progress": {"stage1": 2}, "changes": {"run.seed": [0, 5]}}], "run.seed", 5, {1: 3, 2: 3})
        '0 until stage 1, iteration 2; 5 from stage 1, iteration 2 (changed on --resume)'
    """
    values, wheres = [], []
    for entry in history:
        change = entry.get("changes", {}).get(key)
        if change is not None:
            if not values:
                values.append(change[0])
            values.append(change[1])
            wheres.append(resumed_at(entry.get("progress", {}), iterations))
    if not values:
        return str(final)
    parts = [f"{values[0]} until {wheres[0]}"] + [f"{v} from {w}" for v, w in zip(values[1:], wheres)]
    return "; ".join(parts) + " (changed on --resume)"
