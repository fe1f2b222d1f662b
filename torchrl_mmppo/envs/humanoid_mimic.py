"""The TorchRL environment of batched CMU humanoid motion imitation.

Three layers, each in a file named after it: the physics backend (:mod:`torchrl_mmppo.envs.physics`:
the engine's state as torch tensors, one control step), the task (:mod:`torchrl_mmppo.envs.mimic_task`:
observations, reward, termination and resets in batched torch, written once for every backend) and
this TorchRL wrapper, :class:`HumanoidMimicEnv`, a :class:`torchrl.envs.GymLikeEnv` with
``batch_size=[num_envs]`` around a :class:`~torchrl_mmppo.envs.mimic_task.MimicTask`. The keys, the
episode rules, the fixed-base mode and the reward are described in :mod:`torchrl_mmppo.envs.mimic_task`.

Why ``GymLikeEnv``: it carries the task's tensors as they are (the action reaches the task as a
tensor on the env's device, ``_convert_actions_to_numpy = False``, and the observation dict is wrapped
without copies), and keeps TorchRL's reset-kwarg plumbing, which :meth:`HumanoidMimicEnv.reset`'s
chosen starts use. Its frame-skip loop's ``done.any()`` (a device sync every step) is skipped where
there is nothing to skip (``frame_skip=1``, :meth:`HumanoidMimicEnv.read_done`), so on a device the
env's step and its automatic partial resets read nothing back to the host (``MimicTask.sync_free``).
"""
from __future__ import annotations

import inspect
from collections.abc import Sequence

import numpy as np
import torch
from tensordict import TensorDict
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import GymLikeEnv

from torchrl_mmppo.envs.mimic_task import (
    BASE_TERMS,
    DIAGNOSTICS,
    EXTRA_PRIVILEGED_TERMS,
    OBSERVATION_KINDS,
    OBSERVATION_TERMS,
    REFERENCE_KINDS,
    REFERENCE_TERMS,
    MimicTask,
    RewardWeights,
)

__all__ = [
    "RewardWeights", "MimicTask", "HumanoidMimicEnv", "OBSERVATION_TERMS", "REFERENCE_TERMS",
    "OBSERVATION_KINDS", "REFERENCE_KINDS", "BASE_TERMS",
]


