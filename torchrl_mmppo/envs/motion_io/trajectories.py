"""Joint trajectories retargeted to the CMU humanoid (``.npz`` / ``.csv``) -> :class:`MotionClip` s (:func:`read_trajectory`).

A joint trajectory holds, per frame at some frame rate, the walker's 63 qpos entries: root position
(world, m), root quaternion and the 56 hinge joints (rad). Two formats:

* ``.npz``: ``qpos`` ``[T, 63]`` in the walker's qpos order (root x, y, z; quaternion w, x, y, z; the
  56 joints in :attr:`~torchrl_mmppo.envs.walker.WalkerModel.joint_names` order, which is the qpos
  order of ``CMUHumanoidPositionControlledV2020``), ``fps`` (a scalar), optionally ``clip_id`` (a
  string; default: the file's stem).
* ``.csv`` (mjlab's motion layout): one row per frame, no header, ``T x 63`` comma-separated numbers:
  root x, y, z, the root quaternion in ``quat_order`` (``"xyzw"``, mjlab's default, or ``"wxyz"``), then
  the 56 joints in the same order. A CSV holds no frame rate: pass ``fps``. The clip id is the stem.

The trajectory is resampled to the env's 0.03 s step (times ``k * 0.03`` up to its last frame; linear
interpolation of positions and joints, slerp of the root quaternion; at exactly 1/0.03 fps the frames
are taken as they are). Then every other field is derived as the shipped clips hold it:

* ``velocity`` (world), ``joints_velocity`` and ``angular_velocity`` (root frame, ``mju_subQuat``):
  forward differences ``(x[t+1] - x[t]) / dt``, joint speeds clipped to :data:`JOINT_SPEED_LIMIT`
  (+-20 rad/s): the convention of the shipped clips, which hold exactly that to 1.2e-5
  (``tests/envs/test_motion_io.py::test_shipped_velocity_convention``); the last frame repeats the one
  before it (a clip holds no frame after its last).
* ``body_positions`` / ``body_quaternions`` (world ``xpos`` / ``xquat`` of the 31 tracking bodies),
  ``end_effectors`` / ``appendages`` (relative to the root, in the root frame) by forward kinematics
  on the V2020 walker the env simulates (:func:`~torchrl_mmppo.envs.walker.build_walker_model`).
* ``center_of_mass``: the walker's ``subtree_com`` at the same frame, which is what the env compares
  it to (the shipped clips hold the previous frame's, 18 mm lower: a dm_control data quirk).

Every clip then passes :func:`check_clip` with the walker's joint ranges.
"""
from __future__ import annotations

import os
from pathlib import Path

import mujoco
import numpy as np

from torchrl_mmppo.envs.motion_io.checks import check_clip
from torchrl_mmppo.envs.motion_io.clip import CONTROL_DT, MotionClip

__all__ = ["JOINT_SPEED_LIMIT", "QPOS_WIDTH", "QUAT_ORDERS", "read_trajectory", "resample_qpos", "clip_from_qpos",
           "write_npz"]

#: The shipped clips' joint speeds are forward differences clipped to this (rad/s).
JOINT_SPEED_LIMIT = 20.0
#: Columns of a trajectory frame: root position 3, root quaternion 4, 56 joints.
QPOS_WIDTH = 63
QUAT_ORDERS = ("xyzw", "wxyz")
#: A frame time within this many frames of a source frame takes that frame (float noise of ``k * dt * fps``).
_SNAP = 1e-6


def _fail(path: str, clip_id: str, problem: str, fix: str):
    raise ValueError(f"{path!r}: clip {clip_id!r}: {problem}: {fix}")


def _load_npz(path: str) -> tuple[np.ndarray, float, str]:
    try:
        data = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as err:
        raise ValueError(f"{path!r} is not a .npz joint trajectory ({err}): write one with numpy.savez(path, "
                         "qpos=..., fps=...)") from None
    stem = Path(path).stem
    with data:
        for key in ("qpos", "fps"):
            if key not in data.files:
                _fail(path, stem, f"the .npz lacks {key!r} (it holds {sorted(data.files)})",
                      "save qpos [T, 63] and fps (and optionally clip_id) with numpy.savez")
        clip_id = str(data["clip_id"]) if "clip_id" in data.files else stem
        return np.asarray(data["qpos"], dtype=np.float64), float(data["fps"]), clip_id


def _load_csv(path: str, quat_order: str) -> np.ndarray:
    try:
        rows = np.loadtxt(path, delimiter=",", ndmin=2, dtype=np.float64)
    except ValueError as err:
        raise ValueError(f"{path!r} is not a CSV joint trajectory ({err}): one row of 63 comma-separated numbers "
                         "per frame, no header") from None
    if rows.shape[1] == QPOS_WIDTH and quat_order == "xyzw":
        rows = np.concatenate([rows[:, :3], rows[:, 6:7], rows[:, 3:6], rows[:, 7:]], axis=1)
    return rows


