"""Motion sources: readers that turn files into the same :class:`MotionClip` s, and the one dispatcher over them.

* :mod:`~torchrl_mmppo.envs.motion_io.epmocap`: the EPMOCAP1 files shipped by ``envpool-assets`` (``.bin``);
* :mod:`~torchrl_mmppo.envs.motion_io.hdf5`: dm_control's HDF5 mocap files (``.h5`` / ``.hdf5``), read and written;
* :mod:`~torchrl_mmppo.envs.motion_io.trajectories`: joint trajectories (``.npz`` / ``.csv``), resampled and
  completed by forward kinematics.

Every reader runs :func:`~torchrl_mmppo.envs.motion_io.checks.check_clip` on every clip.
:class:`~torchrl_mmppo.envs.motions.MotionLibrary` is the one in-memory form every other part uses.
"""
from __future__ import annotations

import hashlib
import os
from collections.abc import Sequence
from pathlib import Path

from torchrl_mmppo.envs.motion_io.clip import MotionClip

__all__ = ["MOTION_SUFFIXES", "MotionFileError", "check_files", "motion_files", "read_motions", "file_sha256",
           "select_clips"]

#: File suffixes :func:`read_motions` reads, and their reader.
MOTION_SUFFIXES = {".h5": "hdf5", ".hdf5": "hdf5", ".npz": "trajectory", ".bin": "epmocap"}


def motion_files(path) -> list[str]:
    """The motion files of ``path``: the file itself, or a folder's files with a :data:`MOTION_SUFFIXES` suffix
    (sorted; sub-folders are not searched). Raises naming the path when there is none.

    Example:
        >>> from torchrl_mmppo.envs.motion_io.epmocap import assets_dir
        >>> [Path(f).name for f in motion_files(assets_dir())]
        ['mocap_2019.bin', 'mocap_2020.bin']
    """
    p = Path(path).expanduser()
    if not p.exists():
        raise FileNotFoundError(f"motion path {str(p)!r} does not exist: pass a .h5 / .npz / .bin file or a folder of them")
    if p.is_dir():
        files = sorted(str(f) for f in p.iterdir() if f.is_file() and f.suffix.lower() in MOTION_SUFFIXES)
        if not files:
            raise ValueError(f"motion folder {str(p)!r} holds no {'/'.join(MOTION_SUFFIXES)} file")
        return files
    if p.suffix.lower() not in MOTION_SUFFIXES:
        hint = (" (a CSV holds no frame rate: convert it with `python -m torchrl_mmppo clips --motions FILE.csv --fps N "
                "--save FILE.h5`, or MotionLibrary.from_trajectories(path, fps=...))") if p.suffix.lower() == ".csv" else ""
        raise ValueError(f"motion file {str(p)!r}: unknown suffix {p.suffix!r}, expected one of "
                         f"{sorted(MOTION_SUFFIXES)}{hint}")
    return [str(p)]


def file_sha256(path) -> str:
    """Hex sha256 of a file's bytes (what a run records of each motion file).

    Example:
        >>> import os
        >>> from torchrl_mmppo.envs.motion_io.epmocap import KNOWN_FILES, assets_dir
        >>> file_sha256(os.path.join(assets_dir(), "mocap_2020.bin")) == KNOWN_FILES["mocap_2020.bin"].sha256
        True
    """
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def read_motions(path, walker_version: str = "2020") -> list[MotionClip]:
    """Every clip of a motion file or folder (:func:`motion_files`), each file by its reader, all checked.

    A clip id found in two files raises, naming both. ``walker_version`` is the walker the clips must be
    fitted to (HDF5 files state it; of EPMOCAP1 files, the two known ones).

    Example:
        >>> import tempfile, os
        >>> from torchrl_mmppo.envs.motions import MotionLibrary
        >>> folder = tempfile.mkdtemp()
        >>> MotionLibrary(clips=["CMU_016_22"]).save_hdf5(os.path.join(folder, "a.h5"))
        >>> [c.name for c in read_motions(folder)]
        ['CMU_016_22']
    """
    from torchrl_mmppo.envs.motion_io.epmocap import KNOWN_FILES, read_epmocap
    from torchrl_mmppo.envs.motion_io.hdf5 import read_hdf5
    from torchrl_mmppo.envs.motion_io.trajectories import read_trajectory

    clips, seen = [], {}
    for f in motion_files(path):
        kind = MOTION_SUFFIXES[Path(f).suffix.lower()]
        if kind == "hdf5":
            found = read_hdf5(f, walker_version=walker_version)
        elif kind == "trajectory":
            found = [read_trajectory(f)]
        else:
            found = read_epmocap(f)
            fitted = {k.sha256: k.walker_version for k in KNOWN_FILES.values()}.get(file_sha256(f), walker_version)
            if fitted != walker_version:
                raise ValueError(f"{f!r} holds clips fitted to the {fitted} CMU walker, not {walker_version}: the env "
                                 "simulates the V2020 walker; use mocap_2020.bin or an HDF5 file of CMU_2020 clips")
        for c in found:
            if c.name in seen:
                raise ValueError(f"clip id {c.name!r} is in both {seen[c.name]!r} and {f!r}: rename one "
                                 "(a .npz's clip_id, an HDF5 group) or remove it")
            seen[c.name] = f
        clips += found
    return clips


def select_clips(clips: Sequence[MotionClip], ids: Sequence[str] | None, where: str) -> list[MotionClip]:
    """``clips`` restricted to ``ids`` in that order (``None``: all); an unknown id raises naming ``where``.

    Example:
        >>> from torchrl_mmppo.envs.motion_io.epmocap import known_clips
        >>> [c.name for c in select_clips(known_clips(), ["CMU_069_01", "CMU_016_22"], "the bundled files")]
        ['CMU_069_01', 'CMU_016_22']
    """
    if ids is None:
        return list(clips)
    if isinstance(ids, str):
        raise TypeError(f"clips must be a list of clip ids, got the string {ids!r}")
    by_name = {c.name: c for c in clips}
    unknown = [i for i in ids if i not in by_name]
    if unknown:
        raise KeyError(f"unknown clip id(s) {unknown} in {where}; available: {sorted(by_name)}")
    if len(set(ids)) != len(ids):
        raise ValueError(f"clip ids must be unique, got {list(ids)}")
    return [by_name[i] for i in ids]




class MotionFileError(ValueError):
    """A recorded motion file is missing or differs from the one recorded (:func:`check_files`)."""


def check_files(record: Sequence[dict] | None, where: str) -> None:
    """Refuse, naming the file, when a file of ``record`` (``[{"path", "sha256"}]``) is missing or changed.

    ``where`` names the record (``"run.json"``, ``"policy.json"``) in the message.

    Example:
        >>> check_files([], "run.json")
        >>> try:
        ...     check_files([{"path": "/nowhere/walks.h5", "sha256": "0" * 64}], "run.json")
        ... except MotionFileError as err:
        ...     print(str(err).split(": restore")[0])
        motion file '/nowhere/walks.h5' (recorded in run.json) is missing
    """
    for entry in record or ():
        path, want = entry["path"], entry["sha256"]
        if not os.path.isfile(path):
            raise MotionFileError(f"motion file {path!r} (recorded in {where}) is missing: restore it (sha256 {want}); "
                                  "the run was trained on it")
        got = file_sha256(path)
        if got != want:
            raise MotionFileError(f"motion file {path!r} changed since the run was trained (sha256 {got}, {where} "
                                  f"records {want}): restore the original, or train a new run on the new data")
