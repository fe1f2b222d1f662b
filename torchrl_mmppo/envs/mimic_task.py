"""The motion-imitation task, written once in batched torch over a physics backend.

:class:`MimicTask` makes ``num_envs`` CMU humanoids (dm_control's ``CMUHumanoidPositionControlledV2020``,
:mod:`torchrl_mmppo.envs.walker`) track clips of a :class:`~torchrl_mmppo.envs.motions.MotionLibrary`:
reference lookup, observation terms, dm_control's comic reward, termination, truncation, resets,
the fixed-base mode, reference-free episodes, AMP features and diagnostics. It reads the physics
only through the :class:`~torchrl_mmppo.envs.physics.base.PhysicsBackend` attributes, so the same code
runs on the ``"mujoco"`` backend (CPU, float64) and on a GPU backend, in the backend's dtype and on
its device; the motion library is held as tensors of that dtype on that device. It has no TorchRL
dependency; :class:`~torchrl_mmppo.envs.HumanoidMimicEnv` is the TorchRL environment around it.

Simulation. Physics timestep 0.005 s, control timestep 0.03 s (the clips' frame interval), so one env
step is 6 physics steps with the control held (the backend's :meth:`~PhysicsBackend.step`). With the
same start state and actions the ``"mujoco"`` backend is bit-identical to dm_control's
``MultiClipMocapTracking`` (``tests/envs/test_comic_reward.py``).

Episodes follow dm_control's ``MultiClipMocapTracking``: reference state initialisation at a random
(clip, frame) (or a chosen one) among the frames that leave ``ref_steps + min_steps`` frames to the
clip's end, drawn with probabilities proportional to :attr:`MimicTask.start_weights` (uniform by
default; a failure curriculum sets them); position, orientation, joints and their velocities come
from the clip, and the actuators' filter state is set to the action that holds the reference pose
(dm_control leaves it at zero). After each step the frame advances by one; termination when
dm_control's tracking error (``0.5 * mean |body position error| + 0.5 * mean |joint error|``) exceeds
``termination_error_threshold`` (settable between steps) or the simulation failed; truncation when the
last frame with ``ref_steps`` future frames is reached. Actions are in actuator order (alphabetical
joint names, dm_control's convention), in [-1, 1]: values outside are clipped (as MuJoCo's
``ctrlrange`` would); non-finite values raise ``ValueError`` naming the offending env indices (on
the CPU in that step; on a device at the next :meth:`MimicTask.read_flags`, see below).

Host synchronisation (``MimicTask.sync_free``, True on every device but the CPU). On a GPU a step
and an automatic partial reset read nothing back to the host, so the CPU can queue the next steps
while the GPU works: non-finite actions are flagged on the device (those envs keep their previous
action and terminate) and :meth:`MimicTask.read_flags`, called once per training iteration, raises
the ``ValueError`` naming them; a partial reset draws a start for every env and applies it where the
mask is True (``torch.where``, the backend's ``reset_masked``) instead of picking the reset envs'
ids. On the CPU, where a synchronisation costs nothing, the host path is kept (the error raised in
the step itself, resets by ids), so CPU results are unchanged.

Stage-1 mode (``fixed_base=True``). The root is driven kinematically along the reference, raised by
``fixed_base_lift`` metres so the feet never reach the floor: before every physics substep the root
pose is set to the reference interpolated at that substep (linear position, normalised-lerp
orientation) and the root velocity to zero, so the limbs swing from a root that moves like the
reference but feels no inertial or contact forces. Only joint-level tracking remains to be learned.
Reference positions used for rewards, errors and reference observations are raised by the same lift.
State substitution: the base-state terms (``root_height``, ``gravity``, ``root_lin_vel``,
``root_ang_vel``) of the observation, privileged and AMP features are the reference's values at the
current frame.

Assisted floating base (``root_assist_scale > 0``, full physics only): before every physics substep a
PD wrench on the root toward the reference root pose interpolated at that substep (as above, without
the lift), scaled by ``root_assist_scale`` (settable between steps; 0, the default, is the plain
floating base bit for bit); see :mod:`torchrl_mmppo.envs.root_assist`.

Reference-free episodes. A fraction ``no_ref_fraction`` of episodes (drawn at reset) has
``ref_mask=False``: their ``("ref_observation", *)`` terms are zero. They still track a clip for the
reward, the diagnostics and the termination.

Keys (see ``docs/contract.md``). ``H`` = ``history``, ``K`` = ``ref_steps``; with ``history=1`` the
observation terms are ``[N, d]``, otherwise ``[N, H, d]`` (oldest first). All float32.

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

import math
import numbers
from collections.abc import Sequence

import numpy as np
import torch

from torchrl_mmppo.envs.mimic_episodes import TaskEpisodes
from torchrl_mmppo.envs.mimic_features import TaskFeatures
from torchrl_mmppo.envs.mimic_terms import (
    BASE_TERMS,
    CONTROL_TIMESTEP,
    DIAGNOSTICS,
    EXTRA_PRIVILEGED_TERMS,
    OBSERVATION_KINDS,
    OBSERVATION_TERMS,
    REFERENCE_KINDS,
    REFERENCE_TERMS,
    RewardWeights,
    _ReferenceTable,
)
from torchrl_mmppo.envs.physics import PhysicsBackend, make_physics
from torchrl_mmppo.envs.root_assist import TaskRootAssist
from torchrl_mmppo.envs.walker import PHYSICS_TIMESTEP, WalkerModel, build_walker_model

__all__ = [
    "RewardWeights", "MimicTask", "OBSERVATION_TERMS", "REFERENCE_TERMS", "EXTRA_PRIVILEGED_TERMS",
    "OBSERVATION_KINDS", "REFERENCE_KINDS", "BASE_TERMS", "DIAGNOSTICS", "CONTROL_TIMESTEP",
]


def _positive_int(name: str, value) -> int:
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or int(value) < 1:
        raise ValueError(f"{name} must be a positive integer, got {value!r}")
    return int(value)


class MimicTask(TaskEpisodes, TaskFeatures, TaskRootAssist):
    """``num_envs`` CMU humanoids tracking mocap clips on a physics backend; torch tensors in and out.

    Its episode starts live in :class:`~torchrl_mmppo.envs.mimic_episodes.TaskEpisodes`, its features
    and observation terms in :class:`~torchrl_mmppo.envs.mimic_features.TaskFeatures`, the term tables
    in :mod:`torchrl_mmppo.envs.mimic_terms`.

    ``reset`` and ``step`` return an observation dict keyed like the TensorDict of the TorchRL env
    (tuples for the groups: ``("observation", "joint_pos")``, ...), tensors on :attr:`device` with batch
    dim ``num_envs``; the module docstring lists every key and the episode rules.

    Args:
        num_envs: number of humanoids ``N`` (a positive integer).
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
        backend: physics backend name (:data:`torchrl_mmppo.envs.physics.BACKENDS`).
        device: device of the backend and of every tensor of the task.
        nthread: threads of a CPU backend's thread pool.
        physics_profile: the solver options the backend steps with (:mod:`torchrl_mmppo.envs.physics.profiles`:
            ``"dm_control"``, the default, ``"fast"``, ``"fast_noself"``).
        physics_kwargs: further arguments of the backend (e.g. ``{"nconmax": 128}`` for ``"warp"``).
        seed: seed of the task's :class:`torch.Generator` (start states, reference masks).
        root_assist_gains: ``(kp, kd, kp_rot, kd_rot)`` of the floating base's root assist (``None``: the
            :mod:`~torchrl_mmppo.envs.root_assist` defaults); ``root_assist_scale``: its scale in [0, 1] (0: off).

    Attributes (read them; the task owns them):
        clip, frame: ``[N]`` int64, each env's clip index and current frame in it.
        ref_mask: ``[N]`` bool, whether the episode carries a reference.
        prev_action: ``[N, 56]`` the last (clipped) action.
        physics: the :class:`~torchrl_mmppo.envs.physics.base.PhysicsBackend`.
        reference: the clips as tensors: ``reference.fields[name]`` ``[total_frames, dim]``, clip ``c``
            at rows ``reference.start[c] : reference.start[c] + reference.length[c]``.
        generator: the :class:`torch.Generator` every random draw uses.
        walker: the :class:`~torchrl_mmppo.envs.walker.WalkerModel` (index tables).
        motion_library: the :class:`~torchrl_mmppo.envs.motions.MotionLibrary`.
        sync_free: whether :meth:`step` and random partial resets avoid host synchronisations (module
            docstring); default ``device.type != "cpu"``, settable (tests set it on the CPU).

    Example:
        >>> import torch
        >>> task = MimicTask(num_envs=2, seed=0)
        >>> obs = task.reset()
        >>> obs["observation", "joint_pos"].shape, obs["ref_observation", "joints"].shape
        (torch.Size([2, 56]), torch.Size([2, 280]))
        >>> obs, reward, terminated, truncated, info = task.step(task.reference_action())
        >>> reward.shape, terminated.dtype
        (torch.Size([2]), torch.bool)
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
        backend: str = "mujoco",
        device="cpu",
        nthread: int = 2,
        physics_profile: str = "dm_control",
        physics_kwargs: dict | None = None,
        seed: int | None = None,
        root_assist_gains: Sequence[float] | None = None,
        root_assist_scale: float = 0.0,
    ):
        self.num_envs = _positive_int("num_envs", num_envs)
        self.ref_steps = _positive_int("ref_steps", ref_steps)
        self.history = _positive_int("history", history)
        self.min_steps = _positive_int("min_steps", min_steps)
        if not 0.0 <= no_ref_fraction <= 1.0:
            raise ValueError(f"no_ref_fraction must be in [0, 1], got {no_ref_fraction}")
        self.fixed_base, self.fixed_base_lift = bool(fixed_base), float(fixed_base_lift)
        self.no_ref_fraction = float(no_ref_fraction)
        self.termination_error_threshold = termination_error_threshold
        self.reward_weights = reward_weights if reward_weights is not None else RewardWeights()
        self.n_substeps = int(round(self.control_dt / self.physics_dt))

        self.walker: WalkerModel = build_walker_model(self.physics_dt)
        self.physics: PhysicsBackend = make_physics(
            backend, self.walker, self.num_envs, device=_device(device), n_substeps=self.n_substeps,
            nthread=_positive_int("nthread", nthread), physics_profile=physics_profile, **(physics_kwargs or {}),
        )
        self.device, self.dtype = self.physics.device, self.physics.dtype
        if motion_library is None:
            from torchrl_mmppo.envs.motions import MotionLibrary

            motion_library = MotionLibrary(clips=clips)
        self.motion_library = motion_library
        self.reference = _ReferenceTable(motion_library, self.dtype, self.device)
        self._num_starts = (self.reference.length - self.ref_steps - self.min_steps).clamp_min(0)
        if int(self._num_starts.sum()) == 0:
            raise ValueError(
                f"no clip is long enough for ref_steps={ref_steps} + min_steps={min_steps} frames: "
                f"lengths {dict(zip(self.reference.clip_ids, self.reference.length.tolist()))}"
            )
        self._start_cdf = torch.cumsum(self._num_starts, 0)
        self._start_weights = torch.ones(int(self._start_cdf[-1]), dtype=torch.float64, device=self.device)

        self._index_tables()
        self._init_root_assist(root_assist_gains, root_assist_scale)
        n, d = self.num_envs, self.device
        self.clip = torch.zeros(n, dtype=torch.long, device=d)
        self.frame = torch.zeros(n, dtype=torch.long, device=d)
        self.ref_mask = torch.ones(n, dtype=torch.bool, device=d)
        self.prev_action = torch.zeros(n, self.walker.num_actuators, dtype=self.dtype, device=d)
        self._last_action = torch.zeros_like(self.prev_action)
        self._ctrl = torch.zeros_like(self.physics.ctrl)
        self._history = {t: torch.zeros(n, self.history, k, device=d) for t, k in OBSERVATION_TERMS.items()}
        self._ref_offset = torch.tensor([0.0, 0.0, self.fixed_base_lift if self.fixed_base else 0.0],
                                        dtype=self.dtype, device=d)
        self._recording: tuple[int, list, list] | None = None
        self._last_obs: dict | None = None
        self._started = False
        self.sync_free = self.device.type != "cpu"
        self._nonfinite_actions = torch.zeros(n, dtype=torch.bool, device=d)  # flagged where sync_free
        self.generator = torch.Generator(device=d)
        self.seed(seed)

    def _index_tables(self) -> None:
        w, d = self.walker, self.device

        def long(x):
            return torch.as_tensor(np.asarray(x), dtype=torch.long, device=d)

        def index(x):
            """A slice where the indices are a contiguous run (a view, no gather), else a LongTensor."""
            x = np.asarray(x)
            if len(x) and np.array_equal(x, np.arange(x[0], x[0] + len(x))):
                return slice(int(x[0]), int(x[0]) + len(x))
            return long(x)

        self._root_qpos, self._root_qvel = index(w.root_qposadr), index(w.root_dofadr)
        self._joint_qpos, self._joint_qvel = index(w.joint_qposadr), index(w.joint_dofadr)
        self._actuator_ids = index(w.actuator_ids)
        self._actuated_act = index(w.model.actuator_actadr[w.actuator_ids])  # filter state per actuator
        self._actuator_to_mocap = long(w.actuator_to_mocap)
        self._appendage_ids, self._end_effector_ids = long(w.appendage_body_ids), long(w.end_effector_body_ids)
        self._tracking_ids = index(w.tracking_body_ids)
        self._root_body = w.root_body_id
        self._frame_body = int(w.model.body_parentid[w.root_body_id])  # holds the free joint (dm_control's CoM)
        lo = w.joint_range[w.actuator_to_mocap, 0]
        hi = w.joint_range[w.actuator_to_mocap, 1]
        self._action_mid = torch.as_tensor(hi + lo, dtype=self.dtype, device=d)
        self._action_span = torch.as_tensor(hi - lo, dtype=self.dtype, device=d)
        self._qpos0 = torch.as_tensor(np.array(w.model.qpos0), dtype=self.dtype, device=d)

    # ------------------------------------------------------------------ public API
    @property
    def clip_ids(self) -> tuple[str, ...]:
        return self.reference.clip_ids

    @property
    def num_start_frames(self) -> torch.Tensor:
        """``[num_clips]`` int64: clip ``c``'s valid start frames are ``0 .. num_start_frames[c] - 1``.

        A start leaves ``ref_steps + min_steps`` frames to the clip's end (``min_steps`` steps before
        truncation); a clip shorter than that has none.
        """
        return self._num_starts.clone()

    @property
    def start_offsets(self) -> torch.Tensor:
        """``[num_clips]`` int64: where clip ``c``'s starts begin in :attr:`start_weights` (start ``(c, t)`` is entry ``start_offsets[c] + t``)."""
        return self._start_cdf - self._num_starts

    @property
    def start_weights(self) -> torch.Tensor:
        """Sampling weights of the random starts, float64 ``[sum(num_start_frames)]`` (a copy; default all ones).

        Entry ``start_offsets[c] + t`` weighs start frame ``t`` of clip ``c``; random resets draw a start
        with probability proportional to its weight, from :attr:`generator`. Set it to any finite,
        non-negative tensor of that size with a positive sum (e.g. a failure curriculum's counts).
        """
        return self._start_weights.clone()

    @start_weights.setter
    def start_weights(self, weights) -> None:
        w = torch.as_tensor(weights)
        expected = int(self._start_cdf[-1])
        if w.shape != (expected,):
            raise ValueError(
                f"start_weights must have shape ({expected},): one weight per valid (clip, start frame), "
                f"clip c's at start_offsets[c] + frame; got shape {tuple(w.shape)}"
            )
        if w.dtype == torch.bool or w.is_complex():
            raise ValueError(f"start_weights must be real numbers, got dtype {w.dtype}")
        w = w.to(device=self.device, dtype=torch.float64)
        if not bool(torch.isfinite(w).all()):
            raise ValueError(f"start_weights must be finite; non-finite at {torch.nonzero(~torch.isfinite(w)).flatten().tolist()[:10]}")
        if bool((w < 0).any()):
            raise ValueError(f"start_weights must be >= 0; negative at {torch.nonzero(w < 0).flatten().tolist()[:10]}")
        if not float(w.sum()) > 0:
            raise ValueError("start_weights are all zero: at least one start needs a positive weight")
        self._start_weights = w.clone()

    @property
    def termination_error_threshold(self) -> float:
        """Tracking error beyond which an episode terminates (dm_control: 0.3); settable between steps."""
        return self._termination_error_threshold

    @termination_error_threshold.setter
    def termination_error_threshold(self, value: float) -> None:
        if isinstance(value, bool) or not isinstance(value, numbers.Real) or not math.isfinite(value) or not value > 0:
            raise ValueError(f"termination_error_threshold must be a positive finite number, got {value!r}")
        self._termination_error_threshold = float(value)

    def seed(self, seed: int | None) -> None:
        """Reseed :attr:`generator` (start states and reference masks; the physics is deterministic). ``None``: a random seed."""
        if seed is None:
            self.generator.seed()
        else:
            self.generator.manual_seed(int(seed))

    def reset(self, mask=None, *, clip_index=None, frame_index=None, ref_mask=None) -> dict:
        """Start new episodes where ``mask`` is True (all envs if ``None``); return every env's observation.

        By default each new episode starts at a random valid (clip, frame) (weighted by
        :attr:`start_weights`) and draws its reference coin (module docstring). ``clip_index`` /
        ``frame_index`` / ``ref_mask`` choose them instead, one entry per reset env (in env order; a
        scalar applies to all of them). The first reset always resets every env: envs outside ``mask``
        then start at random.

        Args:
            mask: ``[N]`` bool (tensor or array), the envs to reset.
            clip_index: clip indices (into :attr:`clip_ids`); ``None`` draws (clip, frame) at random.
            frame_index: start frames in those clips, each in ``[0, length - ref_steps - min_steps)``
                (so that ``min_steps`` steps remain before truncation); default 0, the clip's first frame.
                Needs ``clip_index``.
            ref_mask: whether each new episode carries a reference; ``None`` draws it
                (``no_ref_fraction``). With ``clip_index`` and ``ref_mask`` given nothing is drawn.

        Raises:
            ValueError: a wrong mask shape, a wrong number of entries, a clip index out of range, a
                frame past the clip's last valid start (the message names the valid range), or
                ``frame_index`` without ``clip_index``.

        Example:
            >>> task = MimicTask(num_envs=3, seed=0)
            >>> _ = task.reset()
            >>> _ = task.reset(torch.tensor([True, False, True]), clip_index=[4, 7], frame_index=[0, 12])
            >>> task.clip[[0, 2]].tolist(), task.frame[[0, 2]].tolist()
            ([4, 7], [0, 12])
        """
        everyone = torch.arange(self.num_envs, device=self.device)
        ids = everyone
        if mask is not None:
            mask = torch.as_tensor(mask, device=self.device).reshape(-1)
            if mask.shape != (self.num_envs,):
                raise ValueError(f"reset mask must have {self.num_envs} entries, got shape {tuple(mask.shape)}")
            if self.sync_free and self._started and clip_index is None and frame_index is None and ref_mask is None:
                return self._reset_masked(mask.bool())
            ids = torch.nonzero(mask.bool()).flatten()
        clip, frame, coin = self._check_starts(len(ids), clip_index, frame_index, ref_mask)
        if self._started and len(ids) == 0:  # nothing to start: every env's observation is the last one
            return {key: value.clone() for key, value in self._last_obs.items()}
        if not self._started:
            if clip is None and coin is None:
                ids = everyone
            elif len(ids) < self.num_envs:
                keep = torch.ones(self.num_envs, dtype=torch.bool, device=self.device)
                keep[ids] = False
                self._start_episodes(torch.nonzero(keep).flatten())
        if len(ids):
            self._start_episodes(ids, clip, frame, coin)
        reset_ids = ids if self._started else everyone
        self._started = True
        obs, _ = self._observe(reset_ids=reset_ids)
        return obs

    def step(self, actions: torch.Tensor):
        """Advance every env by one control step.

        Args:
            actions: ``[N, 56]`` in actuator order; clipped to [-1, 1]; non-finite rows raise ``ValueError``
                (with :attr:`sync_free`: they are flagged, those envs keep their previous action and
                terminate, and :meth:`read_flags` raises).

        Returns:
            ``(obs, reward [N], terminated [N] bool, truncated [N] bool, info)``, the reward in the
            backend's dtype; ``info`` holds the weighted reward terms (``"reward_terms"``) of this step.
        """
        if not self._started:
            raise RuntimeError("call reset() before step()")
        a = torch.as_tensor(actions, device=self.device)
        if a.shape != self.prev_action.shape:
            raise ValueError(
                f"actions must have shape {tuple(self.prev_action.shape)} (num_envs, 56), got {tuple(a.shape)}"
            )
        if not a.is_floating_point():
            raise ValueError(f"actions must be floating point, got dtype {a.dtype}")
        a = a.to(self.dtype)
        bad = ~torch.isfinite(a).all(1)
        if not self.sync_free:
            if bool(bad.any()):
                raise ValueError(f"non-finite actions for env indices {torch.nonzero(bad).flatten().tolist()}")
        else:  # flagged on the device, raised by read_flags(); those envs hold their last action and terminate
            self._nonfinite_actions |= bad
            a = torch.where(bad[:, None], self.prev_action, a)
        a = a.clamp(-1.0, 1.0)
        self._ctrl[:, self._actuator_ids] = a
        assist = {} if self._assist_now is None else {"root_assist": self._assist_now}  # scale 0: the plain step
        failed = self.physics.step(self._ctrl, self._root_targets() if self.fixed_base or assist else None, **assist)
        self.frame = torch.minimum(self.frame + 1, self._last_frame(self.clip))
        self._last_action, self.prev_action = self.prev_action, a
        obs, ev = self._observe()
        reward, terms = self._reward(ev)
        terminated = (ev["tracking_error"] > self.termination_error_threshold) | failed.to(self.device)
        if self.sync_free:
            terminated = terminated | bad
        truncated = (self.frame >= self._last_frame(self.clip)) & ~terminated
        return obs, reward, terminated, truncated, {"reward_terms": terms}

    def evaluate(self) -> dict:
        """Reward terms, tracking error and diagnostics of the current state against the current frame.

        The walker features in it are views of the physics state where they can be: copy what you keep
        past the next step.
        """
        ev = self._evaluate()
        ev["reward"], ev["reward_terms"] = self._reward(ev)
        return ev

    def read_flags(self) -> dict[str, float]:
        """Read what the device flagged since the last call (one host synchronisation: once per iteration).

        Returns ``{"physics/buffer_overflows": n}``, the world-steps since the last call that failed on a
        buffer overflow, for a backend that counts them (``"warp"``: ``new_overflows``), else ``{}``.

        Raises:
            ValueError: non-finite actions reached :meth:`step` since the last call (only with
                :attr:`sync_free`; on the CPU the step raises at once), naming the env indices.
            ContactPoolOverflow: the contact pool shared by all worlds (``"warp"``) overflowed since the
                last call: every env of that step was terminated; the message names the argument to raise.
        """
        count = getattr(self.physics, "overflow_count", None)
        parts = [self._nonfinite_actions.long()] + ([] if count is None else [count.reshape(-1).long()])
        values = torch.cat(parts).tolist()  # the one read from the device
        bad = [i for i, flag in enumerate(values[:self.num_envs]) if flag]
        self._nonfinite_actions.zero_()
        if bad:
            raise ValueError(f"non-finite actions for env indices {bad} (flagged on the device since the last "
                             "read_flags(); those envs were terminated)")
        if count is None:
            return {}
        return {"physics/buffer_overflows": float(self.physics.new_overflows(values[self.num_envs:]))}

    def set_state(self, qpos: torch.Tensor, qvel: torch.Tensor, act: torch.Tensor | None = None) -> None:
        """Overwrite every env's physics state and recompute its kinematics (the solver's warm start is cleared).

        ``qpos`` [N, nq], ``qvel`` [N, nv] and ``act`` [N, na] are whole MuJoCo vectors of the walker model
        (as ``MjData.qpos`` / ``qvel`` / ``act``); the episode bookkeeping (clip, frame) is unchanged.
        """
        p = self.physics
        as_state = lambda x: torch.as_tensor(x, device=self.device).to(self.dtype)  # noqa: E731
        p.reset_envs(torch.arange(self.num_envs, device=self.device), as_state(qpos), as_state(qvel),
                     p.act.clone() if act is None else as_state(act), p.ctrl.clone())

    def reference_action(self, steps_ahead: int = 1) -> torch.Tensor:
        """``[N, 56]`` actions (in [-1, 1]) whose position targets are each env's reference pose ``steps_ahead`` frames on.

        With ``steps_ahead=1`` (the frame the next step moves to) this is the action that tracks the
        reference open-loop, up to the actuators' lag (dm_control's ``cmu_pose_to_actuation``).
        Frames past the clip's end repeat its last frame.
        """
        if isinstance(steps_ahead, bool) or not isinstance(steps_ahead, numbers.Integral) or steps_ahead < 0:
            raise ValueError(f"steps_ahead must be a non-negative integer, got {steps_ahead!r}")
        ref = self.reference
        g = ref.start[self.clip] + torch.minimum(self.frame + int(steps_ahead), ref.length[self.clip] - 1)
        return self._pose_to_action(ref.fields["joints"][g])

    def reference_qpos(self, env_index: int) -> torch.Tensor:
        """The reference pose of one env at its current frame, as a qpos of the walker ([nq], raised in fixed-base mode)."""
        g = self.reference.start[self.clip[env_index]] + self.frame[env_index]
        return self._pose_qpos(g.reshape(1))[0]

    def start_recording(self, env_index: int = 0) -> None:
        """Record env ``env_index``'s qpos and its reference qpos after every reset/step (for rendering)."""
        if not 0 <= env_index < self.num_envs:
            raise IndexError(f"env_index {env_index} out of range for {self.num_envs} envs")
        self._recording = (int(env_index), [], [])
        self._record()

    def stop_recording(self) -> tuple[np.ndarray, np.ndarray]:
        """Stop recording; return ``(agent_qpos [T, nq], reference_qpos [T, nq])`` as float64 numpy arrays."""
        if self._recording is None:
            raise RuntimeError("start_recording() was not called")
        _, agent, ref = self._recording
        self._recording = None
        return np.asarray(agent), np.asarray(ref)

    def state_dict(self) -> dict:
        """Everything the next steps depend on, copied: physics state (incl. the solver's warm start),
        clip and frame, ``ref_mask``, previous actions, history buffers, the last observation (a
        partial reset reuses the other envs' rows), start weights, threshold, root assist scale and the generator's state. :meth:`load_state_dict` of it makes the following steps bit-identical.
        """
        return {
            "num_envs": self.num_envs,
            "started": self._started,
            "physics": self.physics.state_dict(),
            "clip": self.clip.clone(),
            "frame": self.frame.clone(),
            "ref_mask": self.ref_mask.clone(),
            "prev_action": self.prev_action.clone(),
            "last_action": self._last_action.clone(),
            "ctrl": self._ctrl.clone(),
            "history": {t: b.clone() for t, b in self._history.items()},
            "last_observation": None if self._last_obs is None else {k: v.clone() for k, v in self._last_obs.items()},
            "start_weights": self._start_weights.clone(),
            "termination_error_threshold": self.termination_error_threshold,
            "root_assist_scale": self.root_assist_scale,
            "generator": self.generator.get_state(),
        }

    def load_state_dict(self, state: dict) -> None:
        """Restore a :meth:`state_dict` of a task with the same ``num_envs``, ``history`` and clips."""
        missing = sorted(set(self.state_dict_keys()) - set(state))
        if missing:
            raise KeyError(f"task state lacks {missing}")
        if state["num_envs"] != self.num_envs:
            raise ValueError(f"task state is for {state['num_envs']} envs, this task has {self.num_envs}")
        for term, buf in self._history.items():
            if tuple(state["history"][term].shape) != tuple(buf.shape):
                raise ValueError(f"history buffer {term!r} has shape {tuple(state['history'][term].shape)}, "
                                 f"expected {tuple(buf.shape)} (history={self.history})")
        self.start_weights = state["start_weights"]
        self.termination_error_threshold = state["termination_error_threshold"]
        self.root_assist_scale = state.get("root_assist_scale", 0.0)  # a state from before the assist: off
        self.physics.load_state_dict(state["physics"])
        d = self.device
        self.clip = state["clip"].to(d).clone()
        self.frame = state["frame"].to(d).clone()
        self.ref_mask = state["ref_mask"].to(d).clone()
        self.prev_action = state["prev_action"].to(d, self.dtype).clone()
        self._last_action = state["last_action"].to(d, self.dtype).clone()
        self._ctrl = state["ctrl"].to(d, self.dtype).clone()
        self._history = {t: state["history"][t].to(d).clone() for t in self._history}
        last = state["last_observation"]
        self._last_obs = None if last is None else {k: v.to(d).clone() for k, v in last.items()}
        self.generator.set_state(state["generator"])
        self._started = bool(state["started"])

    @staticmethod
    def state_dict_keys() -> tuple[str, ...]:
        return ("num_envs", "started", "physics", "clip", "frame", "ref_mask", "prev_action", "last_action", "ctrl",
                "history", "last_observation", "start_weights", "termination_error_threshold", "generator")

    def close(self) -> None:
        self.physics.close()


def _device(device) -> torch.device:
    try:
        return torch.device("cpu" if device is None else device)
    except (RuntimeError, TypeError) as err:
        raise ValueError(f"unknown device {device!r}: expected 'cpu', 'cuda' or 'cuda:<index>'") from err
