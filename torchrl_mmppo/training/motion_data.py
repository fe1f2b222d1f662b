"""The motion data of a run: the library ``env.motions`` names, and the record (path, sha256) that ties a run to it.

``env.motions`` is ``None`` (the 36 bundled clips) or a motion file or folder
(:func:`~torchrl_mmppo.envs.motion_io.motion_files`). A new run reads and checks every stage's data and
clip ids before it writes anything (:func:`~torchrl_mmppo.training.preflight.check_run_inputs`), then
records each file's absolute path and sha256 in ``run.json`` (:func:`record_run_data`, ``"motions"``); ``--resume``, ``eval``, ``render`` and ``export`` check the files
against that record (:func:`check_checkpoint_motions`), ``play`` against the copy in ``policy.json``, and
refuse, naming the file, when one is missing or changed: a policy is evaluated on the data it was trained on.
"""
from __future__ import annotations

import json
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

__all__ = ["run_library", "split_clips", "motion_record", "record_run_data", "check_checkpoint_motions"]

_CACHE: dict[tuple, tuple[list, list[str]]] = {}


def _read(path: str):
    """``(clips, files)`` of a motion path, read once per process while its files stay unchanged."""
    from torchrl_mmppo.envs.motion_io import motion_files, read_motions

    files = motion_files(path)
    key = tuple((f, os.stat(f).st_size, os.stat(f).st_mtime_ns) for f in files)
    if key not in _CACHE:
        _CACHE.clear()
        _CACHE[key] = (read_motions(path), files)
    return _CACHE[key]


def run_library(motions: str | None, clips: Sequence[str] | None = None, device="cpu"):
    """The :class:`~torchrl_mmppo.envs.motions.MotionLibrary` of ``env.motions`` (``None``: the bundled clips),
    restricted to ``clips`` (``None``: all of them).

    Example:
        >>> run_library(None, clips=["CMU_016_22"]).clip_ids
        ['CMU_016_22']
    """
    from torchrl_mmppo.envs.motion_io import select_clips
    from torchrl_mmppo.envs.motions import MotionLibrary

    if motions is None:
        return MotionLibrary(clips=clips, device=device)
    found, files = _read(motions)
    return MotionLibrary.from_clips(select_clips(found, clips, f"env.motions={motions!r}"), device, sources=files)


def split_clips(env_config) -> tuple[list[str], list[str]]:
    """``(training clip ids, held-out clip ids)`` of an :class:`~torchrl_mmppo.training.config.EnvConfig`.

    The training clips are ``env.clips`` (``None``: every clip of the library, ``env.motions``' or the
    bundled one) minus ``env.eval_clips``.
    Unknown ids raise ``KeyError`` listing the available ones.

    Example:
        >>> from torchrl_mmppo.training.config import EnvConfig
        >>> train, held_out = split_clips(EnvConfig(eval_clips=["CMU_016_22"]))
        >>> len(train), held_out
        (35, ['CMU_016_22'])
    """
    every = list(run_library(env_config.motions).clip_ids)
    held_out = list(env_config.eval_clips or [])
    unknown = [c for c in [*(env_config.clips or []), *held_out] if c not in every]
    if unknown:
        raise KeyError(f"unknown clip id(s) {unknown}; available: {every}")
    train = [c for c in (env_config.clips or every) if c not in held_out]
    return train, held_out


def motion_record(env_configs) -> list[dict[str, Any]]:
    """``[{"path": absolute path, "sha256": hex}]`` of every motion file the env configs name (``[]``: bundled data).

    Example:
        >>> from torchrl_mmppo.training.config import EnvConfig
        >>> motion_record([EnvConfig()])
        []
    """
    from torchrl_mmppo.envs.motion_io import file_sha256, motion_files

    seen: dict[str, str] = {}
    for e in env_configs:
        if e.motions is not None:
            for f in motion_files(e.motions):
                path = str(Path(f).resolve())
                seen.setdefault(path, file_sha256(path))
    return [{"path": p, "sha256": h} for p, h in seen.items()]


def record_run_data(cfg, stages: Sequence[int]) -> list[dict[str, Any]]:
    """Make ``env.motions`` absolute in ``cfg`` (so ``eval`` from another folder finds it) and return the
    run's :func:`motion_record` for ``stages``.

    The data itself (readable files, known clip ids, something left to train on) is checked before this,
    with every other data-dependent setting, by
    :func:`~torchrl_mmppo.training.preflight.check_run_inputs`.

    Example:
        >>> from torchrl_mmppo.training import make_config
        >>> record_run_data(make_config("smoke"), [1, 2])  # the bundled clips: nothing to record
        []
    """
    for s in (1, 2):
        e = cfg.stage(s).env
        if e.motions is not None:
            e.motions = str(Path(e.motions).expanduser().resolve())
    return motion_record([cfg.stage(s).env for s in stages])


def check_checkpoint_motions(ckpt) -> None:
    """Check the motion files recorded in the ``run.json`` of a checkpoint's run folder (if it has one).

    Raises :class:`~torchrl_mmppo.envs.motion_io.MotionFileError` naming a missing or changed file.

    Example:
        >>> import tempfile
        >>> check_checkpoint_motions(Path(tempfile.mkdtemp()) / "stage1" / "checkpoints" / "ckpt.pt")  # no run.json
    """
    from torchrl_mmppo.envs.motion_io import check_files

    for folder in list(Path(ckpt).resolve().parents)[:3]:
        path = folder / "run.json"
        if path.is_file():
            try:
                record = json.loads(path.read_text()).get("motions", [])
            except (json.JSONDecodeError, UnicodeDecodeError, AttributeError):
                return  # a damaged run.json is reported by whoever reads the run
            check_files(record, str(path))
            return
