"""AMP style reward as a TorchRL Transform, and the AMP data helpers (policy / expert pairs, replay).

Pairing rule (spec section 6 and section 9 item 6): the pair of a step is
``(phi(s_t), phi(s_{t+1}))`` = ``("amp_observation", ("next", "amp_observation"))`` of THE SAME
transition. ``("next", "amp_observation")`` is written by the env's ``step`` before any reset (TorchRL
keeps the pre-reset next state under ``"next"`` and puts the reset state in the root of the following
step), so a pair can never span an episode boundary. Nothing here ever pairs ``amp_observation`` of
step ``t`` with ``amp_observation`` of step ``t + 1``.
"""
from __future__ import annotations

from collections.abc import Callable, Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.data.tensor_specs import Unbounded
from torchrl.envs.transforms import Transform

from torchrl_mmppo.objectives.amp import style_reward

__all__ = ["StyleRewardTransform", "policy_pairs", "expert_pairs", "AMPReplay", "MIXING_MODES"]

MIXING_MODES = ("interpolate", "add", None)


def _strip_next(key: NestedKey) -> NestedKey:
    if isinstance(key, tuple) and len(key) > 1 and key[0] == "next":
        return key[1:] if len(key) > 2 else key[1]
    raise ValueError(f"expected a key under 'next', got {key!r}")


class StyleRewardTransform(Transform):
    """Writes the AMP style reward ``("next", "style_reward")`` and mixes it into ``("next", "reward")``.

    ``r_style = style_reward(D(phi_t, phi_t1))`` (no grad; the normaliser is not updated here) with
    the pair taken within each transition (see the module docstring: never across a reset). Mixing
    (spec section 6), applied to the reward BEFORE the value estimator runs:

    - ``mixing="interpolate"``: ``r = (1 - style_weight) r_task + style_weight r_style``;
    - ``mixing="add"``: ``r = r_task + amp_reward_scale * r_style``;
    - ``mixing=None``: only ``("next", "style_reward")`` is written.

    Two ways to use it (pick ONE, or the reward is mixed twice):

    - as an env transform (``TransformedEnv(env, StyleRewardTransform(disc))``): ``_step`` reads
      ``amp_observation`` from the step's input and ``amp_observation`` from its output (the
      pre-reset next state); ``style_reward`` is added to the reward spec, like TorchRL's
      ``RNDTransform`` does for ``intrinsic_reward``;
    - on a collected batch of any shape (e.g. ``[N, T]``): ``transform(batch)`` before
      ``GAE(batch)``. This scores pairs with the discriminator of the update, not of collection.

    Args:
        discriminator: a :class:`torchrl_mmppo.modules.Discriminator`.
        loss_type: ``"lsgan"`` or ``"bce"`` (the style-reward formula; match the ``AMPLoss``).
        mixing: ``"interpolate"`` (default), ``"add"`` or ``None``.
        style_weight: ``w_style`` in ``[0, 1]`` for ``"interpolate"`` (default 0.5).
        amp_reward_scale: scale for ``"add"`` (default 1.0).
        observation_key, next_observation_key: the pair's keys (defaults ``"amp_observation"``,
            ``("next", "amp_observation")``).
        reward_key, style_reward_key: full keys under ``"next"`` (defaults ``("next", "reward")``,
            ``("next", "style_reward")``).

    ``style_weight`` and ``amp_reward_scale`` are buffers (a schedule may change them).

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_mmppo.modules import Discriminator
        >>> t = StyleRewardTransform(Discriminator(3, hidden=(8,)), mixing="add", amp_reward_scale=0.5)
        >>> batch = TensorDict({"amp_observation": torch.randn(2, 5, 3),
        ...     "next": {"amp_observation": torch.randn(2, 5, 3), "reward": torch.zeros(2, 5, 1)}}, [2, 5])
        >>> batch = t(batch)
        >>> bool(torch.allclose(batch["next", "reward"], 0.5 * batch["next", "style_reward"]))
        True
    """

    def __init__(
        self,
        discriminator: torch.nn.Module,
        *,
        loss_type: str = "lsgan",
        mixing: str | None = "interpolate",
        style_weight: float = 0.5,
        amp_reward_scale: float = 1.0,
        observation_key: NestedKey = "amp_observation",
        next_observation_key: NestedKey = ("next", "amp_observation"),
        reward_key: NestedKey = ("next", "reward"),
        style_reward_key: NestedKey = ("next", "style_reward"),
    ):
        if mixing not in MIXING_MODES:
            raise ValueError(f"unknown mixing {mixing!r}; valid options are {MIXING_MODES}")
        if not 0.0 <= style_weight <= 1.0:
            raise ValueError(f"style_weight must lie in [0, 1], got {style_weight}")
        style_reward(torch.zeros(1), loss_type)
        for key in (next_observation_key, reward_key, style_reward_key):
            _strip_next(key)
        super().__init__(in_keys=[observation_key], out_keys=[_strip_next(style_reward_key)])
        self.discriminator = discriminator
        self.loss_type = loss_type
        self.mixing = mixing
        self.observation_key = observation_key
        self.next_observation_key = next_observation_key
        self.reward_key = reward_key
        self.style_reward_key = style_reward_key
        self.register_buffer("style_weight", torch.tensor(float(style_weight)))
        self.register_buffer("amp_reward_scale", torch.tensor(float(amp_reward_scale)))

    def style(self, phi_t: torch.Tensor, phi_t1: torch.Tensor) -> torch.Tensor:
        """``r_style`` ``[..., 1]`` of pairs ``[..., F]`` (no grad)."""
        with torch.no_grad():
            return style_reward(self.discriminator(phi_t, phi_t1), self.loss_type)

    def mix(self, reward: torch.Tensor, r_style: torch.Tensor) -> torch.Tensor:
        """The reward after mixing ``r_style`` in (``reward`` itself when ``mixing`` is ``None``)."""
        r_style = r_style.to(reward.dtype).reshape(reward.shape)
        if self.mixing == "interpolate":
            w = self.style_weight.to(reward.dtype)
            return (1.0 - w) * reward + w * r_style
        if self.mixing == "add":
            return reward + self.amp_reward_scale.to(reward.dtype) * r_style
        return reward

    @staticmethod
    def _require(td: TensorDictBase, key: NestedKey, where: str) -> torch.Tensor:
        value = td.get(key, None)
        if value is None:
            raise KeyError(f"StyleRewardTransform: key {key!r} not found in {where}")
        return value

    def _score(self, phi_t, phi_t1, target: TensorDictBase, reward_key, style_key, where):
        r_style = self.style(phi_t, phi_t1)
        reward = target.get(reward_key, None)
        shape = reward.shape if reward is not None else (*phi_t.shape[:-1], 1)
        target.set(style_key, r_style.reshape(shape))
        if self.mixing is not None:
            if reward is None:
                raise KeyError(f"StyleRewardTransform: reward key {reward_key!r} not found in {where}")
            target.set(reward_key, self.mix(reward, r_style))
        return target

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        phi_t = self._require(tensordict, self.observation_key, "the batch")
        phi_t1 = self._require(tensordict, self.next_observation_key, "the batch")
        return self._score(phi_t, phi_t1, tensordict, self.reward_key, self.style_reward_key, "the batch")

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        phi_t = self._require(tensordict, self.observation_key, "the step's input")
        phi_t1 = self._require(next_tensordict, _strip_next(self.next_observation_key), "the step's output")
        return self._score(
            phi_t, phi_t1, next_tensordict, _strip_next(self.reward_key), _strip_next(self.style_reward_key),
            "the step's output",
        )

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return tensordict_reset

    def transform_reward_spec(self, reward_spec):
        key = _strip_next(self.reward_key)
        ref = reward_spec[key] if key in reward_spec.keys(True, True) else None
        shape = ref.shape if ref is not None else (*reward_spec.shape, 1)
        reward_spec[_strip_next(self.style_reward_key)] = Unbounded(
            shape=shape, device=reward_spec.device, dtype=torch.float32
        )
        return reward_spec


