"""Episode starts of :class:`~torchrl_mmppo.envs.mimic_task.MimicTask`: validating chosen starts,
drawing weighted ones, the reference start state (pose, velocities, the actuators' filter state),
the device path of a masked reset, and the fixed base's root targets.
"""
from __future__ import annotations

import numpy as np
import torch

from torchrl_mmppo.envs.quaternion import nlerp, quat_normalize

__all__ = ["TaskEpisodes"]


class TaskEpisodes:
    """The episode half of :class:`~torchrl_mmppo.envs.mimic_task.MimicTask` (a mixin: it reads the
    task's reference table, physics, generator and index tables)."""

    def _last_frame(self, clip: torch.Tensor) -> torch.Tensor:
        return self.reference.length[clip] - 1 - self.ref_steps

    def _check_starts(self, n: int, clip_index, frame_index, ref_mask):
        """Validated ``(clip, frame, ref_mask)`` tensors of ``n`` entries (``None`` where not given)."""

        def entries(name, value, boolean: bool):
            arr = torch.as_tensor(np.asarray(value.cpu() if isinstance(value, torch.Tensor) else value))
            if arr.ndim == 0:
                arr = arr.expand(n)
            if arr.ndim != 1 or len(arr) != n:
                raise ValueError(f"{name} must have one entry per reset env ({n}), got shape {tuple(arr.shape)}")
            if boolean:
                if arr.dtype != torch.bool:
                    raise ValueError(f"{name} must be boolean, got dtype {arr.dtype}")
            elif arr.dtype == torch.bool or arr.is_floating_point() or arr.is_complex():
                raise ValueError(f"{name} must hold integers, got {arr.tolist()} (dtype {arr.dtype})")
            return arr.to(device=self.device, dtype=torch.bool if boolean else torch.long)

        if frame_index is not None and clip_index is None:
            raise ValueError("frame_index needs clip_index (the clips the frames belong to)")
        clip = frame = None
        if clip_index is not None:
            clip = entries("clip_index", clip_index, False)
            n_clips = len(self.reference.clip_ids)
            bad = (clip < 0) | (clip >= n_clips)
            if bool(bad.any()):
                raise ValueError(
                    f"clip_index {clip[bad].tolist()} out of range: valid clip indices are 0..{n_clips - 1}"
                )
            frame = torch.zeros(n, dtype=torch.long, device=self.device)
            if frame_index is not None:
                frame = entries("frame_index", frame_index, False)
            starts = self._num_starts[clip]
            bad = (frame < 0) | (frame >= starts)
            if bool(bad.any()):
                i = int(torch.nonzero(bad)[0, 0])
                c, s = int(clip[i]), int(starts[i])
                valid = f"0..{s - 1}" if s > 0 else "none (the clip is too short)"
                raise ValueError(
                    f"frame_index {int(frame[i])} of clip {c} ({self.clip_ids[c]!r}, {int(self.reference.length[c])} "
                    f"frames) is not a valid start: valid start frames are {valid}, leaving ref_steps="
                    f"{self.ref_steps} + min_steps={self.min_steps} frames ahead"
                )
        coin = None if ref_mask is None else entries("ref_mask", ref_mask, True)
        return clip, frame, coin

    def _start_episodes(self, ids: torch.Tensor, clip=None, frame=None, ref_mask=None) -> None:
        """Reference state initialisation of envs ``ids``: a drawn (clip, frame) and coin unless given."""
        n = len(ids)
        if clip is None:
            u = torch.multinomial(self._start_weights, n, replacement=True, generator=self.generator)
            clip = torch.searchsorted(self._start_cdf, u, right=True)
            frame = u - (self._start_cdf[clip] - self._num_starts[clip])
        if ref_mask is None:
            ref_mask = torch.rand(n, generator=self.generator, device=self.device) >= self.no_ref_fraction
        self.clip[ids], self.frame[ids], self.ref_mask[ids] = clip, frame, ref_mask
        qpos, qvel, act, ctrl, hold = self._start_state(clip, frame)
        self.physics.reset_envs(ids, qpos, qvel, act, ctrl)
        self._ctrl[ids] = ctrl
        self.prev_action[ids] = hold
        self._last_action[ids] = hold

    def _start_state(self, clip: torch.Tensor, frame: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """``(qpos, qvel, act, ctrl, hold)`` of reference starts at ``(clip, frame)`` ``[M]`` (``hold``: the action holding the pose)."""
        n = len(clip)
        g = self.reference.start[clip] + frame
        f = self.reference.fields
        qvel = torch.zeros(n, self.physics.qvel.shape[1], dtype=self.dtype, device=self.device)
        if not self.fixed_base:
            qvel[:, self._root_qvel] = torch.cat([f["velocity"][g], f["angular_velocity"][g]], 1)
        qvel[:, self._joint_qvel] = f["joints_velocity"][g]
        hold = self._pose_to_action(f["joints"][g])
        act = torch.zeros(n, self.physics.act.shape[1], dtype=self.dtype, device=self.device)
        act[:, self._actuated_act] = hold
        ctrl = torch.zeros(n, self.physics.ctrl.shape[1], dtype=self.dtype, device=self.device)
        ctrl[:, self._actuator_ids] = hold
        return self._pose_qpos(g), qvel, act, ctrl, hold

    def _reset_masked(self, mask: torch.Tensor) -> dict:
        """:meth:`reset` of the envs where ``mask`` is True at random starts, with no host synchronisation.

        The device path of a partial reset (:attr:`sync_free`): a start (by inverse CDF of
        :attr:`start_weights`, so a zero weight is never drawn) and a reference coin are drawn for every env and applied where ``mask`` is True (``torch.where``), the backend resets those
        worlds from full rows (:meth:`~torchrl_mmppo.envs.physics.base.PhysicsBackend.reset_masked`),
        and the observation of every env is computed, the others keeping their previous one. Nothing
        depends on how many envs reset, so no count or index is read back from the device. It draws
        ``num_envs`` starts where the host path draws one per reset env, so the two paths consume the
        generator differently (the CPU default, ``sync_free=False``, keeps the host path).
        """
        n = self.num_envs
        # inverse-CDF draw of the weighted starts (torch.multinomial may check its input on the host)
        cdf = torch.cumsum(self._start_weights, 0)
        x = torch.rand(n, generator=self.generator, device=self.device, dtype=cdf.dtype) * cdf[-1]
        u = torch.searchsorted(cdf, x, right=True).clamp_max(len(cdf) - 1)
        clip = torch.searchsorted(self._start_cdf, u, right=True)
        frame = u - (self._start_cdf[clip] - self._num_starts[clip])
        coin = torch.rand(n, generator=self.generator, device=self.device) >= self.no_ref_fraction
        self.clip = torch.where(mask, clip, self.clip)
        self.frame = torch.where(mask, frame, self.frame)
        self.ref_mask = torch.where(mask, coin, self.ref_mask)
        qpos, qvel, act, ctrl, hold = self._start_state(clip, frame)
        self.physics.reset_masked(mask, qpos, qvel, act, ctrl)
        rows = mask[:, None]
        self._ctrl = torch.where(rows, ctrl, self._ctrl)
        self.prev_action = torch.where(rows, hold, self.prev_action)
        self._last_action = torch.where(rows, hold, self._last_action)
        obs, _ = self._observe(reset_mask=mask)
        return obs

    def _pose_qpos(self, g: torch.Tensor) -> torch.Tensor:
        """Walker qpos ``[M, nq]`` of the reference poses at global frames ``g`` (raised in fixed-base mode)."""
        f = self.reference.fields
        qpos = self._qpos0.expand(len(g), -1).clone()
        qpos[:, self._root_qpos] = torch.cat([f["position"][g] + self._ref_offset, quat_normalize(f["quaternion"][g])], 1)
        qpos[:, self._joint_qpos] = f["joints"][g]
        return qpos

    def default_pose_action(self) -> torch.Tensor:
        """``[56]`` the action holding the default standing pose of the ``default_offset`` action mode.

        The pose is the mean joint pose over every frame of the 36 bundled walking clips (whatever clips
        this env tracks, so that it is one constant of the library), made left/right symmetric by
        averaging its action with its mirror. Why this pose: it is where walking spends its time (knees
        and elbows slightly bent, arms down), the counterpart of the default joint positions Isaac Lab
        robots are trained around; a symmetric pose makes the policy's action mirror with the linear part
        of the actuator mirror, as a residual does. The walker's all-zero joint pose is further from
        every walk frame.
        """
        from torchrl_mmppo.envs.motions import MotionLibrary

        mean = MotionLibrary().fields["joints"].double().mean(0)
        action = self._pose_to_action(mean.to(device=self.device, dtype=self.dtype)).cpu().float()
        return (0.5 * (action + self.mirror_operator().action(action))).to(device=self.device, dtype=self.dtype)

    def _pose_to_action(self, joints: torch.Tensor) -> torch.Tensor:
        """dm_control's ``cmu_pose_to_actuation`` (joints in mocap order -> actuator order), clipped to [-1, 1]."""
        action = (2.0 * joints.index_select(-1, self._actuator_to_mocap) - self._action_mid) / self._action_span
        return action.clamp(-1.0, 1.0)

    def _root_targets(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Fixed base: the raised reference root pose at each substep boundary, ``([S+1, N, 3], [S+1, N, 4])``."""
        ref, f = self.reference, self.reference.fields
        g = ref.start[self.clip] + self.frame
        g1 = torch.minimum(g + 1, ref.start[self.clip] + ref.length[self.clip] - 1)
        alpha = (torch.arange(self.n_substeps + 1, dtype=self.dtype, device=self.device) / self.n_substeps)[:, None, None]
        p0, p1 = f["position"][g] + self._ref_offset, f["position"][g1] + self._ref_offset
        return (1 - alpha) * p0 + alpha * p1, nlerp(f["quaternion"][g], f["quaternion"][g1], alpha)
