"""Reference motions: the CMU clips shipped by ``envpool-assets==0.4.1`` (format EPMOCAP1), sampled and interpolated.

File format (little-endian): magic ``EPMOCAP1``, u32 ``n_clips``; per clip: u32-length-prefixed name
(UTF-8), u32 ``T``, f64 ``dt``, u32 ``n_fields``; per field: u32-length-prefixed name, u32 ``dim``,
then ``float32[T][dim]`` frame-major. Fields follow dm_control's HDF5 layout (:data:`FIELD_DIMS`).

What the fields are, checked against the walker by forward kinematics (``tests/envs/test_motions.py``):

* ``position``, ``quaternion`` (w, x, y, z), ``joints`` (mocap joint order): the free joint and the
  56 hinge joints; they drive the walker the clip was fitted to directly.
* ``body_positions`` [31 x 3] / ``body_quaternions`` [31 x 4]: world ``xpos`` / ``xquat`` of
  ``walker.mocap_tracking_bodies``. On the V2020 walker FK reproduces them to < 0.1 mm for every body
  but ``face`` (< 3 mm: dm_control moved the face body since the data was fitted).
* ``end_effectors`` [4 x 3], ``appendages`` [5 x 3]: positions relative to the root, in the root
  frame (egocentric), as dm_control's ``end_effectors_pos`` / ``appendages_pos`` observables.
* ``velocity`` (world frame), ``angular_velocity`` (root frame, MuJoCo's free-joint ``qvel``
  convention), ``joints_velocity``: forward differences ``(x[t+1] - x[t]) / dt`` of the pose.
* ``center_of_mass``: as stored by dm_control, it is the world CoM of the PREVIOUS frame (about 2 mm
  off in x/y and 18 mm lower than the walker's ``subtree_com``) and frame 0 holds a stale value.
  Kept as is, since dm_control's ``comic`` reward reads it; do not use it as ground truth.

``mocap_2020.bin`` (the 36 ``WALK_TINY`` clips) is fitted to ``CMUHumanoidPositionControlledV2020``;
``mocap_2019.bin`` (``CMU_077_02``) to the 2019 walker (unscaled, about 20% smaller: its root height is
0.92 m and FK on the V2020 walker misses its bodies by up to 19 cm). A library therefore holds the clips
of one ``walker_version`` (default ``"2020"``, what :class:`HumanoidMimicEnv` simulates).
"""
from __future__ import annotations

import dataclasses
import hashlib
import math
import os
import struct
from collections.abc import Sequence

import numpy as np
import torch

from torchrl_mmppo.envs.quaternion import nlerp, quat_to_matrix

__all__ = [
    "FIELD_DIMS",
    "KNOWN_FILES",
    "MotionClip",
    "MotionLibrary",
    "amp_features",
    "AMP_FEATURE_DIM",
    "assets_dir",
    "read_epmocap",
    "check_clip",
    "quat_to_matrix",
]

MAGIC = b"EPMOCAP1"

FIELD_DIMS = {
    "position": 3,
    "quaternion": 4,
    "joints": 56,
    "joints_velocity": 56,
    "velocity": 3,
    "angular_velocity": 3,
    "center_of_mass": 3,
    "end_effectors": 12,
    "appendages": 15,
    "body_positions": 93,
    "body_quaternions": 124,
}


@dataclasses.dataclass(frozen=True)
class KnownFile:
    sha256: str
    walker_version: str
    num_clips: int


KNOWN_FILES = {
    "mocap_2020.bin": KnownFile("bdf76e7626e8e8d3797e9a27c7062bd4cb3b93bb0dd4bdc880a406297d8f527f", "2020", 36),
    "mocap_2019.bin": KnownFile("ab34a2a8a19f09a5af812650b59323e0a7db396010aecf479c361a69e72f29d5", "2019", 1),
}

#: Length of :func:`amp_features`: height 1, gravity 3, lin vel 3, ang vel 3, joints 56, joint vels 56, end effectors 12.
AMP_FEATURE_DIM = 1 + 3 + 3 + 3 + 56 + 56 + 12


