"""Builders that turn the typed config into TorchRL objects: the env (with observation normalisation
and residual actions, both transforms of :mod:`torchrl_mmppo.transforms`) and the networks.

Observation normalisation is TorchRL's :class:`~torchrl.envs.transforms.VecNormV2` on the env, over
every term of the ``observation``, ``ref_observation`` and ``privileged`` groups, with one set of
statistics for the whole batch (``reduce_batch_dims=True``) and an infinite memory (``decay=1``: a
cumulative mean and variance, as rsl_rl's empirical normaliser). The AMP features are left raw (the
discriminator has its own normaliser) and so are ``ref_mask`` and the diagnostics. Its statistics live
in the transform's ``state_dict`` and travel in every checkpoint; stage 2 starts from stage 1's.

Example:
    >>> from torchrl_mmppo.training.config import make_config
    >>> cfg = make_config("smoke")
    >>> env = make_env(cfg.stage1, seed=0)                      # doctest: +SKIP
    >>> actor, critic = make_networks(env, cfg.network)        # doctest: +SKIP
"""
from __future__ import annotations

import copy
from typing import Any

import torch
from torchrl.envs import RewardSum, TransformedEnv

from torchrl_mmppo.training.config import NetworkConfig, StageConfig
from torchrl_mmppo.training.motion_data import run_library, split_clips
from torchrl_mmppo.transforms.normalize import ObservationNormalizer, normalized_keys
from torchrl_mmppo.transforms.action_modes import make_action_mode

__all__ = ["make_env", "split_clips", "make_networks", "weigh_normalizer_state"]


def make_env(stage: StageConfig, *, seed: int, num_envs: int | None = None, device: str | torch.device = "cpu",
             normalizer_state: dict | None = None, freeze_normalizer: bool = False) -> TransformedEnv:
    """``HumanoidMimicEnv`` for one stage, wrapped in ``VecNormV2`` (observations) and ``RewardSum``.

    Args:
        stage: the stage config (its ``env`` section, ``fixed_base`` and the root assist's gains; the
            assist's scale starts at 0, the trainer sets it per iteration, so evaluation runs without it).
        seed: seed of the env's start-state sampling.
        num_envs: overrides ``stage.env.num_envs`` (evaluation, rendering).
        normalizer_state: a ``VecNormV2`` state dict to start from (stage 2, evaluation); copied, never
            modified.
        freeze_normalizer: keep the statistics fixed (evaluation).
    """
    from torchrl_mmppo.envs import HumanoidMimicEnv
    from torchrl_mmppo.envs.humanoid_mimic import RewardWeights

    e, a = stage.env, stage.assist
    assist = {"root_assist_gains": tuple(a.gains)} if a.enabled and a.gains is not None else {}  # its scale starts at 0
    base = HumanoidMimicEnv(
        num_envs=num_envs or e.num_envs,
        motion_library=run_library(e.motions, clips=e.clips if not e.eval_clips else split_clips(e)[0]),
        ref_steps=e.ref_steps,
        history=e.history,
        fixed_base=stage.fixed_base,
        no_ref_fraction=e.no_ref_fraction,
        termination_error_threshold=e.termination_error_threshold,
        reward_weights=RewardWeights(**e.reward_weights),
        nthread=e.nthread,
        backend=e.backend,
        physics_profile=e.physics_profile,
        seed=seed,
        device=device,
        **e.kwargs,
        **assist,
    )
    vecnorm = ObservationNormalizer(in_keys=normalized_keys(base.observation_spec), decay=1.0, eps=1e-2,
                                    reduce_batch_dims=True)
    env = TransformedEnv(base, vecnorm)
    env.append_transform(RewardSum())
    default = base.default_pose_action() if e.action_mode == "default_offset" else None
    env.append_transform(make_action_mode(e.action_mode, e.action_scale, default))
    if normalizer_state is not None:
        # VecNormV2 keeps the loaded tensors and updates them in place: load a copy, so that the
        # caller's state (a checkpoint's, or one handed to several envs) never changes under it
        vecnorm.load_state_dict(copy.deepcopy(normalizer_state))
    if freeze_normalizer:
        vecnorm.freeze()
    return env


def weigh_normalizer_state(state: dict, weight: float) -> dict:
    """An :class:`~torchrl_mmppo.transforms.normalize.ObservationNormalizer` state dict whose statistics
    count as ``weight`` times as many observations (rounded down), means and second moments unchanged: the
    weight of a stage-1 prior against the next stage's data (``normalizer_handoff_weight``). A new dict
    with new count tensors; the moment tensors are the input's (``make_env`` loads a copy of either).

    ``VecNormV2`` with ``decay=1`` keeps a running mean over every observation it has seen, so a batch of
    ``n`` observations moves the statistics by ``n / (count + n)``: scaling ``count`` scales how long
    the copied statistics hold out.

    Example:
        >>> state = {"initialized": torch.tensor(True),
        ...          "_extra_state": {"loc.-|-.x": torch.tensor([1.0]), "count.-|-.x": torch.tensor(1000)}}
        >>> weigh_normalizer_state(state, 0.01)["_extra_state"]["count.-|-.x"]
        tensor(10)
    """
    if not 0.0 <= weight <= 1.0:
        raise ValueError(f"weight must be in [0, 1], got {weight}")
    extra = state.get("_extra_state")
    if not isinstance(extra, dict) or not any(str(k).startswith("count.") for k in extra):
        raise ValueError(f"not a VecNormV2 state dict with statistics (keys: {sorted(state)})")
    counts = {k: torch.floor(v.double() * weight).to(v.dtype) for k, v in extra.items() if str(k).startswith("count.")}
    return {**state, "_extra_state": {**extra, **counts}}


def make_networks(env, network: NetworkConfig) -> tuple[Any, Any]:
    """Student actor and critic for the env's specs (``make_actor`` / ``make_critic``)."""
    from torchrl_mmppo.modules import make_actor, make_critic

    actor = make_actor(env.observation_spec, env.action_spec, backbone=network.backbone, **network.actor_kwargs)
    critic = make_critic(env.observation_spec, backbone=network.backbone, **network.critic_kwargs)
    return actor, critic
