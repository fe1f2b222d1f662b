"""Observation normalisation: TorchRL's ``VecNormV2`` with a variance floor, and the helpers that
keep its statistics the same on every rank and mirror-symmetric.

The statistics are read and written through the transform's public ``state_dict`` /
``load_state_dict`` (``loc`` = E[x], ``var`` = E[x^2], ``count``), never its private attributes.

Example:
    >>> import torch
    >>> from torchrl.envs import TransformedEnv
    >>> from torchrl_mmppo.envs import HumanoidMimicEnv                          # doctest: +SKIP
    >>> base = HumanoidMimicEnv(num_envs=2, seed=0)                              # doctest: +SKIP
    >>> norm = ObservationNormalizer(in_keys=normalized_keys(base.observation_spec), decay=1.0,
    ...                              reduce_batch_dims=True)                      # doctest: +SKIP
    >>> env = TransformedEnv(base, norm); _ = env.reset()                        # doctest: +SKIP
    >>> sorted(normalizer_moments(norm).keys())                                  # doctest: +SKIP
    ['count', 'loc', 'var']
"""
from __future__ import annotations

import warnings

import torch
from tensordict import TensorDict
from torchrl.envs import TransformedEnv, VecNormV2

__all__ = [
    "NORMALIZED_GROUPS",
    "ObservationNormalizer",
    "normalized_keys",
    "get_vecnorm",
    "normalizer_moments",
    "load_normalizer_moments",
    "sync_vecnorm",
    "symmetrize_vecnorm",
    "normalized_mirror",
]

NORMALIZED_GROUPS = ("observation", "ref_observation", "privileged")


class ObservationNormalizer(VecNormV2):
    """TorchRL's ``VecNormV2`` with the variance floored at zero before its square root.

    ``VecNormV2`` keeps the first and second moments and normalises with ``sqrt(E[x^2] - E[x]^2)``;
    for a (nearly) constant feature rounding makes that difference slightly negative and the
    normalised value NaN. Flooring ``E[x^2]`` at ``E[x]^2`` gives variance 0 there, which the
    transform's ``eps`` then clamps (statistics, state dict and updates are TorchRL's). One
    statistic over the env's batch (``reduce_batch_dims=True``) is how it is meant to be used, so
    VecNormV2's "experimental for batched containers" warning is silenced where it is raised.

    Example:
        >>> norm = ObservationNormalizer(in_keys=[("observation", "q")], decay=1.0, reduce_batch_dims=True)
        >>> norm.frozen
        False
    """

    def set_container(self, container) -> None:
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message="Support of ObservationNormalizer for containers with non-empty")
            super().set_container(container)

    def _norm(self, data, loc, var, count):
        return super()._norm(data, loc, var.apply(lambda v, m: torch.maximum(v, m * m), loc), count)

    # --- no host read per step (docs/gpu.md, "Host synchronisations")
    def _maybe_stateful_init(self, data) -> None:
        """VecNormV2 tests ``if not self.initialized`` (a device bool) on every step and reset; once it
        has been seen True it stays True (until ``load_state_dict``), so it is read once, not per step."""
        if self.__dict__.get("_seen_initialized", False):
            return
        super()._maybe_stateful_init(data)
        self._seen_initialized = bool(self.initialized)

    def load_state_dict(self, *args, **kwargs):
        self._seen_initialized = False  # the loaded state may be uninitialised: read the flag again
        return super().load_state_dict(*args, **kwargs)

    def _reset(self, tensordict, tensordict_reset):
        """VecNormV2 updates its statistics with the reset data; a partial reset whose ``_reset`` mask
        is all False (the collector's masked auto-reset on a device resets every step) leaves them
        as they were. ``torch.where`` on the device instead of a branch on the host; where some env
        is reset the result is VecNormV2's update exactly."""
        reset = tensordict.get("_reset", None) if tensordict is not None else None
        if reset is None or self.frozen or not self.__dict__.get("_seen_initialized", False):
            return super()._reset(tensordict, tensordict_reset)
        live = normalizer_moments(self)  # the statistics' own tensors
        before = live.clone()
        out = super()._reset(tensordict, tensordict_reset)
        any_reset = reset.any()
        live.apply_(lambda new, old: torch.where(any_reset, new, old), before)
        return out


