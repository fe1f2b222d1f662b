"""ReuseValueGAE: TorchRL's GAE with the critic run once per distinct observation."""
from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import skip_existing
from tensordict.utils import NestedKey
from torchrl.objectives.value import GAE

__all__ = ["ReuseValueGAE"]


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
    recurrent ``is_init`` inputs, missing next inputs) runs GAE's own evaluation. Arguments and
    keys are GAE's.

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
