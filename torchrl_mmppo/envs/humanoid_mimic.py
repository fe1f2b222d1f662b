"""Batched CMU humanoid motion imitation: a plain-array simulator and its TorchRL environment.

:class:`MimicCore` simulates ``num_envs`` copies of dm_control's ``CMUHumanoidPositionControlledV2020``
(:mod:`torchrl_mmppo.envs.walker`) that track clips of a :class:`~torchrl_mmppo.envs.motions.MotionLibrary`.
It has a gym-like ``reset(mask)`` / ``step(actions)`` on numpy arrays and no TorchRL dependency;
``reset(mask, clip_index=..., frame_index=...)`` starts episodes at chosen frames (evaluation).
:class:`HumanoidMimicEnv` is a :class:`torchrl.envs.GymLikeEnv` with ``batch_size=[num_envs]`` around it.

Simulation. Physics timestep 0.005 s, control timestep 0.03 s (the clips' frame interval), so one env
step is 6 physics steps with the control held. All humanoids advance together through one
:class:`mujoco.batch.Batch` call (a C++ thread pool, ``nthread`` threads, no per-env Python), which also
returns the kinematics (body positions, orientations, centre of mass) at the new state; observations,
rewards and terminations are vectorised numpy over the batch. Why ``Batch`` rather than
``mujoco.rollout``: rollout returns states, and its sensor data describe the state one substep before
the last (as ``mj_step`` computes them), so body positions would need a second pass; ``Batch.step(6,
stage=mjSTAGE_VEL)`` computes them at the new state in the same threaded call, and on 256 envs runs
within a few percent of a bare ``mujoco.rollout`` of the same steps (``benchmarks/bench_env.py``).
With the same start state and actions the simulation is bit-identical to dm_control's
``MultiClipMocapTracking`` (``tests/envs/test_comic_reward.py``).

Episodes follow dm_control's ``MultiClipMocapTracking``: reference state initialisation at a uniformly
random (clip, frame) (or a chosen one) among the frames that leave ``ref_steps + min_steps`` frames to the clip's end
(position, orientation, joints and their velocities from the clip; the actuators' filter state is set
to the action that holds the reference pose, where dm_control leaves it at zero); after each step the
frame advances by one; termination when dm_control's tracking error (``0.5 * mean |body position error|
+ 0.5 * mean |joint error|``) exceeds ``termination_error_threshold``; truncation when the last frame
with ``ref_steps`` future frames is reached. Actions are in actuator order (alphabetical joint names,
dm_control's convention), in [-1, 1]: values outside are clipped (as MuJoCo's ``ctrlrange`` would);
non-finite values raise ``ValueError`` naming the offending env indices.

Stage-1 mode (``fixed_base=True``). The root is driven kinematically along the reference, raised by
``fixed_base_lift`` metres so the feet never reach the floor: before every physics substep the root
pose is set to the reference interpolated at that substep (linear position, normalised-lerp
orientation) and the root velocity to zero, so the limbs swing from a root that moves like the
reference but feels no inertial or contact forces. Only joint-level tracking remains to be learned.
Reference positions used for rewards, errors and reference observations are raised by the same lift.
State substitution: the base-state terms (``root_height``, ``gravity``, ``root_lin_vel``,
``root_ang_vel``) of the observation, privileged and AMP features are the reference's values at the
current frame.

Reference-free episodes. A fraction ``no_ref_fraction`` of episodes (drawn at reset) has
``ref_mask=False``: their ``("ref_observation", *)`` terms are zero. They still track a clip for the
reward, the diagnostics and the termination.

Keys (see ``docs/contract.md``). ``H`` = ``history``, ``K`` = ``ref_steps``; with ``history=1`` the
observation terms are ``[N, d]``, otherwise ``[N, H, d]`` (oldest first).

* ``("observation", term)``: ``joint_pos`` 56 and ``joint_vel`` 56 (mocap order), ``root_height`` 1,
  ``gravity`` 3 (unit gravity direction in the root frame), ``root_lin_vel`` 3 and ``root_ang_vel`` 3
  (root frame), ``end_effectors`` 12 (rradius, lradius, rfoot, lfoot relative to the root, root
  frame), ``prev_action`` 56 (the clipped action of the previous step; at reset the action holding the
  initial pose).
* ``("ref_observation", term)``, ``[N, K*d]`` for frames ``t+1 .. t+K``: ``joints`` 56 (reference
  joint angles), ``root_pos`` 3 (reference root position minus the current root position, in the
  current root frame), ``root_quat`` 4 (reference root orientation relative to the current one,
  ``conj(q) * q_ref`` with ``w >= 0``), ``appendages`` 15 (reference end effectors and head in the
  reference root frame minus the walker's own in its root frame).
* ``ref_mask`` ``[N]`` bool.
* ``("privileged", term)``, ``[N, d]``: the observation terms at the current step, plus
  ``actuator_activation`` 56 (the actuators' filter states), ``body_heights`` 31 (world z of the
  tracking bodies), ``tracking_error`` 1, ``clip_phase`` 1 (fraction of the clip played).
* ``amp_observation`` ``[N, F]``: :func:`~torchrl_mmppo.envs.motions.amp_features` of the state.
* diagnostics ``tracking_error``, ``joint_error`` (mean abs joint error, rad), ``mpjpe`` and
  ``mpjpe_local`` (mean body position error, global and root-relative, mm), all ``[N, 1]``;
  ``clip_index``, ``frame_index`` ``[N]`` int64.

Reward: ``RewardWeights.comic`` times dm_control's ``comic`` reward (:mod:`torchrl_mmppo.envs.rewards`),
plus ``alive`` per step, minus ``energy`` times the mean squared actuator force of the last substep
(dm_control's ``actuator_force`` channel) and ``action_rate`` times the mean squared action change.
"""
from __future__ import annotations

import dataclasses
import inspect
from collections.abc import Sequence

import mujoco
import numpy as np
import torch
from mujoco import batch as mjbatch
from tensordict import TensorDict
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import GymLikeEnv

