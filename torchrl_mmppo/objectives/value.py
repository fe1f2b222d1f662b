"""ReuseValueGAE: TorchRL's GAE with the critic run once per distinct observation; checks of what a
value estimator is given (:func:`missing_next_entries`, :func:`time_breaks`)."""
from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import skip_existing
from tensordict.utils import NestedKey
from torchrl.objectives.value import GAE

__all__ = ["ReuseValueGAE", "missing_next_entries", "time_breaks"]


def _under_next(key: NestedKey) -> tuple:
    return ("next", *key) if isinstance(key, tuple) else ("next", key)


def missing_next_entries(estimator, tensordict: TensorDictBase) -> list[tuple]:
    """The ``("next", ...)`` entries a TorchRL value estimator reads that ``tensordict`` lacks.

    Those are the next reward and done flag (``estimator.tensor_keys``) and the next inputs of its value
    network; TorchRL reads them without checking and fails with ``AttributeError: 'NoneType' object has
    no attribute ...`` when one is absent. (``terminated`` is not listed: TorchRL falls back to ``done``.)

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> critic = TensorDictModule(torch.nn.Linear(3, 1), in_keys=["obs"], out_keys=["state_value"])
        >>> gae = GAE(gamma=0.9, lmbda=0.95, value_network=critic)
        >>> missing_next_entries(gae, TensorDict({"obs": torch.zeros(4, 3)}, [4]))
        [('next', 'reward'), ('next', 'done'), ('next', 'obs')]
    """
    keys = estimator.tensor_keys
    needed = [_under_next(keys.reward), _under_next(keys.done)]
    needed += [_under_next(k) for k in getattr(estimator.value_network, "in_keys", None) or []]
    return [k for k in needed if tensordict.get(k, None) is None]


def time_breaks(estimator, tensordict: TensorDictBase) -> tuple[int, int]:
    """``(breaks, steps)``: of the ``steps`` not-done steps ``t`` before the last one along the estimator's
    time dimension, how many have a next observation that is not the observation of step ``t + 1``.

    In a rollout (a collector's ``[N, T]`` batch) ``("next", obs)[t]`` *is* ``obs[t + 1]`` unless step
    ``t`` ended its episode, so ``breaks`` is 0; a shuffled mini-batch, or rollouts of several envs
    concatenated along time, break that, and a recursive estimator (GAE, TD(lambda)) then mixes steps of
    unrelated trajectories. Compares the value network's inputs exactly; ``(0, 0)`` when they are missing.

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> critic = TensorDictModule(torch.nn.Linear(1, 1), in_keys=["obs"], out_keys=["state_value"])
        >>> gae = GAE(gamma=0.9, lmbda=0.95, value_network=critic)
        >>> obs = torch.arange(5.0).reshape(5, 1)
        >>> td = TensorDict({"obs": obs[:4], "next": {"obs": obs[1:], "done": torch.zeros(4, 1, dtype=torch.bool)}}, [4])
        >>> time_breaks(gae, td), time_breaks(gae, td[torch.tensor([2, 0, 3, 1])])
        ((0, 3), (3, 3))
    """
    in_keys = list(getattr(estimator.value_network, "in_keys", None) or [])
    done = tensordict.get(_under_next(estimator.tensor_keys.done), None)
    if not in_keys or done is None or tensordict.batch_dims == 0:
        return 0, 0
    time_dim = estimator._get_time_dim(None, tensordict)
    steps = tensordict.shape[time_dim]
    if steps < 2:
        return 0, 0
    same = torch.ones(tensordict.narrow(time_dim, 0, steps - 1).shape, dtype=torch.bool, device=tensordict.device)
    for key in in_keys:
        now, nxt = tensordict.get(key, None), tensordict.get(_under_next(key), None)
        if now is None or nxt is None or now.shape != nxt.shape:
            return 0, 0
        eq = nxt.narrow(time_dim, 0, steps - 1) == now.narrow(time_dim, 1, steps - 1)
        same &= eq.flatten(tensordict.batch_dims).all(-1) if eq.ndim > tensordict.batch_dims else eq
    going_on = ~done.reshape(tensordict.shape).narrow(time_dim, 0, steps - 1)
    return int((going_on & ~same).sum()), int(going_on.sum())


def _reads_stored_value(value_key: NestedKey) -> bool:
    mode = skip_existing()
    return mode is True or (isinstance(mode, list) and value_key in mode)


