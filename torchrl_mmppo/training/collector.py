"""The trainer's collection without per-step host reads on a device: TorchRL's ``Collector`` and env,
with the automatic reset done by mask.

On a GPU every read of a device value by the host (``bool(t)``, ``.item()``) waits for the queued
work, so a collection step that reads one cannot be queued ahead. TorchRL's collection loop reads,
per step: ``EnvBase.maybe_reset``'s ``if any_done`` (twice: in ``any_done`` and in ``maybe_reset``),
the collector's trajectory-id update (``traj_sop.any()``, three ``.item()`` per reset) and, on a reset,
``_reset_check_done`` (``done.any()`` per done key) and ``_update_during_reset`` (``reset.all()``).
Here:

- :class:`MaskedAutoResetEnv` wraps the trainer's env for the collector. Where the env's task is
  ``sync_free`` (every device but the CPU; ``MimicTask.sync_free``) it resets on every step with
  ``_reset = done`` (the env's masked reset draws starts for all envs and keeps the others), merges
  with ``torch.where`` (the masked branch of TorchRL's ``_update_during_reset``) and defers TorchRL's
  "done after reset" check to a device flag that :meth:`MaskedAutoResetEnv.check_resets` reads once
  per collected batch. Elsewhere (the CPU) it is TorchRL's env, unchanged.
- :func:`make_collector` builds the ``Collector`` with ``track_traj_ids=False`` (nothing reads the
  trajectory ids) and checks the deferred flag after each batch.

The observation normaliser's per-step read and its statistics on an all-False reset are handled in
:class:`~torchrl_mmppo.transforms.normalize.ObservationNormalizer`.
"""
from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torchrl.collectors import Collector
from torchrl.envs import TransformedEnv

__all__ = ["MaskedAutoResetEnv", "make_collector"]


class MaskedAutoResetEnv(TransformedEnv):
    """``TransformedEnv(env)`` (no transform of its own) whose automatic reset reads nothing back on a device.

    Example:
        >>> from torchrl_mmppo.training.config import make_config
        >>> from torchrl_mmppo.training.components import make_env
        >>> env = MaskedAutoResetEnv(make_env(make_config("smoke").stage1, seed=0, num_envs=2))  # doctest: +SKIP
        >>> env.masked                                                       # the CPU: TorchRL's path  # doctest: +SKIP
        False
    """

    def __init__(self, env: TransformedEnv):  # noqa: D107
        super().__init__(env)
        self._done_after_reset = None  # a device bool: some env was done right after its reset
        self._masked = None

    @property
    def masked(self) -> bool:
        """Reset by mask on every step: by default where the env's task reads nothing back (``sync_free``);
        settable (tests compare both paths)."""
        if self._masked is not None:
            return self._masked
        task = getattr(self.base_env.base_env, "task", None)
        return bool(getattr(task, "sync_free", False))

    @masked.setter
    def masked(self, value: bool | None) -> None:
        self._masked = value

    def any_done(self, tensordict: TensorDictBase) -> bool:
        if not self.masked:
            return super().any_done(tensordict)
        tensordict.set("_reset", tensordict.get("done").clone())  # maybe_reset then resets, by this mask
        return True

    def _reset_proc_data(self, tensordict, tensordict_reset):
        if not self.masked or tensordict is None or "_reset" not in tensordict.keys():
            return super()._reset_proc_data(tensordict, tensordict_reset)
        reset = tensordict.pop("_reset")
        bad = torch.zeros((), dtype=torch.bool, device=reset.device)
        for key in self.done_keys:  # TorchRL's _reset_check_done, kept on the device
            bad = bad | (tensordict_reset.get(key) & reset).any()
        self._done_after_reset = bad if self._done_after_reset is None else self._done_after_reset | bad
        keep = ~reset.reshape(tensordict.shape)
        return tensordict.where(keep, other=tensordict_reset.exclude("_reset"), out=tensordict, pad=0,
                                update_batch_size=True)

    def check_resets(self) -> None:
        """Raise TorchRL's error if an env was done right after a reset since the last call (one host read)."""
        bad, self._done_after_reset = self._done_after_reset, None
        if bad is not None and bool(bad):
            raise RuntimeError("an env's done entry was True right after its reset (masked auto-reset)")


class _Collector(Collector):
    """TorchRL's collector; after each batch, the env's deferred reset check (once per batch)."""

    def rollout(self) -> TensorDictBase:
        batch = super().rollout()
        self.env.check_resets()
        return batch


def make_collector(env: TransformedEnv, policy, *, frames_per_batch: int, policy_device, env_device) -> Collector:
    """The trainer's collector: ``env`` wrapped in :class:`MaskedAutoResetEnv`, no trajectory ids,
    batches stored on the policy's device."""
    return _Collector(
        MaskedAutoResetEnv(env),
        policy,
        frames_per_batch=frames_per_batch,
        total_frames=-1,
        policy_device=policy_device,
        storing_device=policy_device,
        env_device=env_device,
        auto_register_policy_transforms=False,
        track_traj_ids=False,  # nothing reads them; tracking them reads traj_sop.any() every step
    )