from torchrl_mmppo.envs import rewards
from torchrl_mmppo.envs.walker import PHYSICS_TIMESTEP, WalkerModel, build_walker_model

__all__ = [
    "RewardWeights", "MimicCore", "HumanoidMimicEnv", "OBSERVATION_TERMS", "REFERENCE_TERMS",
    "OBSERVATION_KINDS", "REFERENCE_KINDS", "BASE_TERMS",
]

CONTROL_TIMESTEP = 0.03
# term -> size, for one time step
OBSERVATION_TERMS = {
    "joint_pos": 56,
    "joint_vel": 56,
    "root_height": 1,
    "gravity": 3,
    "root_lin_vel": 3,
    "root_ang_vel": 3,
    "end_effectors": 12,
    "prev_action": 56,
}
# observation terms replaced by the reference's values in fixed-base mode (state substitution)
BASE_TERMS = ("root_height", "gravity", "root_lin_vel", "root_ang_vel")
REFERENCE_TERMS = {"joints": 56, "root_pos": 3, "root_quat": 4, "appendages": 15}
EXTRA_PRIVILEGED_TERMS = {"actuator_activation": 56, "body_heights": 31, "tracking_error": 1, "clip_phase": 1}
# term -> kind of torchrl_mmppo.envs.cmu_mirror.TERM_KINDS (how the term changes under a left/right mirror)
OBSERVATION_KINDS = {
    "joint_pos": "joints",
    "joint_vel": "joint_vel",
    "root_height": "scalar",
    "gravity": "vector3",
    "root_lin_vel": "vector3",
    "root_ang_vel": "angular3",
    "end_effectors": "end_effectors",
    "prev_action": "action",
}
REFERENCE_KINDS = {"joints": "joints", "root_pos": "vector3", "root_quat": "quaternion_relative",
                   "appendages": "appendages"}
DIAGNOSTICS = ("tracking_error", "joint_error", "mpjpe", "mpjpe_local")
_REFERENCE_FIELDS = (
    "position", "quaternion", "joints", "joints_velocity", "velocity", "angular_velocity",
    "center_of_mass", "appendages", "body_positions", "body_quaternions",
)


@dataclasses.dataclass
class RewardWeights:
    """Weights of the reward terms (the reward is their weighted sum).

    Attributes:
        comic: dm_control's CoMic tracking reward (in [0, 1.45] before termination).
        alive: constant bonus per step.
        energy: penalty on ``mean(actuator_force ** 2)`` (N^2; dm_control's ``actuator_force`` uses 0.015).
        action_rate: penalty on ``mean((a_t - a_{t-1}) ** 2)``.

    Example:
        >>> RewardWeights(alive=0.1).alive
        0.1
    """

    comic: float = 1.0
    alive: float = 0.0
    energy: float = 0.0
    action_rate: float = 0.0


# ---------------------------------------------------------------- quaternions (w, x, y, z), batched
def _quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=-1,
    )


def _quat_conj(q: np.ndarray) -> np.ndarray:
    return q * np.array([1.0, -1.0, -1.0, -1.0])


