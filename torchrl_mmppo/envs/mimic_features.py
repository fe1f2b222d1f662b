"""Features of :class:`~torchrl_mmppo.envs.mimic_task.MimicTask`: the walker's and the reference's
state, the tracking errors and diagnostics, the reward, every observation term (history buffers,
reference terms, privileged terms, AMP features), computed in batched torch, and their mirror operator.
"""
from __future__ import annotations

import torch

from torchrl_mmppo.envs import rewards
from torchrl_mmppo.envs.mimic_terms import DIAGNOSTICS, OBSERVATION_KINDS, OBSERVATION_TERMS, REFERENCE_KINDS
from torchrl_mmppo.envs.quaternion import quat_conj, quat_mul, quat_normalize, quat_rotate, quat_rotate_inv

__all__ = ["TaskFeatures"]


class TaskFeatures:
    """The feature half of :class:`~torchrl_mmppo.envs.mimic_task.MimicTask` (a mixin: it reads the
    task's physics, reference table, episode state and history buffers)."""

    def mirror_operator(self):
        """The CMU humanoid's left/right :class:`~torchrl_mmppo.envs.mirror.MirrorOperator` for these terms.

        Observation and privileged terms mirror by kind (:data:`OBSERVATION_KINDS`; the actuators'
        filter states like actions, per-body heights by the body permutation, errors and phase are
        invariant), reference terms per future frame (:data:`REFERENCE_KINDS`), and the AMP features.
        """
        from torchrl_mmppo.envs.cmu_mirror import CMUMirror
        from torchrl_mmppo.envs.mirror import TermMirror

        cmu = CMUMirror(self.walker)
        privileged = {
            **OBSERVATION_KINDS,
            "actuator_activation": "action",
            "body_heights": TermMirror(cmu.body_perm),
            "tracking_error": "scalar",
            "clip_phase": "scalar",
        }
        return cmu.operator(OBSERVATION_KINDS, REFERENCE_KINDS, privileged, ref_steps=self.ref_steps)

    # ``ids``: the envs to compute for (a LongTensor), or ``None`` for all of them.
    def _walker_features(self, ids=None) -> dict:
        """The walker's dm_control features (``utils.get_features``) plus root frame quantities, batched."""
        p, n = self.physics, self.num_envs
        sel = slice(None) if ids is None else ids
        xpos = p.xpos[sel]
        rmat = p.xmat.reshape(n, -1, 3, 3)[sel, self._root_body]
        root_xpos = xpos[:, self._root_body]
        rel = xpos.index_select(1, self._appendage_ids) - root_xpos[:, None]
        qpos, qvel = p.qpos[sel], p.qvel[sel]
        qvel_root = qvel[:, self._root_qvel]
        qpos_root = qpos[:, self._root_qpos]
        return {
            "position": qpos_root[:, :3],
            "quaternion": qpos_root[:, 3:],
            "joints": qpos[:, self._joint_qpos],
            "joints_velocity": qvel[:, self._joint_qvel],
            "center_of_mass": p.subtree_com[sel, self._frame_body],
            "appendages": (rel @ rmat).reshape(len(rel), -1),
            "body_positions": xpos[:, self._tracking_ids],
            "body_quaternions": p.xquat[sel][:, self._tracking_ids],
            "root_xpos": root_xpos,
            "root_xmat": rmat,
            "velocity": qvel_root[:, :3],
            "angular_velocity": qvel_root[:, 3:],
            "end_effectors_world": xpos.index_select(1, self._end_effector_ids),
        }

    def _ref_at(self, g: torch.Tensor) -> dict:
        """Every reference field at global frames ``g`` ``[M]`` (one gather), positions raised in fixed-base mode."""
        rows = self.reference.table.index_select(0, g)
        out = {k: rows[:, cols] for k, cols in self.reference.columns.items()}
        for k in ("position", "center_of_mass"):
            out[k] = out[k] + self._ref_offset
        out["body_positions"] = out["body_positions"].reshape(len(g), -1, 3) + self._ref_offset
        out["body_quaternions"] = out["body_quaternions"].reshape(len(g), -1, 4)
        return out

    def _evaluate(self, ids=None) -> dict:
        sel = slice(None) if ids is None else ids
        wf = self._walker_features(ids)
        g = self.reference.start[self.clip[sel]] + self.frame[sel]
        rf = self._ref_at(g)
        err = rewards.tracking_error(wf["joints"], rf["joints"], wf["body_positions"], rf["body_positions"])
        body_err = torch.linalg.vector_norm(wf["body_positions"] - rf["body_positions"], dim=-1)
        local = (wf["body_positions"] - wf["position"][:, None]) - (rf["body_positions"] - rf["position"][:, None])
        return {
            "walker": wf,
            "reference": rf,
            "global_frame": g,
            "tracking_error": err,
            "joint_error": (wf["joints"] - rf["joints"]).abs().mean(1),
            "mpjpe": 1000.0 * body_err.mean(1),
            "mpjpe_local": 1000.0 * torch.linalg.vector_norm(local, dim=-1).mean(1),
        }

    def _reward(self, ev: dict) -> tuple[torch.Tensor, dict]:
        rw = self.reward_weights
        comic, _ = rewards.comic_reward(ev["walker"], ev["reference"], ev["tracking_error"],
                                        self.termination_error_threshold)
        terms = {"comic": rw.comic * comic}
        if rw.alive:
            terms["alive"] = torch.full((self.num_envs,), float(rw.alive), dtype=self.dtype, device=self.device)
        if rw.energy:
            force = self.physics.actuator_force[:, self._actuator_ids]
            terms["energy"] = -rw.energy * force.square().mean(1)
        if rw.action_rate:
            terms["action_rate"] = -rw.action_rate * (self.prev_action - self._last_action).square().mean(1)
        return sum(terms.values()), terms

    def _base_terms(self, wf: dict, rf: dict) -> dict:
        """Root height, gravity, root velocities in the root frame: the walker's, or the reference's in fixed-base mode."""
        if self.fixed_base:
            quat, pos = quat_normalize(rf["quaternion"]), rf["position"] - self._ref_offset
            lin = quat_rotate_inv(quat, rf["velocity"])
            ang = rf["angular_velocity"]
            down = torch.tensor([0.0, 0.0, -1.0], dtype=self.dtype, device=self.device)
            gravity = quat_rotate_inv(quat, down.expand_as(lin))
        else:
            rmat = wf["root_xmat"]
            pos = wf["position"]
            lin = (wf["velocity"].unsqueeze(1) @ rmat).squeeze(1)  # R^T v
            ang = wf["angular_velocity"]
            gravity = -rmat[:, 2, :]
        return {"root_height": pos[:, 2:3], "gravity": gravity, "root_lin_vel": lin, "root_ang_vel": ang}

    @staticmethod
    def _as_float32(terms: dict) -> dict:
        """``[M, ...]`` tensors as float32 ``[M, d]`` views of one converted block (one conversion, not one per term)."""
        flat = [v.reshape(v.shape[0], -1) for v in terms.values()]
        block = torch.cat(flat, 1).float()
        return dict(zip(terms, block.split([f.shape[1] for f in flat], 1)))

    def _observe(self, reset_ids: torch.Tensor | None = None, reset_mask: torch.Tensor | None = None) -> tuple[dict, dict]:
        """Every env's observation after a step (no argument) or after a reset of envs ``reset_ids``.

        After a step the history buffers shift by one. After a partial reset only the reset envs are
        computed and their buffers filled with their first observation; the other envs' observations
        are the previous ones (their state did not change). ``ev`` covers the computed envs. With
        ``reset_mask`` ([N] bool, the device path of :meth:`_reset_masked`) every env is computed
        and the rows outside the mask are taken from the previous observation with ``torch.where``.
        """
        if reset_mask is not None:
            return self._observe_masked(reset_mask)
        subset = reset_ids is not None and self._last_obs is not None and len(reset_ids) < self.num_envs
        ids = reset_ids if subset else None
        new, ev = self._terms(ids)
        if subset:  # the previous observation, with the reset envs' rows replaced
            obs = {}
            for key, value in new.items():
                obs[key] = self._last_obs[key].clone()
                obs[key][ids] = value
        else:
            obs = new
        for term in OBSERVATION_TERMS:
            # a new buffer every time: tensors handed out earlier are never written again
            value, buf = new["privileged", term], self._history[term]
            if reset_ids is None:
                buf = torch.cat([buf[:, 1:], value.unsqueeze(1)], dim=1)
            else:
                buf = buf.clone()
                buf[reset_ids] = (value if subset else value[reset_ids]).unsqueeze(1)
            self._history[term] = buf
            obs["observation", term] = buf[:, 0] if self.history == 1 else buf
        return self._publish(obs), ev

    def _terms(self, ids=None) -> tuple[dict, dict]:
        """The reference, privileged, AMP and diagnostic terms of envs ``ids`` (all: ``None``), and their evaluation."""
        sel = slice(None) if ids is None else ids
        ev = self._evaluate(ids)
        wf, rf = ev["walker"], ev["reference"]
        clip, frame = self.clip[sel], self.frame[sel]
        phase = frame / (self.reference.length[clip] - 1).clamp_min(1)
        privileged = self._as_float32({
            "joint_pos": wf["joints"],
            "joint_vel": wf["joints_velocity"],
            **self._base_terms(wf, rf),
            "end_effectors": wf["appendages"][:, :12],
            "prev_action": self.prev_action[sel],
            "actuator_activation": self.physics.act[sel][:, self._actuated_act],
            "body_heights": wf["body_positions"][..., 2],
            "tracking_error": ev["tracking_error"][:, None],
            "clip_phase": phase[:, None],
        })
        new = {("ref_observation", term): value for term, value in self._reference_terms(ev, sel).items()}
        new.update({("privileged", term): value for term, value in privileged.items()})
        new["amp_observation"] = self._amp_features(wf, rf)
        new.update(self._as_float32({key: ev[key] for key in DIAGNOSTICS}))
        return new, ev

    def _observe_masked(self, mask: torch.Tensor) -> tuple[dict, dict]:
        new, ev = self._terms()
        obs = {}
        for key, value in new.items():
            keep = mask.reshape(-1, *([1] * (value.ndim - 1)))
            obs[key] = torch.where(keep, value, self._last_obs[key])
        rows = mask[:, None, None]
        for term in OBSERVATION_TERMS:
            value = obs["privileged", term]  # the reset envs' first observation, the others' last one
            buf = torch.where(rows, value.unsqueeze(1), self._history[term])  # a new buffer, as after a step
            self._history[term] = buf
            obs["observation", term] = buf[:, 0] if self.history == 1 else buf
        return self._publish(obs), ev

    def _publish(self, obs: dict) -> dict:
        """Complete ``obs`` with the episode keys, keep it as the last observation, record a frame."""
        obs["ref_mask"] = self.ref_mask.clone()
        obs["clip_index"] = self.clip.clone()
        obs["frame_index"] = self.frame.clone()
        self._last_obs = obs
        if self._recording is not None:
            self._record()
        return obs

    def _amp_features(self, wf: dict, rf: dict) -> torch.Tensor:
        """:func:`~torchrl_mmppo.envs.motions.amp_features` of the state (base velocities substituted in fixed-base mode)."""
        from torchrl_mmppo.envs.motions import amp_features

        ee_world = wf["end_effectors_world"] - self._ref_offset
        if self.fixed_base:
            lin_world = rf["velocity"]
            ang_world = quat_rotate(quat_normalize(rf["quaternion"]), rf["angular_velocity"])
        else:
            lin_world = wf["velocity"]
            ang_world = (wf["root_xmat"] @ wf["angular_velocity"].unsqueeze(-1)).squeeze(-1)
        return amp_features(wf["position"] - self._ref_offset, wf["quaternion"], wf["joints"],
                            wf["joints_velocity"], lin_world, ang_world, ee_world)

    def _reference_terms(self, ev: dict, sel) -> dict:
        wf, k = ev["walker"], self.ref_steps
        ref = self.reference
        clip = self.clip[sel]
        last = ref.start[clip] + ref.length[clip] - 1
        steps = torch.arange(1, k + 1, device=self.device)
        g = torch.minimum(ev["global_frame"][:, None] + steps, last[:, None])
        rows = ref.future_table.index_select(0, g.reshape(-1)).reshape(*g.shape, -1)  # [M, K, 78]: frames t+1 .. t+K
        rf = {name: rows[..., cols] for name, cols in ref.future_columns.items()}
        root_pos = (rf["position"] + self._ref_offset - wf["position"][:, None]) @ wf["root_xmat"]  # R^T (p_ref - p)
        quat = quat_normalize(wf["quaternion"])
        rel_quat = quat_mul(quat_conj(quat)[:, None], rf["quaternion"])
        rel_quat = torch.where(rel_quat[..., :1] < 0, -rel_quat, rel_quat)
        terms = self._as_float32({
            "joints": rf["joints"],
            "root_pos": root_pos,
            "root_quat": rel_quat,
            "appendages": rf["appendages"] - wf["appendages"][:, None],
        })
        keep = self.ref_mask[sel][:, None].float()
        return {t: v * keep for t, v in terms.items()}

    def _record(self) -> None:
        i, agent, ref = self._recording
        agent.append(self.physics.qpos[i].cpu().numpy().copy())
        ref.append(self.reference_qpos(i).cpu().numpy())