def policy_pairs(
    batch: TensorDictBase,
    observation_key: NestedKey = "amp_observation",
    next_observation_key: NestedKey = ("next", "amp_observation"),
    mask_key: NestedKey | None = ("collector", "mask"),
) -> TensorDictBase:
    """Flat ``[M]`` TensorDict of the policy pairs of a collected batch (any batch shape).

    The pair of each transition is its own ``(observation_key, next_observation_key)`` (never across a
    reset). Entries where ``mask_key`` exists and is False (padding of split trajectories) are dropped.

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> b = TensorDict({"amp_observation": torch.randn(2, 3, 4), ("next", "amp_observation"): torch.randn(2, 3, 4)}, [2, 3])
        >>> policy_pairs(b).batch_size
        torch.Size([6])
    """
    for key in (observation_key, next_observation_key):
        if key not in batch.keys(True):
            raise KeyError(f"policy_pairs: key {key!r} not found in the batch")
    pairs = batch.select(observation_key, next_observation_key).reshape(-1)
    if mask_key is not None and mask_key in batch.keys(True):
        pairs = pairs[batch.get(mask_key).reshape(-1).bool()]
    return pairs


def expert_pairs(
    sampler: Callable[[int], tuple[torch.Tensor, torch.Tensor]],
    n: int,
    observation_key: NestedKey = ("expert", "amp_observation"),
    next_observation_key: NestedKey = ("expert", "next_amp_observation"),
) -> TensorDictBase:
    """``[n]`` TensorDict of expert pairs from ``sampler(n) -> (phi_t, phi_t1)``, each ``[n, F]``.

    The env's ``MotionLibrary.sample_amp_pairs`` is such a sampler (uniform over (clip, t): its job).

    Example:
        >>> import torch
        >>> expert_pairs(lambda n: (torch.zeros(n, 3), torch.ones(n, 3)), 4)["expert", "next_amp_observation"].shape
        torch.Size([4, 3])
    """
    phi_t, phi_t1 = sampler(n)
    for name, x in (("phi_t", phi_t), ("phi_t1", phi_t1)):
        if x.ndim != 2 or x.shape[0] != n:
            raise ValueError(f"expert sampler must return [n={n}, F] tensors, got {name} of shape {tuple(x.shape)}")
    if phi_t.shape != phi_t1.shape:
        raise ValueError(f"expert sampler returned mismatched shapes {tuple(phi_t.shape)} and {tuple(phi_t1.shape)}")
    return TensorDict({observation_key: phi_t.float(), next_observation_key: phi_t1.float()}, batch_size=[n])


