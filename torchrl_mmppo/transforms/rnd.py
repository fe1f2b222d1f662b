"""Random network distillation (spec section 7) on top of TorchRL's ``RNDTransform`` / ``RNDLoss``."""
from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torch import nn
from torchrl.envs.transforms import RNDTransform as _TorchRLRNDTransform
from torchrl.objectives import RNDLoss

__all__ = ["RNDTransform", "ERRORS", "WEIGHT_SCHEDULES"]

ERRORS = ("l2", "mse")
WEIGHT_SCHEDULES = ("constant", "step", "linear")


class RNDTransform(_TorchRLRNDTransform):
    """TorchRL's ``RNDTransform`` plus the spec's weight schedule, control-dt factor, reward mixing and a stepping optimizer.

    What stays TorchRL's: the constructor's first arguments and their defaults, the frozen target /
    trainable predictor, running observation normalisation (``obs_rms``, clipped to ``obs_clip``
    sigma) and optional division of the intrinsic reward by its running std (``reward_rms``, clipped
    to ``reward_clip``), statistics updated only in training mode, the output key (``out_keys[0]``,
    default ``"intrinsic_reward"``, i.e. ``("next", "intrinsic_reward")`` in a rollout) and its reward
    spec entry. With ``error="mse"``, ``add_to_reward=False`` and one in-key the output is exactly
    TorchRL's.

    What is added:

    - ``error``: ``"l2"`` (default, spec section 7: ``r_int = ||f_T(s) - f_P(s)||_2`` per sample) or
      ``"mse"`` (TorchRL's mean squared error over the embedding);
    - several ``in_keys`` (e.g. observation terms) are flattened and concatenated into the RND state;
    - ``add_to_reward``: ``reward += weight(k) * control_dt * intrinsic_reward`` in the same step, so
      the bonus is in the reward BEFORE any value estimator sees it. ``intrinsic_reward`` itself is
      stored unweighted;
    - the weight schedule over env steps ``k`` (one ``step`` of the batched env is one step; counted
      in training mode, kept in the ``env_steps`` buffer): ``"constant"`` ``weight``; ``"step"``
      ``weight`` until ``final_step`` then ``final_weight``; ``"linear"`` ``weight`` until
      ``initial_step``, linear to ``final_weight`` at ``final_step``, constant after;
    - :meth:`update` trains the predictor with TorchRL's ``RNDLoss`` (MSE, sharing ``obs_rms``) and
      STEPS its own Adam optimizer (``self.optimizer``; checkpoint ``optimizer.state_dict()``
      alongside the transform's ``state_dict``, which holds the networks, running statistics and
      ``env_steps``);
    - inside an env (the transform's step) the running statistics and ``env_steps`` advance unless
      :meth:`freeze` was called, like TorchRL's ``VecNormV2``: a ``TransformedEnv`` puts its
      transforms in eval mode, which would otherwise stop them silently (TorchRL's ``RNDTransform``
      needs ``env.train()``). Offline (``forward``) they advance in training mode and when not
      frozen, as for any module; :meth:`freeze` / :meth:`unfreeze` fix them for evaluation;
    - ``forward(batch)`` scores a collected batch (time last: ``[T]`` or ``[N, T]``) offline, with the
      weight of step ``env_steps + t`` at time index ``t``. Use either the env transform or
      ``forward``, not both (the bonus would be added twice).

    Args:
        target_network, predictor_network, in_keys, out_keys, normalize_obs, normalize_reward,
            obs_clip, reward_clip: as in TorchRL (``in_keys`` are read from the step's output).
        error: ``"l2"`` or ``"mse"``.
        add_to_reward: add the weighted bonus to ``reward_key``.
        reward_key: reward key inside the step's output (default ``"reward"``).
        weight, final_weight, weight_schedule, initial_step, final_step: the schedule.
        control_dt: the env's control timestep (``env.control_dt``; 1.0 leaves the weight unscaled).
        lr: Adam learning rate of the predictor (default 1e-3).
        update_fraction: fraction of each update batch used by ``RNDLoss`` (1.0: all, TorchRL's default 0.25).
        max_grad_norm: gradient clipping in :meth:`update` (``None``: none).

    Example:
        >>> import torch
        >>> from torch import nn
        >>> from tensordict import TensorDict
        >>> rnd = RNDTransform(nn.Linear(3, 8), nn.Linear(3, 8), weight=0.5, control_dt=0.03)
        >>> batch = TensorDict({"next": {"observation": torch.randn(2, 4, 3), "reward": torch.zeros(2, 4, 1)}}, [2, 4])
        >>> batch = rnd(batch)
        >>> batch["next", "intrinsic_reward"].shape
        torch.Size([2, 4, 1])
        >>> loss = rnd.update(batch)
    """

    def __init__(
        self,
        target_network: nn.Module,
        predictor_network: nn.Module,
        in_keys: Sequence[NestedKey] | None = None,
        out_keys: Sequence[NestedKey] | None = None,
        normalize_obs: bool = True,
        normalize_reward: bool = True,
        obs_clip: float = 5.0,
        reward_clip: float = 5.0,
        *,
        error: str = "l2",
        add_to_reward: bool = True,
        reward_key: NestedKey = "reward",
        weight: float = 1.0,
        final_weight: float | None = None,
        weight_schedule: str = "constant",
        initial_step: int = 0,
        final_step: int = 0,
        control_dt: float = 1.0,
        lr: float = 1e-3,
        update_fraction: float = 1.0,
        max_grad_norm: float | None = None,
    ):
        super().__init__(
            target_network,
            predictor_network,
            in_keys=None if in_keys is None else list(in_keys),
            out_keys=None if out_keys is None else list(out_keys),
            normalize_obs=normalize_obs,
            normalize_reward=normalize_reward,
            obs_clip=obs_clip,
            reward_clip=reward_clip,
        )
        if error not in ERRORS:
            raise ValueError(f"unknown RND error {error!r}; valid options are {ERRORS}")
        if weight_schedule not in WEIGHT_SCHEDULES:
            raise ValueError(f"unknown weight_schedule {weight_schedule!r}; valid options are {WEIGHT_SCHEDULES}")
        if weight_schedule == "linear" and final_step <= initial_step:
            raise ValueError(f"linear weight_schedule needs final_step > initial_step, got {initial_step}, {final_step}")
        if control_dt <= 0:
            raise ValueError(f"control_dt must be positive, got {control_dt}")
        self.error = error
        self.add_to_reward = add_to_reward
        self.reward_key = reward_key
        self.weight_schedule = weight_schedule
        self.initial_step, self.final_step = int(initial_step), int(final_step)
        self.register_buffer("weight", torch.tensor(float(weight)))
        self.register_buffer("final_weight", torch.tensor(float(weight if final_weight is None else final_weight)))
        self.register_buffer("control_dt", torch.tensor(float(control_dt)))
        self.register_buffer("env_steps", torch.zeros((), dtype=torch.long))
        self.max_grad_norm = max_grad_norm
        self.frozen = False
        self.optimizer = torch.optim.Adam(self.predictor_network.parameters(), lr=lr)
        # Not registered as a submodule: it shares the networks and obs_rms, which this module owns.
        self.__dict__["loss_module"] = RNDLoss(
            self.predictor_network, self.target_network, obs_clip=obs_clip, update_fraction=update_fraction
        )
        self.loss_module.set_keys(observation=("next", "_rnd_state"))

    def freeze(self) -> RNDTransform:
        """Stop the running statistics and the weight schedule (evaluation); returns ``self``."""
        self.frozen = True
        return self

    def unfreeze(self) -> RNDTransform:
        """Let the statistics and the schedule advance again; returns ``self``."""
        self.frozen = False
        return self

    def weight_at(self, step: torch.Tensor | int) -> torch.Tensor:
        """The scheduled weight (without ``control_dt``) at env step(s) ``step``."""
        step = torch.as_tensor(step, device=self.weight.device)
        w0, w1 = self.weight, self.final_weight
        if self.weight_schedule == "constant":
            return w0.expand(step.shape).clone()
        if self.weight_schedule == "step":
            return torch.where(step < self.final_step, w0, w1)
        frac = ((step - self.initial_step).float() / (self.final_step - self.initial_step)).clamp(0.0, 1.0)
        return w0 + (w1 - w0) * frac

    def rnd_state(self, td: TensorDictBase) -> torch.Tensor:
        """The RND input: the ``in_keys`` of ``td`` flattened past its batch dims and concatenated."""
        parts = []
        for key in self.in_keys:
            x = td.get(key, None)
            if x is None:
                raise KeyError(f"RNDTransform: in_key {key!r} not found in {list(td.keys(True, True))}")
            parts.append(x.float().reshape(*td.batch_size, -1))
        return torch.cat(parts, dim=-1)

    def intrinsic_reward(self, state: torch.Tensor, update: bool | None = None) -> torch.Tensor:
        """``r_int`` ``[..., 1]`` of RND states ``[..., S]``; ``update`` the running statistics
        (default: in training mode, when not frozen)."""
        if update is None:
            update = self.training and not self.frozen
        self._maybe_init_rms(state)
        if self._obs_rms is not None:
            if update:
                self._obs_rms.update(state)
            state = self._obs_rms.normalize(state).clamp(-self.obs_clip, self.obs_clip)
        with torch.no_grad():
            err = self.predictor_network(state) - self.target_network(state)
        if self.error == "l2":
            intrinsic = err.norm(dim=-1, keepdim=True)
        else:
            intrinsic = err.pow(2).mean(dim=-1, keepdim=True)
        if self._reward_rms is not None:
            if update:
                self._reward_rms.update(intrinsic)
            intrinsic = (intrinsic / self._reward_rms.var.clamp_min(1e-8).sqrt()).clamp(
                -self.reward_clip, self.reward_clip
            )
        return intrinsic

    def _write(self, next_td: TensorDictBase, intrinsic: torch.Tensor, weight: torch.Tensor) -> None:
        next_td.set(self.out_keys[0], intrinsic)
        if self.add_to_reward:
            reward = next_td.get(self.reward_key, None)
            if reward is None:
                raise KeyError(f"RNDTransform: reward key {self.reward_key!r} not found (add_to_reward=True)")
            bonus = (weight * self.control_dt).to(reward.dtype) * intrinsic.to(reward.dtype)
            next_td.set(self.reward_key, reward + bonus.reshape(reward.shape))

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        # an env keeps its transforms in eval mode: here only freeze() stops the statistics and schedule
        update = not self.frozen
        intrinsic = self.intrinsic_reward(self.rnd_state(next_tensordict), update=update)
        self._write(next_tensordict, intrinsic, self.weight_at(self.env_steps))
        if update:
            self.env_steps += 1
        return next_tensordict

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if tensordict.batch_dims == 0:
            raise ValueError("RNDTransform.forward expects a batch with a time dimension ([T] or [N, T])")
        next_td = tensordict.get("next")
        intrinsic = self.intrinsic_reward(self.rnd_state(next_td))
        steps = tensordict.batch_size[-1]
        weight = self.weight_at(self.env_steps + torch.arange(steps, device=self.env_steps.device))
        self._write(next_td, intrinsic, weight.reshape(steps, 1))
        tensordict.set("next", next_td)
        if self.training and not self.frozen:
            self.env_steps += steps
        return tensordict

    def loss(self, tensordict: TensorDictBase) -> torch.Tensor:
        """The predictor's MSE (TorchRL ``RNDLoss``) on the ``("next", in_key)`` states of a batch."""
        state = self.rnd_state(tensordict.get("next"))
        self._maybe_init_rms(state)
        self.loss_module.obs_rms = self._obs_rms
        batch = TensorDict({("next", "_rnd_state"): state}, batch_size=state.shape[:-1])
        return self.loss_module(batch)["loss_predictor"]

    def update(self, tensordict: TensorDictBase) -> torch.Tensor:
        """One optimizer step of the predictor on a batch; returns the (detached) loss before the step."""
        self.optimizer.zero_grad(set_to_none=True)
        loss = self.loss(tensordict)
        loss.backward()
        if self.max_grad_norm is not None:
            nn.utils.clip_grad_norm_(self.predictor_network.parameters(), self.max_grad_norm)
        self.optimizer.step()
        return loss.detach()