def _rotate_inv(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Express world vectors ``v`` in the frame of unit quaternion ``q`` (``R(q)^T v``)."""
    w, u = q[..., :1], -q[..., 1:]
    t = 2.0 * np.cross(u, v)
    return v + w * t + np.cross(u, t)


class _ReferenceTable:
    """The library's clips as concatenated float64 numpy arrays (frame-major), for vectorised gathers."""

    def __init__(self, library):
        self.clip_ids = tuple(library.clip_ids)
        self.length = library.lengths.cpu().numpy().astype(np.int64)
        self.start = library.starts.cpu().numpy().astype(np.int64)
        self.fields = {name: library.fields[name].cpu().numpy().astype(np.float64) for name in _REFERENCE_FIELDS}
        if abs(float(library.dt) - CONTROL_TIMESTEP) > 1e-6:
            raise ValueError(
                f"clips must be sampled every {CONTROL_TIMESTEP} s (the control timestep), got dt {library.dt}"
            )


class MimicCore:
    """``num_envs`` CMU humanoids tracking mocap clips, stepped together; numpy in, numpy out.

    The batched simulator behind :class:`HumanoidMimicEnv`, usable without TorchRL. ``reset`` and
    ``step`` return an observation dict keyed like the TensorDict of the TorchRL env (tuples for the
    groups: ``("observation", "joint_pos")``, ...), float32 arrays with batch dim ``num_envs``; the
    module docstring lists every key and the episode rules.

    Args:
        num_envs: number of humanoids ``N``.
        clips: clip ids to load (a :class:`~torchrl_mmppo.envs.motions.MotionLibrary` selection);
            ``None`` loads the library's default set. Ignored when ``motion_library`` is given.
        motion_library: an existing library to track.
        ref_steps: number ``K`` of future reference frames in the reference terms (dm_control: 1..5).
        history: number ``H`` of past steps stacked in each observation term.
        fixed_base: stage-1 mode, the root driven along the raised reference (module docstring).
        fixed_base_lift: how far (m) the root is raised above the reference in ``fixed_base`` mode.
        no_ref_fraction: probability that an episode carries no reference (``ref_mask`` False).
        termination_error_threshold: terminate where the tracking error exceeds it (dm_control: 0.3).
        reward_weights: :class:`RewardWeights` (default: the comic reward alone).
        min_steps: a start frame leaves at least this many steps before truncation (dm_control: 10).
        nthread: threads of the physics thread pool.
        seed: seed of the start-state / reference-mask sampling.

    Attributes (read them; the core owns them):
        clip, frame: ``[N]`` int64, each env's clip index and current frame in it.
        ref_mask: ``[N]`` bool, whether the episode carries a reference.
        num_start_frames: ``[num_clips]`` the number of valid start frames of each clip.
        prev_action: ``[N, 56]`` the last (clipped) action.
        reference: the clips as numpy arrays: ``reference.fields[name]`` float64 ``[total_frames, dim]``,
            clip ``c`` at rows ``reference.start[c] : reference.start[c] + reference.length[c]``.
        walker: the :class:`~torchrl_mmppo.envs.walker.WalkerModel` (index tables).
        motion_library: the :class:`~torchrl_mmppo.envs.motions.MotionLibrary`.

    Example:
        >>> import numpy as np
        >>> core = MimicCore(num_envs=2, seed=0)
        >>> obs = core.reset()
        >>> obs["observation", "joint_pos"].shape, obs["ref_observation", "joints"].shape
        ((2, 56), (2, 280))
        >>> obs, reward, terminated, truncated, info = core.step(np.zeros((2, 56)))
        >>> reward.shape, terminated.dtype
        ((2,), dtype('bool'))
    """

    physics_dt = PHYSICS_TIMESTEP
    control_dt = CONTROL_TIMESTEP

    def __init__(
        self,
        num_envs: int,
        clips: Sequence[str] | None = None,
        *,
        motion_library=None,
        ref_steps: int = 5,
        history: int = 1,
        fixed_base: bool = False,
        fixed_base_lift: float = 0.3,
        no_ref_fraction: float = 0.0,
        termination_error_threshold: float = 0.3,
        reward_weights: RewardWeights | None = None,
        min_steps: int = 10,
        nthread: int = 2,
        seed: int | None = None,
    ):
        if int(num_envs) < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        if int(ref_steps) < 1 or int(history) < 1 or int(min_steps) < 1:
            raise ValueError(f"ref_steps, history and min_steps must be >= 1, got {ref_steps}, {history}, {min_steps}")
        if not 0.0 <= no_ref_fraction <= 1.0:
            raise ValueError(f"no_ref_fraction must be in [0, 1], got {no_ref_fraction}")
        if not termination_error_threshold > 0:
            raise ValueError(f"termination_error_threshold must be positive, got {termination_error_threshold}")
        self.num_envs, self.ref_steps, self.history = int(num_envs), int(ref_steps), int(history)
        self.fixed_base, self.fixed_base_lift = bool(fixed_base), float(fixed_base_lift)
        self.no_ref_fraction = float(no_ref_fraction)
        self.termination_error_threshold = float(termination_error_threshold)
        self.reward_weights = reward_weights if reward_weights is not None else RewardWeights()
        self.min_steps = int(min_steps)
        self.n_substeps = int(round(self.control_dt / self.physics_dt))

        if motion_library is None:
            from torchrl_mmppo.envs.motions import MotionLibrary

            motion_library = MotionLibrary(clips=clips)
        self.motion_library = motion_library
        self.reference = _ReferenceTable(motion_library)
        self._num_starts = np.maximum(0, self.reference.length - self.ref_steps - self.min_steps)
        if self._num_starts.sum() == 0:
            raise ValueError(
                f"no clip is long enough for ref_steps={ref_steps} + min_steps={min_steps} frames: "
                f"lengths {dict(zip(self.reference.clip_ids, self.reference.length.tolist()))}"
            )
        self._start_cdf = np.cumsum(self._num_starts)

        self.walker: WalkerModel = build_walker_model(self.physics_dt)
        w = self.walker
        self._frame_body = int(w.model.body_parentid[w.root_body_id])  # holds the free joint (dm_control's CoM)
        self._root_qpos, self._root_qvel = w.root_qposadr, w.root_dofadr
        self._batch = mjbatch.Batch(w.model, self.num_envs, nthread=int(nthread))
        b = self._batch
        self._qpos, self._qvel, self._act, self._ctrl = b.bind("qpos"), b.bind("qvel"), b.bind("act"), b.bind("ctrl")
        self._warmstart = b.bind("qacc_warmstart")
        self._xpos, self._xquat, self._xmat = b.bind("xpos"), b.bind("xquat"), b.bind("xmat")
        self._subtree_com, self._actuator_force = b.bind("subtree_com"), b.bind("actuator_force")
        self._actuated_act = w.model.actuator_actadr[w.actuator_ids].astype(np.int64)  # filter state per actuator
        n = self.num_envs
        self.clip = np.zeros(n, dtype=np.int64)
        self.frame = np.zeros(n, dtype=np.int64)
        self.ref_mask = np.ones(n, dtype=bool)
        self.prev_action = np.zeros((n, w.num_actuators))
        self._last_action = np.zeros((n, w.num_actuators))
        self._history = {t: np.zeros((n, self.history, d), dtype=np.float32) for t, d in OBSERVATION_TERMS.items()}
        self._ref_offset = np.array([0.0, 0.0, self.fixed_base_lift if self.fixed_base else 0.0])
        self._recording: tuple[int, list, list] | None = None
        self._started = False
        self.rng = np.random.default_rng(seed)

    # ------------------------------------------------------------------ public API
    @property
    def clip_ids(self) -> tuple[str, ...]:
        return self.reference.clip_ids

    @property
    def num_start_frames(self) -> np.ndarray:
        """``[num_clips]`` int64: clip ``c``'s valid start frames are ``0 .. num_start_frames[c] - 1``.

        A start leaves ``ref_steps + min_steps`` frames to the clip's end (``min_steps`` steps before
        truncation); a clip shorter than that has none.
        """
        return self._num_starts.copy()

    def seed(self, seed: int | None) -> None:
        """Reseed the sampling of start states and reference masks (physics is deterministic)."""
        self.rng = np.random.default_rng(seed)

    def reset(
        self,
        mask: np.ndarray | None = None,
        *,
        clip_index=None,
        frame_index=None,
        ref_mask=None,
    ) -> dict:
        """Start new episodes where ``mask`` is True (all envs if ``None``); return every env's observation.

        By default each new episode starts at a random valid (clip, frame) and draws its reference coin
        (module docstring). ``clip_index`` / ``frame_index`` / ``ref_mask`` choose them instead, one
        entry per reset env (in env order; a scalar applies to all of them). The first reset of the
        core always resets every env: envs outside ``mask`` then start at random.

        Args:
            mask: ``[N]`` bool, the envs to reset.
            clip_index: clip indices (into :attr:`clip_ids`); ``None`` draws (clip, frame) at random.
            frame_index: start frames in those clips, each in ``[0, length - ref_steps - min_steps)``
                (so that ``min_steps`` steps remain before truncation); default 0, the clip's first frame.
                Needs ``clip_index``.
            ref_mask: whether each new episode carries a reference; ``None`` draws it
                (``no_ref_fraction``). With ``clip_index`` and ``ref_mask`` given nothing is drawn from ``rng``.

        Raises:
            ValueError: a wrong mask shape, a wrong number of entries, a clip index out of range, a
                frame past the clip's last valid start (the message names the valid range), or
                ``frame_index`` without ``clip_index``.

        Example:
            >>> core = MimicCore(num_envs=3, seed=0)
            >>> _ = core.reset()
            >>> _ = core.reset(np.array([True, False, True]), clip_index=[4, 7], frame_index=[0, 12])
            >>> core.clip[[0, 2]].tolist(), core.frame[[0, 2]].tolist()
            ([4, 7], [0, 12])
        """
        ids = np.arange(self.num_envs)
        if mask is not None:
            mask = np.asarray(mask, dtype=bool).reshape(-1)
            if mask.shape != (self.num_envs,):
                raise ValueError(f"reset mask must have {self.num_envs} entries, got shape {mask.shape}")
            ids = np.flatnonzero(mask)
        clip, frame, coin = self._check_starts(len(ids), clip_index, frame_index, ref_mask)
        if not self._started:
            if clip is None and coin is None:
                ids = np.arange(self.num_envs)
            elif len(ids) < self.num_envs:
                self._start_episodes(np.setdiff1d(np.arange(self.num_envs), ids))
        if len(ids):
            self._start_episodes(ids, clip, frame, coin)
        reset_ids = ids if self._started else np.arange(self.num_envs)
        self._started = True
        obs, _ = self._observe(reset_ids=reset_ids)
        return obs

    def step(self, actions: np.ndarray):
        """Advance every env by one control step.

        Args:
            actions: ``[N, 56]`` in actuator order; clipped to [-1, 1]; non-finite rows raise ``ValueError``.

        Returns:
            ``(obs, reward [N], terminated [N] bool, truncated [N] bool, info)``; ``info`` holds the
            weighted reward terms (``"reward_terms"``) of this step.
        """
        if not self._started:
            raise RuntimeError("call reset() before step()")
        a = np.asarray(actions, dtype=np.float64)
        if a.shape != self.prev_action.shape:
            raise ValueError(f"actions must have shape {self.prev_action.shape} (num_envs, 56), got {a.shape}")
        bad = ~np.isfinite(a).all(axis=1)
        if bad.any():
            raise ValueError(f"non-finite actions for env indices {np.flatnonzero(bad).tolist()}")
        a = np.clip(a, -1.0, 1.0)
        self._ctrl[:, self.walker.actuator_ids] = a
        diverged = self._simulate()
        self.frame = np.minimum(self.frame + 1, self._last_frame(self.clip))
        self._last_action, self.prev_action = self.prev_action, a
        obs, ev = self._observe()
        reward, terms = self._reward(ev)
        terminated = (ev["tracking_error"] > self.termination_error_threshold) | diverged
        truncated = (self.frame >= self._last_frame(self.clip)) & ~terminated
        return obs, reward, terminated, truncated, {"reward_terms": terms}

    def evaluate(self) -> dict:
        """Reward terms, tracking error and diagnostics of the current state against the current frame."""
        ev = self._evaluate()
        ev["reward"], ev["reward_terms"] = self._reward(ev)
        return ev

    def set_state(self, qpos: np.ndarray, qvel: np.ndarray, act: np.ndarray | None = None) -> None:
        """Overwrite every env's physics state and recompute its kinematics.

        ``qpos`` [N, nq], ``qvel`` [N, nv] and ``act`` [N, na] are whole MuJoCo vectors of the walker model
        (as ``MjData.qpos`` / ``qvel`` / ``act``); the episode bookkeeping (clip, frame) is unchanged.
        """
        self._qpos[:] = qpos
        self._qvel[:] = qvel
        if act is not None:
            self._act[:] = act
        self._batch.forward(stage=mujoco.mjtStage.mjSTAGE_VEL)

    def reference_action(self, steps_ahead: int = 1) -> np.ndarray:
        """``[N, 56]`` actions (in [-1, 1]) whose position targets are each env's reference pose ``steps_ahead`` frames on.

        With ``steps_ahead=1`` (the frame the next step moves to) this is the action that tracks the
        reference open-loop, up to the actuators' lag (dm_control's ``cmu_pose_to_actuation``).
        """
        ref = self.reference
        g = ref.start[self.clip] + np.minimum(self.frame + steps_ahead, ref.length[self.clip] - 1)
        return np.clip(self.walker.pose_to_action(ref.fields["joints"][g]), -1.0, 1.0)

    def reference_qpos(self, env_index: int) -> np.ndarray:
        """The reference pose of one env at its current frame, as a qpos of the walker ([63], raised in fixed-base mode)."""
        g = self.reference.start[self.clip[env_index]] + self.frame[env_index]
        f = self.reference.fields
        adr, values = self.walker.qpos(f["position"][g] + self._ref_offset, f["quaternion"][g], f["joints"][g])
        qpos = np.zeros(self.walker.model.nq)
        qpos[adr] = values
        return qpos

    def start_recording(self, env_index: int = 0) -> None:
        """Record env ``env_index``'s qpos and its reference qpos after every reset/step (for rendering)."""
        if not 0 <= env_index < self.num_envs:
            raise IndexError(f"env_index {env_index} out of range for {self.num_envs} envs")
        self._recording = (int(env_index), [], [])
        self._record()

    def stop_recording(self) -> tuple[np.ndarray, np.ndarray]:
        """Stop recording; return ``(agent_qpos [T, 63], reference_qpos [T, 63])``."""
        if self._recording is None:
            raise RuntimeError("start_recording() was not called")
        _, agent, ref = self._recording
        self._recording = None
        return np.asarray(agent), np.asarray(ref)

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

    def close(self) -> None:
        self._batch = None

    # ------------------------------------------------------------------ episodes
    def _last_frame(self, clip: np.ndarray) -> np.ndarray:
        return self.reference.length[clip] - 1 - self.ref_steps

    def _check_starts(self, n: int, clip_index, frame_index, ref_mask):
        """Validated ``(clip, frame, ref_mask)`` arrays of ``n`` entries (``None`` where not given)."""

        def entries(name, value, dtype):
            arr = np.asarray(value)
            if arr.ndim == 0:
                arr = np.full(n, arr.item())
            if arr.ndim != 1 or len(arr) != n:
                raise ValueError(f"{name} must have one entry per reset env ({n}), got shape {np.shape(value)}")
            if dtype is bool:
                if arr.dtype != bool:
                    raise ValueError(f"{name} must be boolean, got dtype {arr.dtype}")
                return arr
            if arr.dtype == bool or not np.issubdtype(arr.dtype, np.integer):
                raise ValueError(f"{name} must hold integers, got {arr.tolist()} (dtype {arr.dtype})")
            return arr.astype(np.int64)

        if frame_index is not None and clip_index is None:
            raise ValueError("frame_index needs clip_index (the clips the frames belong to)")
        clip = frame = None
        if clip_index is not None:
            clip = entries("clip_index", clip_index, np.int64)
            n_clips = len(self.reference.length)
            bad = (clip < 0) | (clip >= n_clips)
            if bad.any():
                raise ValueError(
                    f"clip_index {clip[bad].tolist()} out of range: valid clip indices are 0..{n_clips - 1}"
                )
            frame = np.zeros(n, dtype=np.int64)
            if frame_index is not None:
                frame = entries("frame_index", frame_index, np.int64)
            starts = self._num_starts[clip]
            bad = (frame < 0) | (frame >= starts)
            if bad.any():
                i = int(np.flatnonzero(bad)[0])
                c = int(clip[i])
                valid = f"0..{starts[i] - 1}" if starts[i] > 0 else "none (the clip is too short)"
                raise ValueError(
                    f"frame_index {int(frame[i])} of clip {c} ({self.clip_ids[c]!r}, {self.reference.length[c]} "
                    f"frames) is not a valid start: valid start frames are {valid}, leaving ref_steps="
                    f"{self.ref_steps} + min_steps={self.min_steps} frames ahead"
                )
        coin = None if ref_mask is None else entries("ref_mask", ref_mask, bool)
        return clip, frame, coin

    def _start_episodes(self, ids: np.ndarray, clip=None, frame=None, ref_mask=None) -> None:
        """Reference state initialisation of envs ``ids``: random (clip, frame) and coin unless given."""
        if clip is None:
            u = self.rng.integers(int(self._start_cdf[-1]), size=len(ids))
            clip = np.searchsorted(self._start_cdf, u, side="right")
            frame = u - (self._start_cdf[clip] - self._num_starts[clip])
        if ref_mask is None:
            ref_mask = self.rng.random(len(ids)) >= self.no_ref_fraction
        self.clip[ids], self.frame[ids] = clip, frame
        self.ref_mask[ids] = ref_mask
        g = self.reference.start[clip] + frame
        f = self.reference.fields
        w = self.walker
        self._batch.reset(ids, stage=mujoco.mjtStage.mjSTAGE_NONE)
        adr, qpos = w.qpos(f["position"][g] + self._ref_offset, f["quaternion"][g], f["joints"][g])
        vadr, qvel = w.qvel(f["velocity"][g], f["angular_velocity"][g], f["joints_velocity"][g])
        if self.fixed_base:
            qvel[:, : len(self._root_qvel)] = 0.0
        hold = np.clip(w.pose_to_action(f["joints"][g]), -1.0, 1.0)
        self._qpos[np.ix_(ids, adr)] = qpos
        self._qvel[np.ix_(ids, vadr)] = qvel
        self._act[np.ix_(ids, self._actuated_act)] = hold
        self._ctrl[np.ix_(ids, w.actuator_ids)] = hold
        self._batch.forward(ids, stage=mujoco.mjtStage.mjSTAGE_VEL)
        self.prev_action[ids] = hold
        self._last_action[ids] = hold

    def _simulate(self) -> np.ndarray:
        """Run the physics substeps of one control step; return a mask of envs whose simulation failed.

        A simulation MuJoCo raises on keeps its previous state (``mujoco.batch.SimulationError``) while
        the others go on; such envs, and any with a non-finite state, are reported as terminated.
        """
        failed = np.zeros(self.num_envs, dtype=bool)

        def call(fn, **kwargs):
            try:
                fn(**kwargs)
            except mjbatch.SimulationError as err:
                failed[err.ids] = True

        stage_vel = mujoco.mjtStage.mjSTAGE_VEL
        if not self.fixed_base:
            call(self._batch.step, nstep=self.n_substeps, stage=stage_vel)
        else:
            f = self.reference.fields
            g = self.reference.start[self.clip] + self.frame
            g1 = np.minimum(g + 1, self.reference.start[self.clip] + self.reference.length[self.clip] - 1)
            p0, p1 = f["position"][g] + self._ref_offset, f["position"][g1] + self._ref_offset
            q0, q1 = f["quaternion"][g], f["quaternion"][g1]
            q1 = np.where((q0 * q1).sum(-1, keepdims=True) < 0, -q1, q1)
            for k in range(self.n_substeps + 1):
                alpha = k / self.n_substeps
                q = (1 - alpha) * q0 + alpha * q1
                self._qpos[:, self._root_qpos[:3]] = (1 - alpha) * p0 + alpha * p1
                self._qpos[:, self._root_qpos[3:]] = q / np.linalg.norm(q, axis=-1, keepdims=True)
                self._qvel[:, self._root_qvel] = 0.0
                if k < self.n_substeps:
                    call(self._batch.step, nstep=1)
            call(self._batch.forward, stage=stage_vel)
        return failed | ~np.isfinite(self._qpos).all(axis=1) | ~np.isfinite(self._qvel).all(axis=1)

    # ------------------------------------------------------------------ features
    def _walker_features(self) -> dict:
        """The walker's dm_control features (``utils.get_features``) plus root frame quantities, batched."""
        w = self.walker
        root = w.root_body_id
        rmat = self._xmat[:, root].reshape(-1, 3, 3)
        root_xpos = self._xpos[:, root]
        rel = self._xpos[:, w.appendage_body_ids] - root_xpos[:, None]
        qvel_root = self._qvel[:, self._root_qvel]
        return {
            "position": self._qpos[:, self._root_qpos[:3]],
            "quaternion": self._qpos[:, self._root_qpos[3:]],
            "joints": self._qpos[:, w.joint_qposadr],
            "joints_velocity": self._qvel[:, w.joint_dofadr],
            "center_of_mass": self._subtree_com[:, self._frame_body],
            "appendages": np.einsum("nbj,nji->nbi", rel, rmat).reshape(len(rel), -1),
            "body_positions": self._xpos[:, w.tracking_body_ids],
            "body_quaternions": self._xquat[:, w.tracking_body_ids],
            "root_xpos": root_xpos,
            "root_xmat": rmat,
            "velocity": qvel_root[:, :3],
            "angular_velocity": qvel_root[:, 3:],
        }

    def _ref_at(self, g: np.ndarray, fields: Sequence[str] = _REFERENCE_FIELDS) -> dict:
        """Reference ``fields`` at global frames ``g`` (any shape), positions raised in fixed-base mode."""
        f, lead = self.reference.fields, np.shape(g)
        out = {k: f[k][g] for k in fields}
        for k in ("position", "center_of_mass"):
            if k in out:
                out[k] = out[k] + self._ref_offset
        if "body_positions" in out:
            out["body_positions"] = out["body_positions"].reshape(*lead, -1, 3) + self._ref_offset
        if "body_quaternions" in out:
            out["body_quaternions"] = out["body_quaternions"].reshape(*lead, -1, 4)
        return out

    def _evaluate(self) -> dict:
        wf = self._walker_features()
        g = self.reference.start[self.clip] + self.frame
        rf = self._ref_at(g)
        err = rewards.tracking_error(wf["joints"], rf["joints"], wf["body_positions"], rf["body_positions"])
        body_err = np.linalg.norm(wf["body_positions"] - rf["body_positions"], axis=-1)
        local = (wf["body_positions"] - wf["position"][:, None]) - (rf["body_positions"] - rf["position"][:, None])
        return {
            "walker": wf,
            "reference": rf,
            "global_frame": g,
            "tracking_error": err,
            "joint_error": np.abs(wf["joints"] - rf["joints"]).mean(axis=1),
            "mpjpe": 1000.0 * body_err.mean(axis=1),
            "mpjpe_local": 1000.0 * np.linalg.norm(local, axis=-1).mean(axis=1),
        }

    def _reward(self, ev: dict) -> tuple[np.ndarray, dict]:
        rw = self.reward_weights
        comic, _ = rewards.comic_reward(ev["walker"], ev["reference"], ev["tracking_error"],
                                        self.termination_error_threshold)
        terms = {"comic": rw.comic * comic}
        if rw.alive:
            terms["alive"] = np.full(self.num_envs, float(rw.alive))
        if rw.energy:
            terms["energy"] = -rw.energy * np.mean(self._actuator_force[:, self.walker.actuator_ids] ** 2, axis=1)
        if rw.action_rate:
            terms["action_rate"] = -rw.action_rate * np.mean((self.prev_action - self._last_action) ** 2, axis=1)
        return sum(terms.values()), terms

    def _base_terms(self, wf: dict, rf: dict) -> dict:
        """Root height, gravity, root velocities in the root frame: the walker's, or the reference's in fixed-base mode."""
        if self.fixed_base:
            quat, pos = rf["quaternion"], rf["position"] - self._ref_offset
            lin = _rotate_inv(quat / np.linalg.norm(quat, axis=-1, keepdims=True), rf["velocity"])
            ang = rf["angular_velocity"]
            gravity = _rotate_inv(quat / np.linalg.norm(quat, axis=-1, keepdims=True), np.array([0.0, 0.0, -1.0]))
        else:
            rmat = wf["root_xmat"]
            pos = wf["position"]
            lin = np.einsum("nj,nji->ni", wf["velocity"], rmat)
            ang = wf["angular_velocity"]
            gravity = -rmat[:, 2, :]
        return {"root_height": pos[:, 2:3], "gravity": gravity, "root_lin_vel": lin, "root_ang_vel": ang}

    def _observe(self, reset_ids: np.ndarray | None = None) -> tuple[dict, dict]:
        ev = self._evaluate()
        wf, rf, n = ev["walker"], ev["reference"], self.num_envs
        current = {
            "joint_pos": wf["joints"],
            "joint_vel": wf["joints_velocity"],
            **self._base_terms(wf, rf),
            "end_effectors": wf["appendages"][:, :12],
            "prev_action": self.prev_action,
        }
        obs = {}
        for term, value in current.items():
            buf = self._history[term]
            if reset_ids is None:
                buf[:, :-1] = buf[:, 1:]
                buf[:, -1] = value
            else:
                buf[reset_ids] = np.asarray(value[reset_ids], dtype=np.float32)[:, None]
            obs["observation", term] = buf[:, 0].copy() if self.history == 1 else buf.copy()
        for term, value in self._reference_terms(ev).items():
            obs["ref_observation", term] = value
        obs["ref_mask"] = self.ref_mask.copy()
        phase = self.frame / np.maximum(1, self.reference.length[self.clip] - 1)
        privileged = dict(current)
        privileged.update(
            actuator_activation=self._act[:, self._actuated_act],
            body_heights=wf["body_positions"][..., 2],
            tracking_error=ev["tracking_error"][:, None],
            clip_phase=phase[:, None],
        )
        for term, value in privileged.items():
            obs["privileged", term] = np.asarray(value, dtype=np.float32).reshape(n, -1)
        obs["amp_observation"] = self._amp_features(wf, rf)
        for key in DIAGNOSTICS:
            obs[key] = np.asarray(ev[key], dtype=np.float32)[:, None]
        obs["clip_index"] = self.clip.copy()
        obs["frame_index"] = self.frame.copy()
        if self._recording is not None:
            self._record()
        return obs, ev

    def _amp_features(self, wf: dict, rf: dict) -> np.ndarray:
        """:func:`~torchrl_mmppo.envs.motions.amp_features` of the state (base velocities substituted in fixed-base mode)."""
        from torchrl_mmppo.envs.motions import amp_features

        ee_world = self._xpos[:, self.walker.end_effector_body_ids] - self._ref_offset
        if self.fixed_base:
            quat = rf["quaternion"] / np.linalg.norm(rf["quaternion"], axis=-1, keepdims=True)
            lin_world = rf["velocity"]
            ang_world = _rotate_inv(_quat_conj(quat), rf["angular_velocity"])
        else:
            lin_world = wf["velocity"]
            ang_world = np.einsum("nij,nj->ni", wf["root_xmat"], wf["angular_velocity"])
        return amp_features(wf["position"] - self._ref_offset, wf["quaternion"], wf["joints"],
                            wf["joints_velocity"], lin_world, ang_world, ee_world)

    def _reference_terms(self, ev: dict) -> dict:
        wf, n, k = ev["walker"], self.num_envs, self.ref_steps
        last = self.reference.start[self.clip] + self.reference.length[self.clip] - 1
        g = np.minimum(ev["global_frame"][:, None] + np.arange(1, k + 1), last[:, None])
        rf = self._ref_at(g, ("position", "quaternion", "joints", "appendages"))
        rmat = wf["root_xmat"]
        root_pos = np.einsum("nkj,nji->nki", rf["position"] - wf["position"][:, None], rmat)
        quat = wf["quaternion"] / np.linalg.norm(wf["quaternion"], axis=-1, keepdims=True)
        rel_quat = _quat_mul(_quat_conj(quat)[:, None], rf["quaternion"])
        rel_quat *= np.where(rel_quat[..., :1] < 0, -1.0, 1.0)
        terms = {
            "joints": rf["joints"],
            "root_pos": root_pos,
            "root_quat": rel_quat,
            "appendages": rf["appendages"] - wf["appendages"][:, None],
        }
        keep = self.ref_mask[:, None].astype(np.float32)
        return {t: np.asarray(v, dtype=np.float32).reshape(n, -1) * keep for t, v in terms.items()}

    def _record(self) -> None:
        i, agent, ref = self._recording
        agent.append(np.array(self._qpos[i]))
        ref.append(self.reference_qpos(i))


class HumanoidMimicEnv(GymLikeEnv):
    """TorchRL environment of ``num_envs`` CMU humanoids imitating motion capture (batch size ``[num_envs]``).

    A :class:`~torchrl.envs.GymLikeEnv` around :class:`MimicCore` (all arguments are the core's, see
    there and the module docstring for keys, episodes, the fixed-base mode and the reward). Partial
    resets follow TorchRL's ``"_reset"`` mask: only the masked envs start new episodes.

    Chosen starts. ``env.reset(td=None, *, clip_index=None, frame_index=None, ref_mask=None)``: the
    keyword arguments go to :meth:`MimicCore.reset` (like :class:`~torchrl.envs.GymLikeEnv`'s other
    reset arguments, which reach the native ``reset``) and start the reset envs at the given clip
    indices (into ``env.core.clip_ids``) and frames (default 0, the clip's first frame), with the given
    reference flags (default: drawn); one entry per reset env, i.e. per True entry of ``"_reset"``
    (all envs without a mask), or a scalar for all. A frame must leave ``min_steps`` steps before
    truncation (``env.core.num_start_frames``); bad values raise ``ValueError`` naming the valid range.
    Keyword arguments pass through a :class:`~torchrl.envs.TransformedEnv` unchanged, and they never
    reach the TensorDict, so the automatic resets of ``step_and_maybe_reset`` / collectors stay random.

    Args:
        num_envs: number of humanoids.
        clips: clip ids of the motion library (``None``: the 36 WALK_TINY clips).
        ref_steps: future reference frames ``K`` (default 5).
        history: observation history ``H`` (default 1: terms are ``[N, d]``).
        fixed_base: stage-1 mode (root driven along the raised reference, base terms substituted).
        no_ref_fraction: fraction of episodes without reference (``ref_mask`` False).
        termination_error_threshold: dm_control's tracking-error threshold (0.3).
        reward_weights: :class:`RewardWeights`.
        seed: seed for start states and reference masks (``env.set_seed`` reseeds).
        device: device of the output TensorDicts (the simulation runs on the CPU).
        **core_kwargs: further :class:`MimicCore` arguments (``motion_library``, ``fixed_base_lift``,
            ``min_steps``, ``nthread``).

    Also exposes ``env.mirror`` (the CMU left/right :class:`~torchrl_mmppo.envs.mirror.MirrorOperator`
    for this term layout), ``env.motion_library``, ``env.control_dt`` (0.03 s) and
    ``env.start_recording(i)`` / ``env.stop_recording()`` (agent and reference qpos, for rendering).

    Example:
        >>> from torchrl.envs.utils import check_env_specs
        >>> env = HumanoidMimicEnv(num_envs=2, seed=0)
        >>> check_env_specs(env)
        >>> td = env.rollout(3)
        >>> td["next", "observation", "joint_pos"].shape, td["next", "ref_observation", "joints"].shape
        (torch.Size([2, 3, 56]), torch.Size([2, 3, 280]))
        >>> td = env.reset(clip_index=[3, 5], frame_index=[0, 20], ref_mask=True)
        >>> td["clip_index"].tolist(), td["frame_index"].tolist()
        ([3, 5], [0, 20])
        >>> td["_reset"] = torch.tensor([[False], [True]])  # partial: env 0 keeps its episode
        >>> env.reset(td, clip_index=[1])["clip_index"].tolist()
        [3, 1]
    """

    libname = "torchrl_mmppo"

    def __init__(
        self,
        num_envs: int = 16,
        clips: Sequence[str] | None = None,
        *,
        ref_steps: int = 5,
        history: int = 1,
        fixed_base: bool = False,
        no_ref_fraction: float = 0.0,
        termination_error_threshold: float = 0.3,
        reward_weights: RewardWeights | None = None,
        seed: int | None = None,
        device="cpu",
        **core_kwargs,
    ):
        core_kwargs.update(
            num_envs=num_envs, clips=clips, ref_steps=ref_steps, history=history, fixed_base=fixed_base,
            no_ref_fraction=no_ref_fraction, termination_error_threshold=termination_error_threshold,
            reward_weights=reward_weights, seed=seed,
        )
        super().__init__(device=device, batch_size=torch.Size([int(num_envs)]), core_kwargs=core_kwargs)
        self._mirror = None

    # ---- _EnvWrapper / GymLikeEnv hooks
    def _check_kwargs(self, kwargs: dict):
        unknown = set(kwargs["core_kwargs"]) - set(inspect.signature(MimicCore).parameters)
        if unknown:
            raise TypeError(f"HumanoidMimicEnv got unknown arguments {sorted(unknown)}")

    def _build_env(self, core_kwargs: dict) -> MimicCore:
        return MimicCore(**core_kwargs)

    def _init_env(self):
        return None

    def _make_specs(self, env: MimicCore) -> None:
        n, h, k = env.num_envs, env.history, env.ref_steps
        shape = torch.Size([n])

        def vec(d, *lead):
            return Unbounded(shape=torch.Size([n, *lead, d]), dtype=torch.float32, device=self.device)

        obs_shape = (h,) if h > 1 else ()
        privileged = {**OBSERVATION_TERMS, **EXTRA_PRIVILEGED_TERMS}
        from torchrl_mmppo.envs.motions import AMP_FEATURE_DIM

        self.observation_spec = Composite(
            observation=Composite({t: vec(d, *obs_shape) for t, d in OBSERVATION_TERMS.items()}, shape=shape),
            ref_observation=Composite({t: vec(d * k) for t, d in REFERENCE_TERMS.items()}, shape=shape),
            privileged=Composite({t: vec(d) for t, d in privileged.items()}, shape=shape),
            ref_mask=Categorical(2, shape=shape, dtype=torch.bool, device=self.device),
            amp_observation=vec(AMP_FEATURE_DIM),
            clip_index=Unbounded(shape=shape, dtype=torch.int64, device=self.device),
            frame_index=Unbounded(shape=shape, dtype=torch.int64, device=self.device),
            **{d: vec(1) for d in DIAGNOSTICS},
            shape=shape,
        )
        self.action_spec = Bounded(-1.0, 1.0, shape=torch.Size([n, env.walker.num_actuators]), dtype=torch.float32,
                                   device=self.device)
        self.reward_spec = Unbounded(shape=torch.Size([n, 1]), dtype=torch.float32, device=self.device)
        flag = Categorical(2, shape=torch.Size([n, 1]), dtype=torch.bool, device=self.device)
        self.done_spec = Composite(done=flag.clone(), terminated=flag.clone(), truncated=flag.clone(), shape=shape)

    @staticmethod
    def _nest(obs: dict) -> dict:
        """The core's ``(group, term)``-keyed arrays as nested dicts of tensors (sharing memory)."""
        out = {}
        for key, value in obs.items():
            value = torch.from_numpy(value)
            if isinstance(key, tuple):
                out.setdefault(key[0], {})[key[1]] = value
            else:
                out[key] = value
        return out

    def _output_transform(self, step_outputs_tuple):
        obs, reward, terminated, truncated, info = step_outputs_tuple
        reward = torch.from_numpy(reward.astype(np.float32)[:, None])
        return self._nest(obs), reward, terminated[:, None], truncated[:, None], None, info

    def _reset_output_transform(self, reset_outputs_tuple):
        return self._nest(reset_outputs_tuple), None

    def _reset(self, tensordict=None, *, clip_index=None, frame_index=None, ref_mask=None, **kwargs):
        if kwargs:
            raise TypeError(
                f"HumanoidMimicEnv.reset got unknown keyword arguments {sorted(kwargs)}; "
                "it takes clip_index, frame_index and ref_mask"
            )
        mask = None
        if tensordict is not None and "_reset" in tensordict.keys():
            mask = tensordict.get("_reset").reshape(self.batch_size).cpu().numpy()
        starts = {name: value.cpu().numpy() if isinstance(value, torch.Tensor) else value
                  for name, value in (("clip_index", clip_index), ("frame_index", frame_index),
                                      ("ref_mask", ref_mask))}
        obs, _ = self._reset_output_transform(self._env.reset(mask, **starts))
        out = TensorDict(obs, batch_size=self.batch_size)
        return out.to(self.device) if self.device is not None else out

    def _set_seed(self, seed: int | None):
        self._env.seed(seed)

    # ---- conveniences
    @property
    def motion_library(self):
        return self._env.motion_library

    @property
    def control_dt(self) -> float:
        return self._env.control_dt

    @property
    def mirror(self):
        """The CMU humanoid's left/right :class:`~torchrl_mmppo.envs.mirror.MirrorOperator` (:meth:`MimicCore.mirror_operator`)."""
        if self._mirror is None:
            self._mirror = self._env.mirror_operator()
        return self._mirror

    @property
    def core(self) -> MimicCore:
        return self._env

    def start_recording(self, env_index: int = 0) -> None:
        """Record one env's qpos and its reference's after every reset/step (see :meth:`MimicCore.start_recording`)."""
        self._env.start_recording(env_index)

    def stop_recording(self) -> tuple[np.ndarray, np.ndarray]:
        """``(agent_qpos [T, 63], reference_qpos [T, 63])`` recorded since :meth:`start_recording`."""
        return self._env.stop_recording()