class AMPReplay:
    """Builds ``AMPLoss`` batches: policy pairs (current rollout, optionally mixed with past ones) + expert pairs.

    :meth:`extend` takes a collected batch, extracts its policy pairs (:func:`policy_pairs`) and, when
    ``capacity > 0``, also writes them into a TorchRL ``TensorDictReplayBuffer(LazyTensorStorage(capacity))``
    of past policy pairs (oldest overwritten first). :meth:`sample` returns ``n`` pairs of each source
    as one ``[n]`` TensorDict with ``AMPLoss``'s default keys: ``round(replay_fraction * n)`` policy pairs
    from the replay buffer (uniform, with replacement) and the rest from the current rollout; the expert
    half comes from ``expert_sampler(n)``.

    Args:
        expert_sampler: ``callable(n) -> (phi_t, phi_t1)``, e.g. ``env.motion_library.sample_amp_pairs``.
        capacity: replay size in pairs (0: no replay, policy pairs come from the current rollout only).
        replay_fraction: fraction of each policy half drawn from the replay buffer (with ``capacity > 0``).
        generator: torch generator for the current-rollout draws.

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> replay = AMPReplay(lambda n: (torch.zeros(n, 3), torch.zeros(n, 3)), capacity=100)
        >>> _ = replay.extend(TensorDict({"amp_observation": torch.randn(4, 5, 3),
        ...     ("next", "amp_observation"): torch.randn(4, 5, 3)}, [4, 5]))
        >>> batch = replay.sample(8)
        >>> batch["amp_observation"].shape, batch["expert", "next_amp_observation"].shape
        (torch.Size([8, 3]), torch.Size([8, 3]))
    """

    def __init__(
        self,
        expert_sampler: Callable[[int], tuple[torch.Tensor, torch.Tensor]],
        *,
        capacity: int = 0,
        replay_fraction: float = 0.5,
        observation_key: NestedKey = "amp_observation",
        next_observation_key: NestedKey = ("next", "amp_observation"),
        expert_keys: Sequence[NestedKey] = (("expert", "amp_observation"), ("expert", "next_amp_observation")),
        generator: torch.Generator | None = None,
    ):
        if not 0.0 <= replay_fraction <= 1.0:
            raise ValueError(f"replay_fraction must lie in [0, 1], got {replay_fraction}")
        if capacity < 0:
            raise ValueError(f"capacity must be >= 0, got {capacity}")
        self.expert_sampler = expert_sampler
        self.replay_fraction = replay_fraction if capacity > 0 else 0.0
        self.keys = (observation_key, next_observation_key)
        self.expert_keys = tuple(expert_keys)
        self.generator = generator
        self.buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(capacity)) if capacity > 0 else None
        self.current: TensorDictBase | None = None

    def extend(self, batch: TensorDictBase) -> TensorDictBase:
        """Store the policy pairs of a collected batch (returns them, flat)."""
        pairs = policy_pairs(batch, *self.keys)
        self.current = pairs
        if self.buffer is not None:
            self.buffer.extend(pairs.clone())
        return pairs

    def sample(self, n: int) -> TensorDictBase:
        """``[n]`` TensorDict: policy pairs under the policy keys, expert pairs under the expert keys."""
        if self.current is None or self.current.numel() == 0:
            raise RuntimeError("AMPReplay.sample called before extend() gave it policy pairs")
        n_replay = int(round(self.replay_fraction * n))
        idx = torch.randint(self.current.numel(), (n - n_replay,), generator=self.generator)
        parts = [self.current[idx]]
        if n_replay:
            parts.append(self.buffer.sample(n_replay).select(*self.keys))
        policy = torch.cat(parts, 0)
        out = expert_pairs(self.expert_sampler, n, *self.expert_keys)
        out.update(policy.select(*self.keys))
        return out