def resample_qpos(qpos: np.ndarray, fps: float, dt: float = CONTROL_DT) -> np.ndarray:
    """Frames of ``qpos`` ``[T, 63]`` (quaternion w, x, y, z) at times ``k * dt`` up to the last frame.

    Linear interpolation of the root position and joints, slerp of the root quaternion (shorter arc);
    a time within 1e-6 frames of a source frame takes that frame exactly.

    Example:
        >>> q = np.zeros((3, 63)); q[:, 3] = 1.0; q[:, 7] = [0.0, 0.1, 0.2]
        >>> resample_qpos(q, fps=20.0, dt=0.025)[:, 7].round(6).tolist()
        [0.0, 0.05, 0.1, 0.15, 0.2]
    """
    u = np.arange(int(np.floor((len(qpos) - 1) / fps / dt + _SNAP)) + 1) * dt * fps
    snapped = np.abs(u - np.round(u)) < _SNAP
    u = np.where(snapped, np.round(u), u)
    i0 = np.minimum(np.floor(u).astype(np.int64), len(qpos) - 1)
    i1 = np.minimum(i0 + 1, len(qpos) - 1)
    a = (u - i0)[:, None]
    out = qpos[i0] + a * (qpos[i1] - qpos[i0])
    q0, q1 = qpos[i0, 3:7], qpos[i1, 3:7]
    dot = (q0 * q1).sum(-1, keepdims=True)
    q1 = np.where(dot < 0, -q1, q1)
    theta = np.arccos(np.clip(np.abs(dot), 0.0, 1.0))
    sin = np.sin(theta)
    small = sin < 1e-9
    w0 = np.where(small, 1.0 - a, np.sin((1.0 - a) * theta) / np.where(small, 1.0, sin))
    w1 = np.where(small, a, np.sin(a * theta) / np.where(small, 1.0, sin))
    quat = w0 * q0 + w1 * q1
    out[:, 3:7] = quat / np.linalg.norm(quat, axis=-1, keepdims=True)
    return out


def _forward_difference(x: np.ndarray, dt: float) -> np.ndarray:
    v = np.empty_like(x)
    v[:-1] = np.diff(x, axis=0) / dt
    v[-1] = v[-2]
    return v


def clip_from_qpos(name: str, qpos: np.ndarray, walker=None, dt: float = CONTROL_DT) -> MotionClip:
    """A :class:`MotionClip` from poses ``qpos`` ``[T, 63]`` at step ``dt`` (quaternion w, x, y, z), every
    other field derived by forward differences and forward kinematics (module docstring). No checks.

    Example:
        >>> from torchrl_mmppo.envs.motions import MotionLibrary
        >>> lib = MotionLibrary(clips=["CMU_016_22"])
        >>> f = {k: v.double().numpy() for k, v in lib.fields.items()}
        >>> clip = clip_from_qpos("copy", np.concatenate([f["position"], f["quaternion"], f["joints"]], 1))
        >>> bool(np.abs(clip.fields["body_positions"] - f["body_positions"]).max() < 3e-3)  # face: 2.7 mm, the rest < 0.1 mm
        True
    """
    if walker is None:
        from torchrl_mmppo.envs.walker import build_walker_model

        walker = build_walker_model()
    n = len(qpos)
    adr = np.concatenate([walker.root_qposadr, walker.joint_qposadr])
    data = mujoco.MjData(walker.model)
    bodies, appendages = walker.tracking_body_ids, walker.appendage_body_ids
    out = {k: np.zeros((n, d)) for k, d in (("body_positions", 93), ("body_quaternions", 124), ("appendages", 15),
                                            ("end_effectors", 12), ("center_of_mass", 3))}
    for t in range(n):
        data.qpos[adr] = qpos[t]
        mujoco.mj_kinematics(walker.model, data)
        mujoco.mj_comPos(walker.model, data)
        root = data.xpos[walker.root_body_id]
        rot = data.xmat[walker.root_body_id].reshape(3, 3)
        ego = (data.xpos[appendages] - root) @ rot
        out["body_positions"][t] = data.xpos[bodies].ravel()
        out["body_quaternions"][t] = data.xquat[bodies].ravel()
        out["appendages"][t] = ego.ravel()
        out["end_effectors"][t] = ego[:4].ravel()
        out["center_of_mass"][t] = data.subtree_com[walker.root_body_id]
    angular = np.zeros((n, 3))
    for t in range(n - 1):
        mujoco.mju_subQuat(angular[t], qpos[t + 1, 3:7], qpos[t, 3:7])
    angular[:-1] /= dt
    angular[-1] = angular[-2]
    joints_velocity = np.clip(_forward_difference(qpos[:, 7:], dt), -JOINT_SPEED_LIMIT, JOINT_SPEED_LIMIT)
    out.update(position=qpos[:, :3], quaternion=qpos[:, 3:7], joints=qpos[:, 7:], angular_velocity=angular,
               velocity=_forward_difference(qpos[:, :3], dt), joints_velocity=joints_velocity)
    fields = {k: np.ascontiguousarray(v, dtype=np.float32) for k, v in out.items()}
    return MotionClip(name=name, dt=float(dt), fields=fields, walker_version="2020")