def normalized_keys(observation_spec) -> list[tuple[str, str]]:
    """The ``(group, term)`` keys the normaliser covers, read from the spec.

    Example:
        >>> from torchrl.data import Composite, Unbounded
        >>> spec = Composite(observation=Composite(q=Unbounded(shape=(2, 3)), shape=(2,)), shape=(2,))
        >>> normalized_keys(spec)
        [('observation', 'q')]
    """
    keys = []
    for group in NORMALIZED_GROUPS:
        if group in observation_spec.keys():
            keys += [(group, term) for term in observation_spec[group].keys()]
    if not keys:
        raise KeyError(f"the env's observation spec has none of the groups {NORMALIZED_GROUPS}")
    return keys


def get_vecnorm(env: TransformedEnv) -> VecNormV2:
    """The env's ``VecNormV2`` transform (``LookupError`` when it has none)."""
    for t in env.transform:
        if isinstance(t, VecNormV2):
            return t
    raise LookupError("the env has no VecNormV2 transform")


def normalizer_moments(vecnorm: VecNormV2) -> TensorDict:
    """The running moments ``loc`` (E[x]), ``var`` (E[x^2]) and ``count``, from the public state dict."""
    extra = vecnorm.state_dict().get("_extra_state")
    if not extra:
        raise RuntimeError("the observation normaliser has no statistics yet (the env was never reset)")
    return TensorDict(extra).unflatten_keys(VecNormV2.SEP)


def load_normalizer_moments(vecnorm: VecNormV2, moments: TensorDict) -> None:
    """Write moments in the layout of :func:`normalizer_moments` back through ``load_state_dict``."""
    state = vecnorm.state_dict()
    state["_extra_state"] = moments.flatten_keys(VecNormV2.SEP).to_dict()
    vecnorm.load_state_dict(state)


def sync_vecnorm(vecnorm: VecNormV2, ctx) -> None:
    """Average the normaliser's first and second moments across ranks (same statistics everywhere).

    With a cumulative normaliser the pooled moments over ranks are the mean of the per-rank moments
    (equal counts); every rank then normalises its data in the same way.
    """
    if not ctx.active:
        return
    import torch.distributed as dist

    moments = normalizer_moments(vecnorm)
    for name in ("loc", "var"):
        for value in moments.get(name).values(True, True):
            dist.all_reduce(value, op=dist.ReduceOp.SUM)
            value /= ctx.world_size
    load_normalizer_moments(vecnorm, moments)


def symmetrize_vecnorm(vecnorm: VecNormV2, mirror) -> None:
    """Make the statistics mirror-symmetric, so that normalising commutes with the mirror.

    For a term mirror ``M x = sign * x[perm] + offset`` (an involution), with mean ``m`` and variance
    ``v = E[x^2] - m^2``: ``m <- (m + M m) / 2`` and ``v <- (v + v[perm]) / 2`` (the stored second
    moment becomes ``v + m^2``). Then ``M m = m`` and ``v[perm] = v``, so for normalised data
    ``z = (x - m) / sd`` the mirror is LINEAR: ``(M x - m) / sd = sign * z[perm]``. Use
    :func:`normalized_mirror` for that operator (SymmetryAugment, the mirror loss).
    """
    moments = normalizer_moments(vecnorm)
    loc, var = moments.get("loc"), moments.get("var")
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
    load_normalizer_moments(vecnorm, moments)


def normalized_mirror(mirror, action_mode: str = "absolute"):
    """The env's mirror operator acting on normalised observation groups (offsets dropped there).

    With statistics made symmetric by :func:`symmetrize_vecnorm`, the mirror of a normalised term is
    ``sign * z[perm]``: the affine offset of a raw-space term mirror (e.g. the CMU actuator mirror,
    whose joint ranges are not centred) cancels. AMP features stay raw, so their mirror is kept as it
    is; the policy's action mirrors as its ``action_mode`` says
    (:func:`~torchrl_mmppo.transforms.action_modes.policy_action_mirror`: the linear part of the action
    mirror for a residual or a default-pose offset, the whole affine mirror for absolute targets).
    """
    from torchrl_mmppo.envs.mirror import MirrorOperator, TermMirror
    from torchrl_mmppo.transforms.action_modes import policy_action_mirror

    def linear(group):
        return {t: TermMirror(m.perm, m.sign) for t, m in mirror.terms[group].items()}

    action = policy_action_mirror(mirror.action, action_mode)
    return MirrorOperator(linear("observation"), action, ref_observation=linear("ref_observation"),
                          privileged=linear("privileged"), amp=mirror.amp)
