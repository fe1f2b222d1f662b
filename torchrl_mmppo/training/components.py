"""Builders that turn the typed config into TorchRL objects: the env (with observation normalisation),
the networks, and the helpers that keep the normaliser consistent across ranks and mirror-symmetric.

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

import warnings
from typing import Any

import torch
from tensordict import TensorDict
from torchrl.envs import RewardSum, Transform, TransformedEnv, VecNormV2

from torchrl_mmppo.training.config import NetworkConfig, StageConfig

__all__ = [
    "NORMALIZED_GROUPS",
    "ObservationNormalizer",
    "ReferenceResidualAction",
    "make_env",
    "split_clips",
    "make_networks",
    "normalized_keys",
    "get_vecnorm",
    "sync_vecnorm",
    "symmetrize_vecnorm",
    "normalized_mirror",
]

NORMALIZED_GROUPS = ("observation", "ref_observation", "privileged")

# VecNormV2 warns that batched containers are "experimental" whenever it is attached to one (also when
# a collector re-attaches it); one statistic over the batch (reduce_batch_dims=True) is what we use.
warnings.filterwarnings("ignore", message="Support of ObservationNormalizer for containers with non-empty batch-size")


class ObservationNormalizer(VecNormV2):
    """TorchRL's ``VecNormV2`` with the variance floored at zero before its square root.

    ``VecNormV2`` keeps the first and second moments and normalises with ``sqrt(E[x^2] - E[x]^2)``;
    for a (nearly) constant feature rounding makes that difference slightly negative and the
    normalised value NaN. Flooring ``E[x^2]`` at ``E[x]^2`` gives variance 0 there, which the
    transform's ``eps`` then clamps (statistics, state dict and updates are TorchRL's).
    """

    def _norm(self, data, loc, var, count):
        return super()._norm(data, loc, var.apply(lambda v, m: torch.maximum(v, m * m), loc), count)


def normalized_keys(observation_spec) -> list[tuple[str, str]]:
    """The ``(group, term)`` keys the normaliser covers, read from the spec."""
    keys = []
    for group in NORMALIZED_GROUPS:
        if group in observation_spec.keys():
            keys += [(group, term) for term in observation_spec[group].keys()]
    if not keys:
        raise KeyError(f"the env's observation spec has none of the groups {NORMALIZED_GROUPS}")
    return keys


class ReferenceResidualAction(Transform):
    """The policy's action is a residual around the action that holds the reference pose.

    ``env_action = residual_scale * action + pose_to_action(q_ref[t + 1])``, where ``q_ref[t + 1]`` is
    the reference joint angles of the frame the step moves to (``pose_to_action`` is dm_control's
    ``cmu_pose_to_actuation``), clipped to [-1, 1] by the env. A zero action therefore tracks the
    reference with the actuators' own PD lag; the policy learns the corrections (balance, contacts,
    lag). The reference pose is read from the simulator's current (clip, frame), so the transform
    holds no state. Applied on the way in only (``inv``): the collected ``"action"`` is the residual.

    The mirror of a residual is the LINEAR part of the action mirror (its offset cancels, because
    the actuator mirror maps the reference-pose action of a pose to that of the mirrored pose).
    """

    def __init__(self, residual_scale: float = 1.0):
        super().__init__(in_keys_inv=["action"], out_keys_inv=["action"])
        self.residual_scale = float(residual_scale)

    def reference_action(self) -> torch.Tensor:
        return torch.as_tensor(self.parent.base_env.core.reference_action(1), dtype=torch.float32)

    def _inv_apply_transform(self, action: torch.Tensor) -> torch.Tensor:
        ref = self.reference_action().to(device=action.device, dtype=action.dtype)
        return self.residual_scale * action + ref


def split_clips(env_config) -> tuple[list[str], list[str]]:
    """``(training clip ids, held-out clip ids)`` of an :class:`~torchrl_mmppo.training.config.EnvConfig`.

    The training clips are ``env.clips`` (``None``: every bundled clip) minus ``env.eval_clips``.
    Unknown ids raise ``KeyError`` listing the available ones.

    Example:
        >>> from torchrl_mmppo.training.config import EnvConfig
        >>> train, held_out = split_clips(EnvConfig(eval_clips=["CMU_016_22"]))
        >>> len(train), held_out
        (35, ['CMU_016_22'])
    """
    from torchrl_mmppo.envs import MotionLibrary

    every = list(MotionLibrary().clip_ids)
    held_out = list(env_config.eval_clips or [])
    unknown = [c for c in [*(env_config.clips or []), *held_out] if c not in every]
    if unknown:
        raise KeyError(f"unknown clip id(s) {unknown}; available: {every}")
    train = [c for c in (env_config.clips or every) if c not in held_out]
    return train, held_out


def make_env(stage: StageConfig, *, seed: int, num_envs: int | None = None, device: str | torch.device = "cpu",
             normalizer_state: dict | None = None, freeze_normalizer: bool = False) -> TransformedEnv:
    """``HumanoidMimicEnv`` for one stage, wrapped in ``VecNormV2`` (observations) and ``RewardSum``.

    Args:
        stage: the stage config (its ``env`` section and ``fixed_base``).
        seed: seed of the env's start-state sampling.
        num_envs: overrides ``stage.env.num_envs`` (evaluation, rendering).
        normalizer_state: a ``VecNormV2`` state dict to start from (stage 2, evaluation).
        freeze_normalizer: keep the statistics fixed (evaluation).
    """
    from torchrl_mmppo.envs import HumanoidMimicEnv
    from torchrl_mmppo.envs.humanoid_mimic import RewardWeights

    e = stage.env
    base = HumanoidMimicEnv(
        num_envs=num_envs or e.num_envs,
        clips=e.clips if not e.eval_clips else split_clips(e)[0],
        ref_steps=e.ref_steps,
        history=e.history,
        fixed_base=stage.fixed_base,
        no_ref_fraction=e.no_ref_fraction,
        termination_error_threshold=e.termination_error_threshold,
        reward_weights=RewardWeights(**e.reward_weights),
        nthread=e.nthread,
        backend=e.backend,
        seed=seed,
        device=device,
        **e.kwargs,
    )
    vecnorm = ObservationNormalizer(in_keys=normalized_keys(base.observation_spec), decay=1.0, eps=1e-2,
                                    reduce_batch_dims=True)
    env = TransformedEnv(base, vecnorm)
    env.append_transform(RewardSum())
    if e.residual_actions:
        env.append_transform(ReferenceResidualAction(e.residual_scale))
    if normalizer_state is not None:
        vecnorm.load_state_dict(normalizer_state)
    if freeze_normalizer:
        vecnorm.freeze()
    return env


def get_vecnorm(env: TransformedEnv) -> VecNormV2:
    for t in env.transform:
        if isinstance(t, VecNormV2):
            return t
    raise LookupError("the env has no VecNormV2 transform")


def _stats(vecnorm: VecNormV2) -> tuple[TensorDict, TensorDict, torch.Tensor]:
    if vecnorm._loc is None:
        raise RuntimeError("the observation normaliser has no statistics yet (the env was never reset)")
    return vecnorm._loc, vecnorm._var, vecnorm._count


def sync_vecnorm(vecnorm: VecNormV2, ctx) -> None:
    """Average the normaliser's first and second moments across ranks (same statistics everywhere).

    With a cumulative normaliser the pooled moments over ranks are the mean of the per-rank moments
    (equal counts); every rank then normalises its data in the same way.
    """
    if not ctx.active:
        return
    import torch.distributed as dist

    loc, var, _ = _stats(vecnorm)
    for td in (loc, var):
        for value in td.values(True, True):
            dist.all_reduce(value, op=dist.ReduceOp.SUM)
            value /= ctx.world_size


def symmetrize_vecnorm(vecnorm: VecNormV2, mirror) -> None:
    """Make the statistics mirror-symmetric, so that normalising commutes with the mirror.

    For a term mirror ``M x = sign * x[perm] + offset`` (an involution), with mean ``m`` and variance
    ``v = E[x^2] - m^2``: ``m <- (m + M m) / 2`` and ``v <- (v + v[perm]) / 2`` (the stored second
    moment becomes ``v + m^2``). Then ``M m = m`` and ``v[perm] = v``, so for normalised data
    ``z = (x - m) / sd`` the mirror is LINEAR: ``(M x - m) / sd = sign * z[perm]``. Use
    :func:`normalized_mirror` for that operator (SymmetryAugment, the mirror loss).
    """
    loc, var, _ = _stats(vecnorm)
    for group, term in loc.keys(True, True):
        m = mirror.terms[group][term]
        mean = loc.get((group, term))
        second = var.get((group, term))
        variance = (second - mean * mean).clamp_min(0.0)
        perm = m.perm.to(mean.device)
        new_mean = 0.5 * (mean + m(mean))
        new_var = 0.5 * (variance + variance[..., perm])
        mean.copy_(new_mean)
        second.copy_(new_var + new_mean * new_mean)


def normalized_mirror(mirror, residual_actions: bool = False):
    """The env's mirror operator acting on normalised observation groups (offsets dropped there).

    With statistics made symmetric by :func:`symmetrize_vecnorm`, the mirror of a normalised term is
    ``sign * z[perm]``: the affine offset of a raw-space term mirror (e.g. the CMU actuator mirror,
    whose joint ranges are not centred) cancels. Actions and AMP features stay raw, so their mirrors
    are kept as they are, unless ``residual_actions`` (:class:`ReferenceResidualAction`): a residual
    mirrors with the linear part of the action mirror.
    """
    from torchrl_mmppo.envs.mirror import MirrorOperator, TermMirror

    def linear(group):
        return {t: TermMirror(m.perm, m.sign) for t, m in mirror.terms[group].items()}

    action = TermMirror(mirror.action.perm, mirror.action.sign) if residual_actions else mirror.action
    return MirrorOperator(linear("observation"), action, ref_observation=linear("ref_observation"),
                          privileged=linear("privileged"), amp=mirror.amp)


def make_networks(env, network: NetworkConfig) -> tuple[Any, Any]:
    """Student actor and critic for the env's specs (``make_actor`` / ``make_critic``)."""
    from torchrl_mmppo.modules import make_actor, make_critic

    actor = make_actor(env.observation_spec, env.action_spec, backbone=network.backbone, **network.actor_kwargs)
    critic = make_critic(env.observation_spec, backbone=network.backbone, **network.critic_kwargs)
    return actor, critic