def read_trajectory(path, fps: float | None = None, quat_order: str = "xyzw", clip_id: str | None = None,
                    walker=None) -> MotionClip:
    """One joint-trajectory file (``.npz`` or ``.csv``, module docstring) as a checked :class:`MotionClip`.

    Args:
        path: the file.
        fps: its frame rate; needed for a CSV, optional for a ``.npz`` (which stores ``fps``; a different
            value raises).
        quat_order: order of a CSV's root quaternion, ``"xyzw"`` (mjlab's) or ``"wxyz"`` (``.npz`` files
            hold the qpos order, w first).
        clip_id: the clip's id (default: the ``.npz``'s ``clip_id``, else the file's stem).
        walker: the :class:`~torchrl_mmppo.envs.walker.WalkerModel` to derive fields on (default: the env's).

    Raises ``FileNotFoundError`` / ``ValueError`` naming the file, the clip and the fix.

    Example:
        >>> import tempfile, os
        >>> from torchrl_mmppo.envs.motions import MotionLibrary
        >>> lib = MotionLibrary(clips=["CMU_016_22"])
        >>> path = os.path.join(tempfile.mkdtemp(), "walk.npz")
        >>> write_npz(path, lib.to_clips()[0])
        >>> clip = read_trajectory(path)
        >>> clip.name, clip.num_frames, clip.dt
        ('CMU_016_22', 83, 0.03)
    """
    path = os.fspath(path)
    if quat_order not in QUAT_ORDERS:
        raise ValueError(f"{path!r}: quat_order must be one of {QUAT_ORDERS} (the CSV's root quaternion order), "
                         f"got {quat_order!r}")
    if not os.path.exists(path):
        raise FileNotFoundError(f"trajectory file {path!r} does not exist")
    suffix = Path(path).suffix.lower()
    if suffix == ".npz":
        qpos, stored_fps, stored_id = _load_npz(path)
        if fps is not None and not np.isclose(fps, stored_fps, rtol=1e-9, atol=0.0):
            _fail(path, stored_id, f"fps={fps:g} was passed but the file stores fps={stored_fps:g}", "pass neither or the same")
        fps = stored_fps
    elif suffix == ".csv":
        qpos, stored_id = _load_csv(path, quat_order), Path(path).stem
        if fps is None:
            _fail(path, stored_id, "a CSV holds no frame rate", "pass fps= (the rate the rows were written at)")
    else:
        raise ValueError(f"{path!r} is not a joint trajectory: expected a .npz or .csv file (docs/data.md)")
    name = clip_id if clip_id is not None else stored_id
    _check_qpos(path, name, qpos, fps)
    qpos = qpos.copy()
    qpos[:, 3:7] /= np.linalg.norm(qpos[:, 3:7], axis=-1, keepdims=True)
    if walker is None:
        from torchrl_mmppo.envs.walker import build_walker_model

        walker = build_walker_model()
    clip = clip_from_qpos(name, resample_qpos(qpos, fps), walker)
    check_clip(path, f"clip {name!r}", clip.fields, walker.joint_range)
    return clip


def _check_qpos(path: str, name: str, qpos: np.ndarray, fps: float) -> None:
    if qpos.ndim != 2 or qpos.shape[1] != QPOS_WIDTH:
        _fail(path, name, f"qpos has shape {qpos.shape}, expected [T, {QPOS_WIDTH}]",
              "write root position 3, root quaternion 4 and the 56 joints (walker qpos order) per frame")
    if not (np.isfinite(fps) and fps > 0):
        _fail(path, name, f"fps is {fps}", "store the positive frame rate the poses were sampled at")
    if (len(qpos) - 1) / fps < CONTROL_DT:
        _fail(path, name, f"{len(qpos)} frame(s) at {fps:g} fps last under one {CONTROL_DT} s step",
              "give at least two frames 0.03 s apart")
    bad = np.argwhere(~np.isfinite(qpos))
    if len(bad):
        _fail(path, name, f"qpos holds non-finite values (first at frame {bad[0][0]}, column {bad[0][1]})",
              "fix or drop those frames")
    norm = np.linalg.norm(qpos[:, 3:7], axis=-1)
    if (np.abs(norm - 1.0) > 1e-3).any():
        t = int(np.argmax(np.abs(norm - 1.0)))
        _fail(path, name, f"the root quaternion of frame {t} has norm {norm[t]:.6g}",
              "store unit quaternions (columns 3:7 of each frame)")


def write_npz(path, clip: MotionClip) -> None:
    """Write a clip's poses as a ``.npz`` joint trajectory (``qpos``, ``fps``, ``clip_id``), at its own step.

    Example:
        >>> import tempfile, os
        >>> from torchrl_mmppo.envs.motions import MotionLibrary
        >>> path = os.path.join(tempfile.mkdtemp(), "a.npz")
        >>> write_npz(path, MotionLibrary(clips=["CMU_016_22"]).to_clips()[0])
        >>> sorted(np.load(path).files)
        ['clip_id', 'fps', 'qpos']
    """
    f = clip.fields
    qpos = np.concatenate([f["position"], f["quaternion"], f["joints"]], axis=1).astype(np.float64)
    np.savez(path, qpos=qpos, fps=np.float64(1.0 / clip.dt), clip_id=np.str_(clip.name))