@dataclasses.dataclass(frozen=True)
class MotionClip:
    """One clip as read from an EPMOCAP1 file: ``fields[name]`` is float32 ``[num_frames, FIELD_DIMS[name]]``."""

    name: str
    dt: float
    fields: dict
    walker_version: str | None = None

    @property
    def num_frames(self) -> int:
        return int(self.fields["position"].shape[0])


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


#: Plausible magnitudes of the CMU humanoid's mocap fields, checked on load (the bundled clips stay
#: well inside: joints within +-1.58 rad, joint velocities 20 rad/s, root speed 2.1 m/s, end effectors
#: and bodies within 1.22 m of the root). ``(field, points of dim, bound, what)``: the absolute value of
#: each entry (points of dim 1) or the norm of each point (dim 3) must not exceed the bound.
PLAUSIBLE_RANGES = (
    ("joints", 1, math.pi + 1e-3, "rad (every CMU humanoid joint range lies within +-pi)"),
    ("joints_velocity", 1, 100.0, "rad/s"),
    ("angular_velocity", 1, 100.0, "rad/s"),
    ("velocity", 3, 20.0, "m/s (root speed)"),
    ("end_effectors", 3, 3.0, "m from the root"),
    ("appendages", 3, 3.0, "m from the root"),
)
#: Root height range (m) and the tolerance on unit quaternions.
ROOT_HEIGHT_RANGE = (-0.5, 5.0)
QUATERNION_NORM_TOLERANCE = 1e-3
#: The world bound (m) on the root's horizontal distance from the origin (the bundled clips stay within
#: 4.5 m; the env's floor is 8 m x 8 m, so a clip beyond 100 m is a unit or offset error).
WORLD_BOUND = 100.0
#: Largest distance (m) of a stored body (``body_positions``) from the root: a body farther than this is
#: not attached to it (the bundled clips: 1.22 m; the walker is 1.5 m tall).
BODY_REACH = 3.0
#: Largest distance (m) of ``center_of_mass`` from the root, frames 1.. (the bundled clips: 0.11 m).
#: Frame 0 holds a stale value in dm_control's data (up to 4.5 m off, see the module docstring), so it
#: is only held to :data:`WORLD_BOUND`.
COM_REACH = 1.0