class HumanoidMimicEnv(GymLikeEnv):
    """TorchRL environment of ``num_envs`` CMU humanoids imitating motion capture (batch size ``[num_envs]``).

    A :class:`~torchrl.envs.GymLikeEnv` around :class:`~torchrl_mmppo.envs.mimic_task.MimicTask` (all
    arguments are the task's, see there for keys, episodes, the fixed-base mode and the reward). The
    task runs on ``backend`` (``"mujoco"``: ``mujoco.batch`` on the CPU in float64) on ``device``, and
    the output TensorDicts live there. Partial resets follow TorchRL's ``"_reset"`` mask: only the
    masked envs start new episodes.

    Chosen starts. ``env.reset(td=None, *, clip_index=None, frame_index=None, ref_mask=None)``: the
    keyword arguments go to :meth:`MimicTask.reset` (like :class:`~torchrl.envs.GymLikeEnv`'s other
    reset arguments, which reach the native ``reset``) and start the reset envs at the given clip
    indices (into ``env.task.clip_ids``) and frames (default 0, the clip's first frame), with the given
    reference flags (default: drawn); one entry per reset env, i.e. per True entry of ``"_reset"``
    (all envs without a mask), or a scalar for all. A frame must leave ``min_steps`` steps before
    truncation (``env.task.num_start_frames``); bad values raise ``ValueError`` naming the valid range.
    Keyword arguments pass through a :class:`~torchrl.envs.TransformedEnv` unchanged, and they never
    reach the TensorDict, so the automatic resets of ``step_and_maybe_reset`` / collectors stay random
    (weighted by ``env.start_weights``).

    Args:
        num_envs: number of humanoids (a positive integer).
        clips: clip ids of the motion library (``None``: the 36 WALK_TINY clips).
        ref_steps: future reference frames ``K`` (default 5).
        history: observation history ``H`` (default 1: terms are ``[N, d]``).
        fixed_base: stage-1 mode (root driven along the raised reference, base terms substituted).
        no_ref_fraction: fraction of episodes without reference (``ref_mask`` False).
        termination_error_threshold: dm_control's tracking-error threshold (0.3); settable later.
        reward_weights: :class:`RewardWeights`.
        seed: seed of the task's generator (``env.set_seed`` reseeds).
        backend: physics backend (``"mujoco"``; ``"warp"`` with the ``gpu`` extra).
        device: where the physics, the task and the output TensorDicts live (``"cpu"`` for ``"mujoco"``).
        physics_profile: the solver options both backends step with (:mod:`torchrl_mmppo.envs.physics.profiles`):
            ``"dm_control"`` (default, dm_control's), ``"fast"`` (mjlab's tracking settings), ``"fast_noself"``
            (``"fast"`` without self-collision).
        **task_kwargs: further :class:`MimicTask` arguments (``motion_library``, ``fixed_base_lift``,
            ``min_steps``, ``nthread``, ``root_assist_gains``, ``root_assist_scale``).

    Also: ``env.mirror`` (the CMU left/right :class:`~torchrl_mmppo.envs.mirror.MirrorOperator` for
    this term layout), ``env.motion_library``, ``env.control_dt`` (0.03 s), ``env.reference_action()``,
    ``env.start_weights`` and ``env.termination_error_threshold`` (failure curricula; through a
    :class:`~torchrl.envs.TransformedEnv` set them with ``set_start_weights`` /
    ``set_termination_error_threshold``, since assigning on the wrapper does not reach the env),
    ``env.root_assist_scale`` (the assisted floating base, :mod:`torchrl_mmppo.envs.root_assist`; through a
    wrapper ``set_root_assist_scale``), ``env.state_dict()`` / ``env.load_state_dict()`` (exact collection state), and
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
        >>> env.reference_action().shape
        torch.Size([2, 56])
    """

    libname = "torchrl_mmppo"
    _convert_actions_to_numpy = False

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
        backend: str = "mujoco",
        device="cpu",
        physics_profile: str = "dm_control",
        **task_kwargs,
    ):
        unknown = set(task_kwargs) - set(inspect.signature(MimicTask).parameters)
        if unknown:
            raise TypeError(f"HumanoidMimicEnv got unknown arguments {sorted(unknown)}")
        task = MimicTask(
            num_envs=num_envs, clips=clips, ref_steps=ref_steps, history=history, fixed_base=fixed_base,
            no_ref_fraction=no_ref_fraction, termination_error_threshold=termination_error_threshold,
            reward_weights=reward_weights, seed=seed, backend=backend, device=device,
            physics_profile=physics_profile, **task_kwargs,
        )
        # convert_actions_to_numpy=False: _EnvWrapper's own default (True) would override the class
        # attribute, sending every action through numpy (a GPU -> host -> GPU round trip per step)
        super().__init__(device=task.device, batch_size=torch.Size([task.num_envs]), task=task,
                         convert_actions_to_numpy=False)
        self._mirror = None

    # ---- _EnvWrapper / GymLikeEnv hooks
    def _check_kwargs(self, kwargs: dict):
        if not isinstance(kwargs.get("task"), MimicTask):
            raise TypeError("HumanoidMimicEnv wraps a MimicTask")

    def _build_env(self, task: MimicTask) -> MimicTask:
        return task

    def _init_env(self):
        return None

    def _make_specs(self, env: MimicTask) -> None:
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
        """The task's ``(group, term)``-keyed tensors as nested dicts (no copies)."""
        out = {}
        for key, value in obs.items():
            if isinstance(key, tuple):
                out.setdefault(key[0], {})[key[1]] = value
            else:
                out[key] = value
        return out

    def read_done(self, terminated=None, truncated=None, done=None):
        """GymLikeEnv's done reader without its ``done.any()`` when ``frame_skip=1`` (then it breaks nothing).

        With one frame per step the "break the frame-skip loop" flag is never used, and computing it
        is a host synchronisation on a GPU; the flags themselves are the same tensors.
        """
        if self.wrapper_frame_skip != 1:
            return super().read_done(terminated=terminated, truncated=truncated, done=done)
        if done is None:
            done = terminated if truncated is None else truncated | terminated
        return terminated, truncated, done, False

    def _output_transform(self, step_outputs_tuple):
        obs, reward, terminated, truncated, info = step_outputs_tuple
        return self._nest(obs), reward.float()[:, None], terminated[:, None], truncated[:, None], None, info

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
            mask = tensordict.get("_reset").reshape(self.batch_size)
        obs, _ = self._reset_output_transform(
            self._env.reset(mask, clip_index=clip_index, frame_index=frame_index, ref_mask=ref_mask)
        )
        return TensorDict(obs, batch_size=self.batch_size, device=self.device)

    def _set_seed(self, seed: int | None):
        self._env.seed(seed)

    # ---- conveniences
    @property
    def task(self) -> MimicTask:
        """The :class:`~torchrl_mmppo.envs.mimic_task.MimicTask` this env wraps."""
        return self._env

    @property
    def core(self) -> MimicTask:
        """Same as :attr:`task` (the name the trainer's transforms use)."""
        return self._env

    @property
    def physics(self):
        """The task's :class:`~torchrl_mmppo.envs.physics.base.PhysicsBackend`."""
        return self._env.physics

    @property
    def motion_library(self):
        return self._env.motion_library

    @property
    def control_dt(self) -> float:
        return self._env.control_dt

    @property
    def mirror(self):
        """The CMU humanoid's left/right :class:`~torchrl_mmppo.envs.mirror.MirrorOperator` (:meth:`MimicTask.mirror_operator`)."""
        if self._mirror is None:
            self._mirror = self._env.mirror_operator()
        return self._mirror

    def read_flags(self) -> dict[str, float]:
        """What the device flagged since the last call (:meth:`MimicTask.read_flags`): call it once per iteration.

        Returns the physics buffer overflows of a ``"warp"`` env as a metric; raises ``ValueError``
        naming the envs that got non-finite actions on a device, and ``ContactPoolOverflow`` where the
        ``"warp"`` contact pool overflowed (naming ``nconmax``).
        """
        return self._env.read_flags()

    def reference_action(self, steps_ahead: int = 1) -> torch.Tensor:
        """``[N, 56]`` float32 actions holding each env's reference pose ``steps_ahead`` frames on (:meth:`MimicTask.reference_action`)."""
        return self._env.reference_action(steps_ahead).float()

    def default_pose_action(self) -> torch.Tensor:
        """``[56]`` float32 action holding the ``default_offset`` mode's standing pose (:meth:`~torchrl_mmppo.envs.mimic_episodes.TaskEpisodes.default_pose_action`)."""
        return self._env.default_pose_action().float()

    @property
    def num_start_frames(self) -> torch.Tensor:
        """``[num_clips]`` valid start frames per clip (:attr:`MimicTask.num_start_frames`)."""
        return self._env.num_start_frames

    @property
    def start_offsets(self) -> torch.Tensor:
        """``[num_clips]`` where each clip's starts begin in :attr:`start_weights` (:attr:`MimicTask.start_offsets`)."""
        return self._env.start_offsets

    @property
    def start_weights(self) -> torch.Tensor:
        """Sampling weights of the random starts (:attr:`MimicTask.start_weights`); settable."""
        return self._env.start_weights

    @start_weights.setter
    def start_weights(self, weights) -> None:
        self._env.start_weights = weights

    def set_start_weights(self, weights) -> None:
        """Set :attr:`start_weights`; use this through a :class:`~torchrl.envs.TransformedEnv`.

        A wrapper forwards method calls and attribute reads to this env, but assigning an attribute
        on the wrapper (``transformed.start_weights = w``) only sets it on the wrapper.
        """
        self._env.start_weights = weights

    def set_termination_error_threshold(self, value: float) -> None:
        """Set :attr:`termination_error_threshold`; use this through a :class:`~torchrl.envs.TransformedEnv`."""
        self._env.termination_error_threshold = value

    @property
    def termination_error_threshold(self) -> float:
        """The tracking-error threshold of termination (:attr:`MimicTask.termination_error_threshold`); settable."""
        return self._env.termination_error_threshold

    @termination_error_threshold.setter
    def termination_error_threshold(self, value: float) -> None:
        self._env.termination_error_threshold = value

    def set_root_assist_scale(self, value: float) -> None:
        """Set :attr:`root_assist_scale`; use this through a :class:`~torchrl.envs.TransformedEnv`."""
        self._env.root_assist_scale = value

    @property
    def root_assist_scale(self) -> float:
        """The root assist's scale in [0, 1] (:attr:`MimicTask.root_assist_scale`; 0: off); settable between steps.

        Example:
            >>> env = HumanoidMimicEnv(num_envs=2, seed=0)
            >>> env.root_assist_scale
            0.0
            >>> env.root_assist_scale = 0.5
            >>> env.task.root_assist_scale
            0.5
        """
        return self._env.root_assist_scale

    @root_assist_scale.setter
    def root_assist_scale(self, value: float) -> None:
        self._env.root_assist_scale = value

    def state_dict(self, *args, destination=None, prefix="", keep_vars=False) -> dict:
        """The collection state (:meth:`MimicTask.state_dict`): restoring it makes the next steps bit-identical.

        When a parent module collects its children's parameters (``destination`` given), the env adds
        nothing: it has no parameters, and its collection state is saved by calling this directly.
        """
        if destination is not None or args:
            return destination
        return self._env.state_dict()

    def load_state_dict(self, state_dict: dict, strict: bool = True, assign: bool = False):
        """Restore a :meth:`state_dict` (same ``num_envs``, ``history`` and clips)."""
        self._env.load_state_dict(state_dict)

    def start_recording(self, env_index: int = 0) -> None:
        """Record one env's qpos and its reference's after every reset/step (see :meth:`MimicTask.start_recording`)."""
        self._env.start_recording(env_index)

    def stop_recording(self) -> tuple[np.ndarray, np.ndarray]:
        """``(agent_qpos [T, 63], reference_qpos [T, 63])`` recorded since :meth:`start_recording`."""
        return self._env.stop_recording()
