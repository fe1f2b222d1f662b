"""Synthetic stand-ins for the transform tests (no MuJoCo): a tiny batched TorchRL env with AMP features."""
import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs import EnvBase

torch.set_num_threads(1)

RESET_VALUE = 100.0


class ToyAMPEnv(EnvBase):
    """``n`` 1-step-integrator agents: ``x <- x + 1 + action``; episode ``i`` lasts ``2 + i`` steps.

    ``observation`` and ``amp_observation`` are ``x`` (``[n, F]``); reset jumps ``x`` by ``RESET_VALUE``,
    far from any step's change, so a pair spanning a reset is unmistakable. Reward ``-mean(x) / 100``.
    """

    def __init__(self, n: int = 3, feature_dim: int = 2):
        super().__init__(batch_size=[n])
        self.n, self.feature_dim = n, feature_dim
        self.observation_spec = Composite(
            observation=Unbounded((n, feature_dim)), amp_observation=Unbounded((n, feature_dim)), shape=(n,)
        )
        self.action_spec = Bounded(-1.0, 1.0, (n, feature_dim))
        self.reward_spec = Unbounded((n, 1))
        self.lengths = 2 + torch.arange(n)
        self.x = torch.zeros(n, feature_dim)
        self.t = torch.zeros(n, dtype=torch.long)

    def _obs(self):
        return {"observation": self.x.clone(), "amp_observation": self.x.clone()}

    def _reset(self, tensordict=None):
        mask = torch.ones(self.n, dtype=torch.bool)
        if tensordict is not None and "_reset" in tensordict.keys():
            mask = tensordict.get("_reset").reshape(self.n)
        self.x = torch.where(mask[:, None], self.x + RESET_VALUE, self.x)
        self.t = torch.where(mask, torch.zeros_like(self.t), self.t)
        done = torch.zeros(self.n, 1, dtype=torch.bool)
        return TensorDict({**self._obs(), "done": done, "terminated": done.clone()}, batch_size=self.batch_size)

    def _step(self, tensordict):
        self.x = self.x + 1.0 + tensordict.get("action")
        self.t = self.t + 1
        done = (self.t >= self.lengths)[:, None]
        reward = -self.x.mean(-1, keepdim=True) / 100.0
        return TensorDict(
            {**self._obs(), "reward": reward, "done": done, "terminated": done.clone()}, batch_size=self.batch_size
        )

    def _set_seed(self, seed):
        return seed


@pytest.fixture
def toy_env():
    return ToyAMPEnv()


def collector_like_batch(n: int = 4, steps: int = 6, feature_dim: int = 3, done_at: int = 2, seed: int = 0):
    """A ``[n, steps]`` batch laid out like a collector's output, with a reset after step ``done_at``.

    Within an episode ``phi(s_{t+1}) = phi(s_t) + 0.1``; the step after ``done_at`` starts from a far
    reset state (``+50``), so ``amp_observation[t + 1] != ("next", "amp_observation")[t]`` at the done step.
    """
    g = torch.Generator().manual_seed(seed)
    phi = torch.zeros(n, steps + 1, feature_dim)
    phi[:, 0] = torch.randn(n, feature_dim, generator=g)
    nxt = torch.zeros(n, steps, feature_dim)
    done = torch.zeros(n, steps, 1, dtype=torch.bool)
    for t in range(steps):
        nxt[:, t] = phi[:, t] + 0.1
        if t == done_at:
            done[:, t] = True
            phi[:, t + 1] = 50.0 + torch.randn(n, feature_dim, generator=g)
        else:
            phi[:, t + 1] = nxt[:, t]
    return TensorDict(
        {
            "amp_observation": phi[:, :steps],
            "observation": phi[:, :steps].clone(),
            "next": {
                "amp_observation": nxt,
                "observation": nxt.clone(),
                "reward": torch.randn(n, steps, 1, generator=g),
                "done": done,
                "terminated": done.clone(),
                "truncated": torch.zeros_like(done),
            },
        },
        batch_size=[n, steps],
    )


@pytest.fixture
def make_batch():
    return collector_like_batch