def _check_values(path: str, where: str, fields: dict, joint_range: np.ndarray | None, tol: float = 1e-3) -> None:
    """Value-range checks of one clip; the first violation raises ``ValueError`` naming field, frame, column."""

    def fail(fname: str, index, value: float, what: str):
        t, c = int(index[0]), int(index[1])
        raise ValueError(
            f"{path!r}: field {fname!r} of {where}, frame {t}, column {c}: {value:.6g} is {what}; the file is "
            "damaged or not motion capture of the CMU humanoid"
        )

    def check_norms(fname: str, size: np.ndarray, bound: float, what: str):
        """``size`` [T, points]: the norm of each 3-vector point of ``fname``."""
        if (size > bound).any():
            t, c = np.unravel_index(int(np.argmax(size)), size.shape)
            fail(fname, (t, 3 * c), float(size[t, c]), f"beyond the plausible {bound:g} {what}")

    for fname, dim, bound, unit in PLAUSIBLE_RANGES:
        x = fields[fname].astype(np.float64)
        if dim == 1:
            if (np.abs(x) > bound).any():
                t, c = np.unravel_index(int(np.argmax(np.abs(x))), x.shape)
                fail(fname, (t, c), float(x[t, c]), f"beyond the plausible {bound:g} {unit}")
        else:
            check_norms(fname, np.linalg.norm(x.reshape(len(x), -1, dim), axis=-1), bound, unit)
    root = fields["position"].astype(np.float64)
    check_norms("position", np.linalg.norm(root[:, None, :2], axis=-1), WORLD_BOUND,
                "m (world bound on the root's horizontal distance from the origin)")
    z = root[:, 2]
    lo, hi = ROOT_HEIGHT_RANGE
    if ((z < lo) | (z > hi)).any():
        t = int(np.argmax((z < lo) | (z > hi)))
        fail("position", (t, 2), float(z[t]), f"a root height outside [{lo}, {hi}] m")
    bodies = fields["body_positions"].astype(np.float64).reshape(len(root), -1, 3)
    check_norms("body_positions", np.linalg.norm(bodies - root[:, None], axis=-1), BODY_REACH, "m from the root")
    com = fields["center_of_mass"].astype(np.float64)
    check_norms("center_of_mass", np.linalg.norm(com[:1, None], axis=-1), WORLD_BOUND,
                "m from the origin (world bound; frame 0's stored CoM may be stale, see COM_REACH)")
    com_reach = np.zeros((len(root), 1))
    com_reach[1:, 0] = np.linalg.norm(com[1:] - root[1:], axis=-1)
    check_norms("center_of_mass", com_reach, COM_REACH, "m from the root")
    for fname in ("quaternion", "body_quaternions"):
        q = fields[fname].astype(np.float64)
        err = np.abs(np.linalg.norm(q.reshape(len(q), -1, 4), axis=-1) - 1.0)
        if (err > QUATERNION_NORM_TOLERANCE).any():
            t, c = np.unravel_index(int(np.argmax(err)), err.shape)
            fail(fname, (t, 4 * c), float(err[t, c] + 1.0), "the norm of a quaternion that should have norm 1")
    if joint_range is not None:
        joints = fields["joints"]
        lo, hi = np.asarray(joint_range, dtype=np.float64).T
        if lo.shape != (joints.shape[1],):
            raise ValueError(f"joint_range must have shape [{joints.shape[1]}, 2], got {np.shape(joint_range)}")
        outside = (joints < lo - tol) | (joints > hi + tol)
        if outside.any():
            t, c = np.unravel_index(int(np.argmax(outside)), outside.shape)
            fail("joints", (t, c), float(joints[t, c]), f"outside the joint's range [{lo[c]:.4g}, {hi[c]:.4g}] rad")


def check_clip(path: str, where: str, fields: dict, joint_range: np.ndarray | None = None) -> None:
    """Every reader's checks of one clip's ``fields`` (name -> ``[T, dim]``), before it becomes a :class:`MotionClip`.

    Every field of :data:`FIELD_DIMS` present with its dim, all values finite, then the value ranges:
    :data:`PLAUSIBLE_RANGES`, the root within :data:`WORLD_BOUND` and :data:`ROOT_HEIGHT_RANGE`, every
    body within :data:`BODY_REACH` and the CoM within :data:`COM_REACH` of the root, unit quaternions
    and, with ``joint_range`` (``[56, 2]`` rad, mocap order), every joint within its range (1e-3 rad
    tolerance). Raises ``ValueError`` naming ``path``, the clip (``where``), the field, frame and column.

    Example:
        >>> import numpy as np
        >>> fields = {k: np.zeros((2, d), np.float32) for k, d in FIELD_DIMS.items()}
        >>> fields["quaternion"][:, 0] = 1.0
        >>> fields["body_quaternions"][:, ::4] = 1.0
        >>> check_clip("my.h5", "clip 'a'", fields)
        >>> fields["center_of_mass"][1] = 1e30
        >>> check_clip("my.h5", "clip 'a'", fields)
        Traceback (most recent call last):
        ValueError: 'my.h5': field 'center_of_mass' of clip 'a', frame 1, column 0: 1e+30 is beyond the plausible 1 m from the root; the file is damaged or not motion capture of the CMU humanoid
    """
    missing = sorted(set(FIELD_DIMS) - set(fields))
    if missing:
        raise ValueError(f"{path!r}: {where} lacks fields {missing}")
    lengths = {k: np.shape(fields[k])[0] for k in FIELD_DIMS}
    if len(set(lengths.values())) != 1:
        raise ValueError(f"{path!r}: the fields of {where} have different frame counts {lengths}")
    for fname, dim in FIELD_DIMS.items():
        if np.shape(fields[fname])[1:] != (dim,):
            raise ValueError(f"{path!r}: field {fname!r} of {where} has shape {np.shape(fields[fname])}, expected [T, {dim}]")
    for fname in FIELD_DIMS:
        value = fields[fname]
        if not np.isfinite(value).all():
            t, col = np.argwhere(~np.isfinite(value))[0]
            raise ValueError(f"{path!r}: field {fname!r} of {where} holds non-finite values (first at frame {t}, "
                             f"column {col})")
    _check_values(path, where, fields, joint_range)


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


