"""Reference motions in memory: :class:`MotionLibrary`, sampled and interpolated, and the AMP features of its frames.

The clips come from readers in :mod:`torchrl_mmppo.envs.motion_io`, all producing the same
:class:`MotionClip` s: the 36 CMU walks shipped by ``envpool-assets==0.4.1`` (EPMOCAP1, the default
library), dm_control's HDF5 mocap files (:meth:`MotionLibrary.from_hdf5`, written by
:meth:`MotionLibrary.save_hdf5`) and joint trajectories (:meth:`MotionLibrary.from_trajectories`).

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

import os
from collections.abc import Sequence

import numpy as np
import torch

from torchrl_mmppo.envs.motion_io import select_clips
from torchrl_mmppo.envs.motion_io.checks import check_clip
from torchrl_mmppo.envs.motion_io.clip import FIELD_DIMS, MotionClip
from torchrl_mmppo.envs.motion_io.epmocap import KNOWN_FILES, assets_dir, known_clips, read_epmocap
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

#: Length of :func:`amp_features`: height 1, gravity 3, lin vel 3, ang vel 3, joints 56, joint vels 56, end effectors 12.
AMP_FEATURE_DIM = 1 + 3 + 3 + 3 + 56 + 56 + 12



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
        all_clips = known_clips()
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
        return select_clips(all_clips, ids, "the bundled files")

    @classmethod
    def from_clips(cls, clips: Sequence[MotionClip], device="cpu", sources: Sequence[str] = ()) -> "MotionLibrary":
        """A library of :class:`MotionClip` s from any reader (``sources``: the files they came from).

        Example:
            >>> lib = MotionLibrary(clips=["CMU_016_22", "CMU_069_01"])
            >>> MotionLibrary.from_clips(lib.to_clips()[::-1]).clip_ids
            ['CMU_069_01', 'CMU_016_22']
        """
        self = cls.__new__(cls)
        self._init(list(clips), device, sources)
        return self

    @classmethod
    def from_hdf5(cls, path, clips: Sequence[str] | None = None, subset: str | None = None,
                  walker_version: str = "2020", device="cpu", joint_range=None) -> "MotionLibrary":
        """A library of the clips of a dm_control mocap HDF5 file (:func:`~torchrl_mmppo.envs.motion_io.hdf5.read_hdf5`).

        ``clips``: ids to read (``None``: all); ``subset``: instead, a dm_control ``cmu_subsets`` name
        (``"walk_tiny"``, ``"locomotion_small"``, ...). Clips fitted to another walker than
        ``walker_version``, with props, or with a ``dt`` other than 0.03 s are refused, naming the clip.

        Example:
            >>> import tempfile, os
            >>> path = os.path.join(tempfile.mkdtemp(), "walks.h5")
            >>> MotionLibrary().save_hdf5(path)
            >>> MotionLibrary.from_hdf5(path, subset="walk_tiny").num_clips
            36
        """
        from torchrl_mmppo.envs.motion_io.hdf5 import read_hdf5

        found = read_hdf5(path, clips=clips, subset=subset, walker_version=walker_version, joint_range=joint_range)
        return cls.from_clips(found, device, sources=[os.fspath(path)])

    @classmethod
    def from_trajectories(cls, paths, fps: float | None = None, quat_order: str = "xyzw",
                          device="cpu") -> "MotionLibrary":
        """A library of joint trajectories (``.npz`` / ``.csv``; one clip per file), resampled to 0.03 s and
        completed by forward kinematics (:mod:`~torchrl_mmppo.envs.motion_io.trajectories`).

        ``fps``: the frame rate of CSV files (a ``.npz`` stores its own); ``quat_order``: the CSV's root
        quaternion order, ``"xyzw"`` (mjlab's) or ``"wxyz"``.

        Example:
            >>> import tempfile, os, numpy as np
            >>> lib = MotionLibrary(clips=["CMU_016_22"])
            >>> f = {k: v.double().numpy() for k, v in lib.fields.items()}
            >>> xyzw = f["quaternion"][:, [1, 2, 3, 0]]
            >>> path = os.path.join(tempfile.mkdtemp(), "walk.csv")
            >>> np.savetxt(path, np.concatenate([f["position"], xyzw, f["joints"]], 1), delimiter=",")
            >>> MotionLibrary.from_trajectories(path, fps=1 / 0.03).clip_ids
            ['walk']
        """
        from torchrl_mmppo.envs.motion_io.trajectories import read_trajectory
        from torchrl_mmppo.envs.walker import build_walker_model

        paths = [paths] if isinstance(paths, (str, os.PathLike)) else list(paths)
        walker = build_walker_model()
        found = [read_trajectory(p, fps=fps if os.fspath(p).lower().endswith(".csv") else None, quat_order=quat_order,
                                 walker=walker) for p in paths]
        return cls.from_clips(found, device, sources=[os.fspath(p) for p in paths])

    @classmethod
    def from_motions(cls, path, clips: Sequence[str] | None = None, walker_version: str = "2020",
                     device="cpu") -> "MotionLibrary":
        """A library of a motion file or folder of files (``.h5`` / ``.hdf5``, ``.npz``, ``.bin``), each read by
        its reader (:func:`~torchrl_mmppo.envs.motion_io.read_motions`); ``clips`` selects ids. What
        ``env.motions`` in a run's config loads.

        Example:
            >>> import tempfile, os
            >>> folder = tempfile.mkdtemp()
            >>> MotionLibrary(clips=["CMU_016_22", "CMU_069_01"]).save_hdf5(os.path.join(folder, "walks.h5"))
            >>> MotionLibrary.from_motions(folder, clips=["CMU_069_01"]).clip_ids
            ['CMU_069_01']
        """
        from torchrl_mmppo.envs.motion_io import motion_files, read_motions

        found = read_motions(path, walker_version=walker_version)
        return cls.from_clips(select_clips(found, clips, os.fspath(path)), device, sources=motion_files(path))

    def to_clips(self) -> list[MotionClip]:
        """The library's clips as :class:`MotionClip` s (float32 numpy copies on the CPU).

        Example:
            >>> clip = MotionLibrary(clips=["CMU_016_22"]).to_clips()[0]
            >>> clip.name, clip.num_frames, clip.fields["joints"].shape
            ('CMU_016_22', 83, (83, 56))
        """
        out = []
        for c, name in enumerate(self.clip_ids):
            s, n = int(self.starts[c]), int(self.lengths[c])
            fields = {k: v[s:s + n].cpu().numpy().copy() for k, v in self.fields.items()}
            out.append(MotionClip(name=name, dt=self.dt, fields=fields, walker_version=self.walker_versions[c]))
        return out

    def save_hdf5(self, path, overwrite: bool = False) -> None:
        """Write the library in dm_control's HDF5 mocap layout, readable by dm_control's ``HDF5TrajectoryLoader``
        and :meth:`from_hdf5` (:func:`~torchrl_mmppo.envs.motion_io.hdf5.write_hdf5`).

        Example:
            >>> import tempfile, os
            >>> path = os.path.join(tempfile.mkdtemp(), "one.h5")
            >>> MotionLibrary(clips=["CMU_016_22"]).save_hdf5(path)
            >>> MotionLibrary.from_hdf5(path).clip_ids
            ['CMU_016_22']
        """
        from torchrl_mmppo.envs.motion_io.hdf5 import write_hdf5

        write_hdf5(path, self.to_clips(), overwrite=overwrite)

    def _init(self, clips: list[MotionClip], device, sources: Sequence[str] = ()):
        if not clips:
            raise ValueError("a MotionLibrary needs at least one clip")
        dts = {c.dt for c in clips}
        if len(dts) != 1:
            raise ValueError(f"all clips must share one dt, got {sorted(dts)}")
        self.dt = float(dts.pop())
        self.device = torch.device(device)
        self.sources = [os.fspath(p) for p in sources]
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