class ReuseValueGAE(GAE):
    """TorchRL's :class:`~torchrl.objectives.value.GAE`, evaluating the critic once per observation.

    TorchRL's GAE runs the value network on every observation and on every next observation of the
    rollout, ``2 N`` rows. In a collector's rollout ``("next", obs)[t]`` *is* ``obs[t + 1]``
    except after a reset and at the last step. This subclass compares the two (exactly, on every
    in_key of the value network), runs the network once on the observations plus the next
    observations that differ (about ``N + num_envs`` rows), and takes ``value[t + 1]`` as the next
    value everywhere else. Same network, same inputs: the advantages and value targets are GAE's.

    With ``skip_existing=True`` (TorchRL's flag: "do not recompute what the input holds") and the
    value key already in the input, e.g. written by the critic in the collector's policy, the
    stored values are read and only the differing next observations are evaluated, as rsl_rl does
    with the values stored at collection. The stored values must come from the current critic.

    Any case this shortcut does not cover (functional ``params``, ``shifted=True``, value chunking,
    recurrent ``is_init`` inputs) runs GAE's own evaluation. Arguments and keys are GAE's. A batch
    without the ``("next", ...)`` entries GAE reads raises ``KeyError`` naming them
    (:func:`missing_next_entries`), where TorchRL's GAE fails on a ``None``.

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> from torchrl.objectives.value import GAE
        >>> critic = TensorDictModule(torch.nn.Linear(3, 1), in_keys=["obs"], out_keys=["state_value"])
        >>> obs = torch.randn(2, 6, 3)
        >>> next_obs = torch.cat([obs[:, 1:], torch.randn(2, 1, 3)], 1)  # obs[t + 1], then the last one
        >>> done = torch.zeros(2, 6, 1, dtype=torch.bool)
        >>> td = TensorDict({"obs": obs, "next": {"obs": next_obs, "reward": torch.randn(2, 6, 1),
        ...     "done": done, "terminated": done}}, [2, 6])
        >>> ours = ReuseValueGAE(gamma=0.9, lmbda=0.95, value_network=critic)(td.clone())
        >>> theirs = GAE(gamma=0.9, lmbda=0.95, value_network=critic)(td.clone())
        >>> torch.allclose(ours["advantage"], theirs["advantage"], atol=1e-6)
        True
    """

    def forward(self, tensordict=None, **kwargs):
        if tensordict is not None:
            missing = missing_next_entries(self, tensordict)
            if missing:
                raise KeyError(
                    f"ReuseValueGAE: the batch lacks {missing}: GAE needs each step's next reward, done flag and "
                    "next observation; pass a rollout as a collector returns it (with its 'next' entries)"
                )
        return super().forward(tensordict, **kwargs)

    def _call_value_nets(self, data: TensorDictBase, params, next_params, single_call: bool,
                         value_key: NestedKey, detach_next: bool, vmap_randomness: str = "error", *,
                         value_net=None):
        net = self.value_network if value_net is None else value_net
        fallback = (
            params is not None or next_params is not None or single_call
            or self.value_chunk_size is not None or self.num_chunks is not None
        )
        in_keys = list(net.in_keys)
        nxt = data.get("next", None)
        if not fallback:
            fallback = nxt is None or "is_init" in data.keys() or any(
                data.get(k, None) is None or nxt.get(k, None) is None for k in in_keys
            )
        if fallback:
            return super()._call_value_nets(data, params, next_params, single_call, value_key, detach_next,
                                            vmap_randomness, value_net=value_net)
        time_dim = self._get_time_dim(None, data)
        batch_dims = data.batch_dims
        T = data.shape[time_dim]
        # reuse[..., t]: the next observation of step t is the observation of step t + 1
        reuse = torch.zeros(data.shape, dtype=torch.bool, device=data.device)
        if T > 1:
            same = torch.ones_like(reuse.narrow(time_dim, 0, T - 1))
            for key in in_keys:
                eq = nxt.get(key).narrow(time_dim, 0, T - 1) == data.get(key).narrow(time_dim, 1, T - 1)
                same &= eq.flatten(batch_dims).all(-1) if eq.ndim > batch_dims else eq
            reuse.narrow(time_dim, 0, T - 1).copy_(same)
        fresh = ~reuse.reshape(-1)
        # GAE's NaN rule (a NaN next entry takes the observation's value) on the evaluated rows only:
        # a reused row equals the next step's observation, so it holds no NaN
        next_rows = nxt.select(*in_keys).reshape(-1)[fresh]
        root_rows = data.select(*in_keys).reshape(-1)[fresh]
        for key in in_keys:
            value = next_rows.get(key)
            if value.is_floating_point():
                next_rows.set(key, torch.where(torch.isnan(value), root_rows.get(key), value))

        stored = data.get(value_key, None) if _reads_stored_value(value_key) else None
        if stored is not None:
            value = stored
            fresh_values = net(next_rows).get(value_key)
        else:
            rows = data.select(*in_keys).reshape(-1)
            out = net(torch.cat([rows, next_rows], 0)).get(value_key)
            value = out[: rows.shape[0]].reshape(*data.shape, *out.shape[1:])
            fresh_values = out[rows.shape[0]:]
        shifted = torch.cat([value.narrow(time_dim, 1, T - 1), value.narrow(time_dim, T - 1, 1)], time_dim)
        next_value = shifted.reshape(-1, *value.shape[batch_dims:]).clone()
        next_value[fresh] = fresh_values.to(next_value.dtype)
        next_value = next_value.reshape(value.shape)
        data.set(value_key, value)
        data.set(("next", value_key), next_value)
        if detach_next:
            next_value = next_value.detach()
        return value, next_value, None