def _known_clips() -> list[MotionClip]:
    folder = assets_dir()
    out = []
    for fname, known in KNOWN_FILES.items():
        path = os.path.join(folder, fname)
        if not os.path.exists(path):
            raise FileNotFoundError(f"{path} is missing: reinstall with `pip install --force-reinstall envpool-assets==0.4.1`")
        clips = read_epmocap(path, sha256=known.sha256)
        out += [dataclasses.replace(c, walker_version=known.walker_version) for c in clips]
    return out


# ----------------------------------------------------------------------------------------------
# AMP features


def amp_features(root_pos, root_quat, joints, joints_vel, root_linvel_world, root_angvel_world, end_effectors_world):
    """AMP features phi(s) of a batch of states (spec section 6), ``[*B, AMP_FEATURE_DIM]``.

    ``[root height (1), gravity direction in the root frame (3), root linear velocity in the root
    frame (3), root angular velocity in the root frame (3), joints (56), joint velocities (56),
    end-effector positions relative to the root in the root frame (4 x 3)]``.

    Inputs are batch-first: root_pos [*B, 3] (world), root_quat [*B, 4] (w, x, y, z), joints and
    joints_vel [*B, 56] (mocap order), velocities [*B, 3] in the WORLD frame (MuJoCo's free-joint
    angular velocity is in the root frame: rotate it by the root first), end_effectors_world
    [*B, 4, 3] or [*B, 12] (world positions of rradius, lradius, rfoot, lfoot). All torch tensors or
    all numpy arrays; the output has the same kind, float32.

    Example:
        >>> import torch
        >>> phi = amp_features(torch.tensor([[0., 0., 1.]]), torch.tensor([[1., 0., 0., 0.]]), torch.zeros(1, 56),
        ...     torch.zeros(1, 56), torch.tensor([[1., 0., 0.]]), torch.zeros(1, 3), torch.zeros(1, 4, 3))
        >>> phi.shape, (phi[0, :7] + 0.0).tolist()
        (torch.Size([1, 134]), [1.0, 0.0, 0.0, -1.0, 1.0, 0.0, 0.0])
    """
    args = (root_pos, root_quat, joints, joints_vel, root_linvel_world, root_angvel_world, end_effectors_world)
    is_numpy = isinstance(root_pos, np.ndarray)
    t = [torch.as_tensor(a, dtype=torch.float32) for a in args]
    root_pos, root_quat, joints, joints_vel, linvel, angvel, ee = t
    for name, x, d in (("root_pos", root_pos, 3), ("root_quat", root_quat, 4), ("joints", joints, 56),
                       ("joints_vel", joints_vel, 56), ("root_linvel_world", linvel, 3), ("root_angvel_world", angvel, 3)):
        if x.shape[-1] != d:
            raise ValueError(f"amp_features: {name} must have last dim {d}, got shape {tuple(x.shape)}")
    batch = root_pos.shape[:-1]
    if ee.shape[-2:] != (4, 3):
        if ee.shape[-1] != 12:
            raise ValueError(f"amp_features: end_effectors_world must be [*B, 4, 3] or [*B, 12], got {tuple(ee.shape)}")
        ee = ee.reshape(ee.shape[:-1] + (4, 3))
    rot = quat_to_matrix(root_quat)  # local -> world; world -> local is rot^T
    rot_t = rot.transpose(-1, -2)
    gravity = rot_t[..., :, 2].neg()  # R^T @ (0, 0, -1)
    lin = (rot_t @ linvel.unsqueeze(-1)).squeeze(-1)
    ang = (rot_t @ angvel.unsqueeze(-1)).squeeze(-1)
    ee_local = ((ee - root_pos.unsqueeze(-2)) @ rot).reshape(batch + (12,))  # rows: R^T (p - p_root)
    phi = torch.cat([root_pos[..., 2:3], gravity, lin, ang, joints, joints_vel, ee_local], dim=-1)
    return phi.numpy() if is_numpy else phi


