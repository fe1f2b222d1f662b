"""Value checks every motion reader runs on each clip before it becomes a :class:`MotionClip` (:func:`check_clip`)."""
from __future__ import annotations

import math

import numpy as np

from torchrl_mmppo.envs.motion_io.clip import FIELD_DIMS

__all__ = ["check_clip", "PLAUSIBLE_RANGES", "ROOT_HEIGHT_RANGE", "QUATERNION_NORM_TOLERANCE", "WORLD_BOUND",
           "BODY_REACH", "COM_REACH"]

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

    root = fields["position"].astype(np.float64)
    check_norms("position", np.linalg.norm(root[:, None, :2], axis=-1), WORLD_BOUND,
                "m (world bound on the root's horizontal distance from the origin)")
    z = root[:, 2]
    lo, hi = ROOT_HEIGHT_RANGE
    if ((z < lo) | (z > hi)).any():
        t = int(np.argmax((z < lo) | (z > hi)))
        fail("position", (t, 2), float(z[t]), f"a root height outside [{lo}, {hi}] m")
    for fname, dim, bound, unit in PLAUSIBLE_RANGES:
        x = fields[fname].astype(np.float64)
        if dim == 1:
            if (np.abs(x) > bound).any():
                t, c = np.unravel_index(int(np.argmax(np.abs(x))), x.shape)
                fail(fname, (t, c), float(x[t, c]), f"beyond the plausible {bound:g} {unit}")
        else:
            check_norms(fname, np.linalg.norm(x.reshape(len(x), -1, dim), axis=-1), bound, unit)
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
        >>> fields["center_of_mass"][1, 2] = 1e30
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
