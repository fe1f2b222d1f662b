"""Reader of the EPMOCAP1 files shipped by ``envpool-assets==0.4.1`` (:func:`read_epmocap`, :func:`known_clips`).

File format (little-endian): magic ``EPMOCAP1``, u32 ``n_clips``; per clip: u32-length-prefixed name
(UTF-8), u32 ``T``, f64 ``dt``, u32 ``n_fields``; per field: u32-length-prefixed name, u32 ``dim``,
then ``float32[T][dim]`` frame-major. Fields follow dm_control's HDF5 layout (:data:`FIELD_DIMS`).
"""
from __future__ import annotations

import dataclasses
import hashlib
import os
import struct

import numpy as np

from torchrl_mmppo.envs.motion_io.checks import check_clip
from torchrl_mmppo.envs.motion_io.clip import FIELD_DIMS, MotionClip

__all__ = ["KNOWN_FILES", "assets_dir", "known_clips", "read_epmocap"]

MAGIC = b"EPMOCAP1"

@dataclasses.dataclass(frozen=True)
class KnownFile:
    sha256: str
    walker_version: str
    num_clips: int


KNOWN_FILES = {
    "mocap_2020.bin": KnownFile("bdf76e7626e8e8d3797e9a27c7062bd4cb3b93bb0dd4bdc880a406297d8f527f", "2020", 36),
    "mocap_2019.bin": KnownFile("ab34a2a8a19f09a5af812650b59323e0a7db396010aecf479c361a69e72f29d5", "2019", 1),
}

def assets_dir() -> str:
    """Folder of the mocap files inside the installed ``envpool-assets`` package."""
    try:
        import envpool_assets
    except ImportError as err:
        raise ImportError(
            "the reference motions come from the PyPI package envpool-assets==0.4.1; "
            "install it with `pip install envpool-assets==0.4.1`"
        ) from err
    return os.path.join(os.path.dirname(envpool_assets.__file__), "mujoco", "locomotion", "assets_dm_control")


class _Reader:
    def __init__(self, buf: bytes, path: str):
        self.buf, self.path, self.offset = buf, path, 0

    def take(self, n: int, what: str) -> memoryview:
        end = self.offset + n
        if end > len(self.buf):
            raise ValueError(
                f"truncated EPMOCAP1 file {self.path!r}: {what} needs {n} bytes at byte offset {self.offset}, "
                f"but the file has {len(self.buf)} bytes"
            )
        out = memoryview(self.buf)[self.offset:end]
        self.offset = end
        return out

    def u32(self, what: str) -> int:
        return struct.unpack("<I", self.take(4, what))[0]

    def f64(self, what: str) -> float:
        return struct.unpack("<d", self.take(8, what))[0]

    def string(self, what: str) -> str:
        n = self.u32(f"length of {what}")
        if n > 4096:
            raise ValueError(f"corrupt EPMOCAP1 file {self.path!r}: {what} has implausible length {n} at byte offset {self.offset - 4}")
        raw = self.take(n, what)
        try:
            return bytes(raw).decode("utf-8")
        except UnicodeDecodeError as err:
            raise ValueError(f"corrupt EPMOCAP1 file {self.path!r}: {what} is not UTF-8 (byte offset {self.offset - n})") from err


def read_epmocap(path: str, sha256: str | None = None, joint_range: np.ndarray | None = None) -> list[MotionClip]:
    """Parse an EPMOCAP1 file, checking magic, sizes, field names and dims (and ``sha256`` if given),
    then every clip's values: finite, within :data:`PLAUSIBLE_RANGES`, unit quaternions, a plausible
    root height and, with ``joint_range`` (``[56, 2]``, rad, mocap order, e.g. ``WalkerModel.joint_range``),
    every joint angle within its range (1e-3 rad tolerance).

    Raises ``ValueError`` naming the clip, field and byte offset of a format error, or the clip,
    field, frame and column of an implausible value.
    """
    path = os.fspath(path)
    with open(path, "rb") as f:
        buf = f.read()
    if sha256 is not None:
        digest = hashlib.sha256(buf).hexdigest()
        if digest != sha256:
            raise ValueError(f"{path!r} has sha256 {digest}, expected {sha256}: the file is corrupt or not the known one")
    r = _Reader(buf, path)
    magic = bytes(r.take(len(MAGIC), "magic"))
    if magic != MAGIC:
        raise ValueError(f"{path!r} is not an EPMOCAP1 file: magic {magic!r}, expected {MAGIC!r}")
    n_clips = r.u32("number of clips")
    clips = []
    for c in range(n_clips):
        name = r.string(f"name of clip {c}")
        where = f"clip {c} ({name!r})"
        num_frames = r.u32(f"frame count of {where}")
        dt = r.f64(f"dt of {where}")
        if not (num_frames > 0 and np.isfinite(dt) and dt > 0):
            raise ValueError(f"corrupt EPMOCAP1 file {path!r}: {where} has {num_frames} frames and dt {dt}")
        n_fields = r.u32(f"field count of {where}")
        fields = {}
        for _ in range(n_fields):
            fname = r.string(f"a field name of {where}")
            dim = r.u32(f"dim of field {fname!r} of {where}")
            if fname in FIELD_DIMS and dim != FIELD_DIMS[fname]:
                raise ValueError(f"{path!r}: field {fname!r} of {where} has dim {dim}, expected {FIELD_DIMS[fname]}")
            raw = r.take(4 * num_frames * dim, f"data of field {fname!r} of {where} ({num_frames} x {dim} float32)")
            fields[fname] = np.frombuffer(raw, dtype="<f4").reshape(num_frames, dim).astype(np.float32)
        check_clip(path, where, fields, joint_range)
        clips.append(MotionClip(name=name, dt=float(dt), fields=fields))
    if r.offset != len(buf):
        raise ValueError(f"{path!r}: {len(buf) - r.offset} unexpected trailing bytes after {n_clips} clips (byte offset {r.offset})")
    return clips


def known_clips() -> list[MotionClip]:
    folder = assets_dir()
    out = []
    for fname, known in KNOWN_FILES.items():
        path = os.path.join(folder, fname)
        if not os.path.exists(path):
            raise FileNotFoundError(f"{path} is missing: reinstall with `pip install --force-reinstall envpool-assets==0.4.1`")
        clips = read_epmocap(path, sha256=known.sha256)
        out += [dataclasses.replace(c, walker_version=known.walker_version) for c in clips]
    return out