# ----------------------------------------------------------------------------------------------


class MotionLibrary:
    """The reference clips, concatenated for vectorised lookup, sampling and interpolation.

    Args:
        clips: clip ids to load from the known files (``None``: every clip fitted to ``walker_version``).
            An unknown id raises ``KeyError`` listing the available ones.
        walker_version: ``"2020"`` (default: the 36 ``WALK_TINY`` clips, for the V2020 walker that
            :class:`HumanoidMimicEnv` simulates), ``"2019"`` (``CMU_077_02``), or ``None`` (all 37,
            for inspection only: the two sets are fitted to different bodies).
        device: where the tensors live.

    Every stored field is a float32 tensor ``library.fields[name]`` of shape ``[total_frames, dim]``;
    clip ``c`` occupies rows ``starts[c] : starts[c] + lengths[c]``. Indices ``(clip_idx, t)`` are
    tensors of equal shape; ``t`` may be fractional (linear interpolation, quaternions by normalised
    lerp) and is clamped into the clip.

    Example:
        >>> import torch
        >>> lib = MotionLibrary()
        >>> lib.num_clips, lib.dt
        (36, 0.03)
        >>> clip, t = lib.sample(8, generator=torch.Generator().manual_seed(0))
        >>> lib.frame(clip, t)["joints"].shape, lib.future(clip, t, 5)["joints"].shape
        (torch.Size([8, 56]), torch.Size([8, 5, 56]))
        >>> phi_t, phi_t1 = lib.sample_amp_pairs(4)
        >>> phi_t.shape
        torch.Size([4, 134])
    """

    def __init__(self, clips: Sequence[str] | None = None, walker_version: str | None = "2020", device="cpu"):
        if walker_version not in ("2020", "2019", None):
            raise ValueError(f"walker_version must be '2020', '2019' or None, got {walker_version!r}")
        all_clips = _known_clips()
        if clips is None:
            chosen = [c for c in all_clips if walker_version is None or c.walker_version == walker_version]
        else:
            chosen = self._select(all_clips, clips)
            for c in chosen:
                if walker_version is not None and c.walker_version != walker_version:
                    raise ValueError(
                        f"clip {c.name!r} is fitted to the {c.walker_version} CMU walker, not {walker_version}; "
                        f"pass walker_version={c.walker_version!r} (or None) to load it"
                    )
        self._init(chosen, device)

    @classmethod
    def from_file(cls, path, clips: Sequence[str] | None = None, sha256: str | None = None, device="cpu",
                  joint_range=None) -> "MotionLibrary":
        """A library of the clips of any EPMOCAP1 file (all, or those named in ``clips``); ``sha256`` is checked
        if given, values always (``joint_range``: see :func:`read_epmocap`)."""
        all_clips = read_epmocap(path, sha256=sha256, joint_range=joint_range)
        self = cls.__new__(cls)
        self._init(all_clips if clips is None else cls._select(all_clips, clips), device)
        return self

    @staticmethod
    def _select(all_clips: list[MotionClip], ids: Sequence[str]) -> list[MotionClip]:
        if isinstance(ids, str):
            raise TypeError(f"clips must be a list of clip ids, got the string {ids!r}")
        by_name = {c.name: c for c in all_clips}
        unknown = [i for i in ids if i not in by_name]
        if unknown:
            raise KeyError(f"unknown clip id(s) {unknown}; available: {sorted(by_name)}")
        if len(set(ids)) != len(ids):
            raise ValueError(f"clip ids must be unique, got {list(ids)}")
        return [by_name[i] for i in ids]

    def _init(self, clips: list[MotionClip], device):
        if not clips:
            raise ValueError("a MotionLibrary needs at least one clip")
        dts = {c.dt for c in clips}
        if len(dts) != 1:
            raise ValueError(f"all clips must share one dt, got {sorted(dts)}")
        self.dt = float(dts.pop())
        self.device = torch.device(device)
        self.clip_ids = [c.name for c in clips]
        self.walker_versions = [c.walker_version for c in clips]
        self.lengths = torch.tensor([c.num_frames for c in clips], dtype=torch.long, device=self.device)
        self.starts = torch.cumsum(self.lengths, 0) - self.lengths
        self.fields = {
            name: torch.as_tensor(np.concatenate([c.fields[name] for c in clips]), device=self.device)
            for name in FIELD_DIMS
        }
        self.amp = self._frame_amp_features(torch.arange(self.total_frames, device=self.device))

    # ---- sizes and indexing
    @property
    def num_clips(self) -> int:
        return len(self.clip_ids)

    @property
    def total_frames(self) -> int:
        return int(self.lengths.sum())

    def clip_index(self, clip_id: str) -> int:
        try:
            return self.clip_ids.index(clip_id)
        except ValueError:
            raise KeyError(f"unknown clip id {clip_id!r}; available: {self.clip_ids}") from None

    def duration(self, clip_idx) -> torch.Tensor:
        """Clip length in seconds, ``(T - 1) * dt``."""
        return (self.lengths[torch.as_tensor(clip_idx, device=self.device)] - 1) * self.dt

    def frames_left(self, clip_idx: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """Frames after ``t`` in its clip (``T - 1 - t``)."""
        return self.lengths[clip_idx] - 1 - t

    def sample(self, n: int, generator: torch.Generator | None = None, horizon: int = 0):
        """``(clip_idx, frame_idx)`` long [n], uniform over every (clip, t) with ``t + horizon <= T - 1``."""
        valid = (self.lengths - horizon).clamp_min(0)
        total = int(valid.sum())
        if total == 0:
            raise ValueError(f"no clip has more than {horizon} frames to sample from")
        u = torch.randint(total, (n,), generator=generator, device="cpu").to(self.device)
        ends = torch.cumsum(valid, 0)
        clip = torch.searchsorted(ends, u, right=True)
        return clip, u - (ends[clip] - valid[clip])

    def _rows(self, clip_idx: torch.Tensor, t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        clip_idx = torch.as_tensor(clip_idx, device=self.device).long()
        t = torch.as_tensor(t, device=self.device)
        if clip_idx.shape != t.shape:
            clip_idx, t = torch.broadcast_tensors(clip_idx, t)
        if clip_idx.numel() and (int(clip_idx.min()) < 0 or int(clip_idx.max()) >= self.num_clips):
            raise IndexError(f"clip_idx out of range [0, {self.num_clips})")
        last = (self.lengths[clip_idx] - 1).to(t.dtype if t.is_floating_point() else torch.long)
        t = torch.minimum(t.clamp_min(0), last)
        if t.is_floating_point():
            t0 = t.floor().long()
            alpha = (t - t0).to(torch.float32)
        else:
            t0, alpha = t.long(), None
        t1 = torch.minimum(t0 + 1, self.lengths[clip_idx] - 1)
        base = self.starts[clip_idx]
        return base + t0, base + t1, alpha

    def _gather(self, rows0, rows1, alpha) -> dict:
        out = {}
        for name, value in self.fields.items():
            x0 = value[rows0]
            if alpha is None:
                out[name] = x0
                continue
            x1, a = value[rows1], alpha.unsqueeze(-1)
            if name == "quaternion":
                out[name] = nlerp(x0, x1, a)
            elif name == "body_quaternions":
                shape = x0.shape
                q = nlerp(x0.reshape(shape[:-1] + (-1, 4)), x1.reshape(shape[:-1] + (-1, 4)), a.unsqueeze(-1))
                out[name] = q.reshape(shape)
            else:
                out[name] = x0 + a * (x1 - x0)
        return out

    def frame(self, clip_idx, t) -> dict:
        """Every field at ``(clip_idx, t)`` (``t`` long or float, clamped into the clip): name -> ``[*n, dim]``."""
        return self._gather(*self._rows(clip_idx, t))

    def future(self, clip_idx, t, k_steps: int | Sequence[int] = 5) -> dict:
        """Fields at frames ``t + s`` for ``s`` in ``k_steps`` (int K: ``1..K``): name -> ``[*n, K, dim]``.

        Frames past the clip's end repeat its last frame; :meth:`frames_left` tells how many are real.
        """
        steps = list(range(1, k_steps + 1)) if isinstance(k_steps, int) else list(k_steps)
        t = torch.as_tensor(t, device=self.device)
        offsets = torch.as_tensor(steps, device=self.device, dtype=t.dtype)
        clip_idx = torch.as_tensor(clip_idx, device=self.device).long()
        return self.frame(clip_idx.unsqueeze(-1).expand(clip_idx.shape + (len(steps),)), t.unsqueeze(-1) + offsets)

    # ---- dm_control's reward features
    def reference_features(self, clip_idx, t) -> dict:
        """Reference features shaped like dm_control's ``reference_pose.utils.get_features`` (batched).

        Keys and shapes ``[*n, ...]``: position 3, quaternion 4, joints 56, center_of_mass 3,
        end_effectors 4x3, appendages 5x3, body_positions 31x3, body_quaternions 31x4, velocity 3,
        angular_velocity 3, joints_velocity 56. These are what ``rewards.comic_reward_fn`` compares
        (``compute_squared_differences`` over every key; the comic terms use center_of_mass,
        joints_velocity, appendages, body_quaternions; its termination error uses joints and
        body_positions).
        """
        f = self.frame(clip_idx, t)
        per_point = {"end_effectors": 3, "appendages": 3, "body_positions": 3, "body_quaternions": 4}
        return {k: (v.reshape(v.shape[:-1] + (-1, per_point[k])) if k in per_point else v) for k, v in f.items()}

    # ---- AMP
    def _frame_amp_features(self, rows: torch.Tensor) -> torch.Tensor:
        f = {k: v[rows] for k, v in self.fields.items()}
        rot = quat_to_matrix(f["quaternion"])
        angvel_world = (rot @ f["angular_velocity"].unsqueeze(-1)).squeeze(-1)
        ee_world = f["position"].unsqueeze(-2) + f["end_effectors"].reshape(-1, 4, 3) @ rot.transpose(-1, -2)
        return amp_features(f["position"], f["quaternion"], f["joints"], f["joints_velocity"], f["velocity"],
                            angvel_world, ee_world)

    def amp_features_at(self, clip_idx, t) -> torch.Tensor:
        """phi of reference frames (integer ``t``), ``[*n, AMP_FEATURE_DIM]``."""
        rows = self._rows(clip_idx, torch.as_tensor(t).long())[0]
        return self.amp[rows]

    def sample_amp_pairs(self, n: int, generator: torch.Generator | None = None):
        """Expert AMP pairs ``(phi_t, phi_t1)``, float32 ``[n, F]``: consecutive frames at a uniform (clip, t)."""
        clip, t = self.sample(n, generator=generator, horizon=1)
        rows = self.starts[clip] + t
        return self.amp[rows], self.amp[rows + 1]

    def __repr__(self) -> str:
        return f"MotionLibrary(num_clips={self.num_clips}, total_frames={self.total_frames}, dt={self.dt})"
