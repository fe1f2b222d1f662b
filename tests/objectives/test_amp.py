import math

import pytest
import torch
from tensordict import TensorDict
from torch import nn

from torchrl_mmppo.modules import Discriminator
from torchrl_mmppo.objectives import AMPLoss, style_reward
from torchrl_mmppo.objectives.amp import discriminator_loss, gradient_penalty

torch.set_num_threads(1)
F_DIM = 3


def amp_batch(b=16, seed=0, policy_scale=1.0, expert_shift=0.0):
    g = torch.Generator().manual_seed(seed)
    r = lambda: torch.randn(b, F_DIM, generator=g)  # noqa: E731
    return TensorDict(
        {
            "amp_observation": policy_scale * r(),
            ("next", "amp_observation"): policy_scale * r(),
            ("expert", "amp_observation"): r() + expert_shift,
            ("expert", "next_amp_observation"): r() + expert_shift,
        },
        [b],
    )


def linear_discriminator(normalize=False, seed=0):
    torch.manual_seed(seed)
    disc = Discriminator(F_DIM, hidden=(), normalize=normalize)
    assert isinstance(disc.mlp[0], nn.Linear) and len(disc.mlp) == 1
    return disc


def linear_logits(disc, phi, phi1):
    lin = disc.mlp[0]
    return torch.cat([disc.normalize(phi), disc.normalize(phi1)], -1) @ lin.weight.T + lin.bias


class QuadraticMLP(nn.Module):
    """``D(x) = 0.5 * a * ||x||^2``: its input gradient ``a x`` depends on the input, unlike a linear D."""

    def __init__(self):
        super().__init__()
        self.a = nn.Parameter(torch.tensor(1.0))

    def forward(self, x):
        return 0.5 * self.a * x.pow(2).sum(-1, keepdim=True)


# --- style reward ----------------------------------------------------------------------------------


def test_style_reward_lsgan_formula():
    d = torch.tensor([-3.0, -1.0, 0.0, 0.5, 1.0, 2.0, 3.0, 5.0])
    expected = torch.tensor([max(0.0, 1 - 0.25 * (x - 1) ** 2) for x in d.tolist()])
    torch.testing.assert_close(style_reward(d, "lsgan"), expected)
    assert style_reward(torch.tensor([1.0]), "lsgan").item() == 1.0
    assert style_reward(torch.tensor([-1.0]), "lsgan").item() == 0.0


def test_style_reward_bce_formula():
    d = torch.tensor([-4.0, 0.0, 2.0, 20.0])
    expected = torch.tensor([-math.log(max(1 - 1 / (1 + math.exp(-x)), 1e-4)) for x in d.tolist()])
    torch.testing.assert_close(style_reward(d, "bce"), expected)
    assert style_reward(torch.tensor([0.0]), "bce").item() == pytest.approx(math.log(2.0))
    assert style_reward(torch.tensor([50.0]), "bce").item() == pytest.approx(-math.log(1e-4))


def test_style_reward_carries_no_gradient():
    d = torch.randn(4, requires_grad=True)
    assert not style_reward(d).requires_grad


def test_unknown_loss_type_lists_options():
    with pytest.raises(ValueError, match="lsgan.*bce"):
        style_reward(torch.zeros(1), "wgan")
    with pytest.raises(ValueError, match="lsgan.*bce"):
        AMPLoss(linear_discriminator(), loss_type="wgan")


# --- discriminator loss ----------------------------------------------------------------------------


@pytest.mark.parametrize("loss_type", ["lsgan", "bce"])
def test_loss_matches_formula_by_hand(loss_type):
    disc = linear_discriminator()
    loss = AMPLoss(disc, loss_type=loss_type, gradient_penalty_coeff=0.0)
    td = amp_batch()
    out = loss(td)
    with torch.no_grad():
        de = linear_logits(disc, td["expert", "amp_observation"], td["expert", "next_amp_observation"]).squeeze(-1)
        dp = linear_logits(disc, td["amp_observation"], td["next", "amp_observation"]).squeeze(-1)
    if loss_type == "lsgan":
        expected = 0.5 * (sum((x - 1) ** 2 for x in de.tolist()) / len(de) + sum((x + 1) ** 2 for x in dp.tolist()) / len(dp))
    else:
        softplus = lambda x: math.log1p(math.exp(x))  # noqa: E731
        expected = 0.5 * (sum(softplus(-x) for x in de.tolist()) / len(de) + sum(softplus(x) for x in dp.tolist()) / len(dp))
    assert out["loss_discriminator"].item() == pytest.approx(expected, rel=1e-5)
    assert out["loss_gradient_penalty"].item() == 0.0
    assert out["d_expert"].item() == pytest.approx(de.mean().item(), rel=1e-5)
    assert out["d_policy"].item() == pytest.approx(dp.mean().item(), rel=1e-5)
    assert out["expert_accuracy"].item() == pytest.approx((de > 0).float().mean().item())
    assert out["policy_accuracy"].item() == pytest.approx((dp < 0).float().mean().item())
    for key in ("expert_accuracy", "policy_accuracy", "d_expert", "d_policy"):
        assert not out[key].requires_grad


def test_lsgan_loss_is_zero_at_targets():
    assert discriminator_loss(torch.ones(4, 1), -torch.ones(6, 1), "lsgan").item() == 0.0
    assert discriminator_loss(-torch.ones(4, 1), torch.ones(6, 1), "lsgan").item() == pytest.approx(4.0)


def test_default_gradient_penalty_weights():
    assert AMPLoss(linear_discriminator()).gradient_penalty_coeff.item() == 10.0
    assert AMPLoss(linear_discriminator(), loss_type="bce").gradient_penalty_coeff.item() == 5.0
    assert AMPLoss(linear_discriminator(), gradient_penalty_coeff=2.5).gradient_penalty_coeff.item() == 2.5
    with pytest.raises(ValueError, match="gradient_penalty_coeff"):
        AMPLoss(linear_discriminator(), gradient_penalty_coeff=-1.0)


# --- gradient penalty ------------------------------------------------------------------------------


def test_gradient_penalty_on_linear_discriminator_is_w_squared():
    disc = linear_discriminator()
    loss = AMPLoss(disc, gradient_penalty_coeff=10.0)
    out = loss(amp_batch())
    w = disc.mlp[0].weight.detach()
    assert out["loss_gradient_penalty"].item() == pytest.approx(10.0 * w.pow(2).sum().item(), rel=1e-5)


def test_gradient_penalty_is_taken_on_the_normalised_input():
    """Documented choice: the penalty differentiates D with respect to its normalised input pair."""
    disc = linear_discriminator(normalize=True)
    disc.update_normalizer(torch.randn(200, F_DIM) * torch.tensor([0.1, 3.0, 10.0]) + 5.0)
    loss = AMPLoss(disc, gradient_penalty_coeff=1.0, update_normalizer=False)
    w = disc.mlp[0].weight.detach()
    assert loss(amp_batch())["loss_gradient_penalty"].item() == pytest.approx(w.pow(2).sum().item(), rel=1e-5)
    # The same function composed with the normaliser gives the raw-input penalty, scaled by 1/std.
    std = disc.normalizer.var.sqrt().repeat(2)
    raw = torch.randn(8, 2 * F_DIM)
    penalty, _ = gradient_penalty(
        lambda x: disc.logits(torch.cat([disc.normalize(x[:, :F_DIM]), disc.normalize(x[:, F_DIM:])], -1)), raw
    )
    assert penalty.item() == pytest.approx((w / std).pow(2).sum().item(), rel=1e-5)


def test_gradient_penalty_sees_expert_pairs_only():
    """Regression (spec 9 item 6): with D = 0.5||x||^2 the penalty is mean ||x_expert||^2, never a policy/mixed value."""
    disc = Discriminator(F_DIM, hidden=(), normalize=False)
    disc.mlp = QuadraticMLP()
    loss = AMPLoss(disc, gradient_penalty_coeff=1.0)
    td = amp_batch(policy_scale=10.0)
    out = loss(td)
    expert = torch.cat([td["expert", "amp_observation"], td["expert", "next_amp_observation"]], -1)
    policy = torch.cat([td["amp_observation"], td["next", "amp_observation"]], -1)
    mixed = torch.cat([td["amp_observation"], td["expert", "next_amp_observation"]], -1)
    on_expert = expert.pow(2).sum(-1).mean().item()
    assert out["loss_gradient_penalty"].item() == pytest.approx(on_expert, rel=1e-5)
    assert policy.pow(2).sum(-1).mean().item() > 10 * on_expert
    assert mixed.pow(2).sum(-1).mean().item() > 10 * on_expert
    td_changed = td.clone()
    td_changed["amp_observation"] = td["amp_observation"] * 3
    assert loss(td_changed)["loss_gradient_penalty"].item() == pytest.approx(on_expert, rel=1e-5)


def test_gradient_penalty_trains_the_discriminator():
    disc = linear_discriminator()
    loss = AMPLoss(disc, gradient_penalty_coeff=3.0)
    loss(amp_batch())["loss_gradient_penalty"].backward()
    torch.testing.assert_close(disc.mlp[0].weight.grad, 2 * 3.0 * disc.mlp[0].weight.detach())


def test_gradient_penalty_is_fp32_under_autocast():
    torch.manual_seed(0)
    disc = Discriminator(F_DIM, hidden=(16,), normalize=False)
    loss = AMPLoss(disc, update_normalizer=False)
    td = amp_batch()
    ref = loss(td)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = loss(td)
    assert out["loss_gradient_penalty"].dtype == torch.float32
    assert out["loss_discriminator"].dtype == torch.float32
    torch.testing.assert_close(out["loss_gradient_penalty"], ref["loss_gradient_penalty"])
    torch.testing.assert_close(out["loss_discriminator"], ref["loss_discriminator"])


# --- module behaviour ------------------------------------------------------------------------------


def test_training_updates_shared_normaliser_with_both_sources():
    disc = Discriminator(F_DIM, hidden=(4,))
    loss = AMPLoss(disc)
    td = amp_batch(expert_shift=5.0)
    loss(td)
    feats = torch.cat([td[k] for k in AMPLoss.default_keys().__dict__.values()])
    torch.testing.assert_close(disc.normalizer.mean, feats.mean(0), atol=1e-4, rtol=1e-4)
    before = disc.normalizer.mean.clone()
    loss.eval()
    loss(amp_batch(seed=3, expert_shift=-5.0))
    torch.testing.assert_close(disc.normalizer.mean, before, rtol=0, atol=0)


def test_set_keys_renames_every_key():
    disc = linear_discriminator()
    loss = AMPLoss(disc, update_normalizer=False)
    td = amp_batch()
    ref = loss(td)
    names = {
        "policy_observation": "p0",
        "policy_next_observation": ("pol", "p1"),
        "expert_observation": "e0",
        "expert_next_observation": ("exp", "e1"),
    }
    renamed = TensorDict({names[n]: td[k] for n, k in AMPLoss.default_keys().__dict__.items()}, td.batch_size)
    loss.set_keys(**names)
    assert set(loss.in_keys) == set(names.values())
    torch.testing.assert_close(loss(renamed)["loss_discriminator"], ref["loss_discriminator"])
    with pytest.raises(KeyError, match="'p0'.*policy_observation"):
        loss(td)
    with pytest.raises(ValueError, match="not an accepted tensordict key"):
        loss.set_keys(observation="x")


def test_gradients_reach_only_the_discriminator():
    torch.manual_seed(0)
    disc = Discriminator(F_DIM, hidden=(8,))
    other = nn.Linear(2, 2)
    out = AMPLoss(disc)(amp_batch())
    (out["loss_discriminator"] + out["loss_gradient_penalty"]).backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in disc.parameters())
    assert all(p.grad is None for p in other.parameters())


def test_training_separates_expert_from_policy():
    torch.manual_seed(0)
    disc = Discriminator(F_DIM, hidden=(32, 32))
    loss = AMPLoss(disc)
    opt = torch.optim.Adam(disc.parameters(), lr=1e-3)
    for i in range(150):
        out = loss(amp_batch(b=64, seed=i, expert_shift=2.0))
        opt.zero_grad()
        (out["loss_discriminator"] + out["loss_gradient_penalty"]).backward()
        opt.step()
    loss.eval()
    out = loss(amp_batch(b=256, seed=10_000, expert_shift=2.0))
    assert out["expert_accuracy"].item() > 0.8 and out["policy_accuracy"].item() > 0.8
    td = amp_batch(b=256, seed=10_001, expert_shift=2.0)
    with torch.no_grad():
        r_exp = style_reward(disc(td["expert", "amp_observation"], td["expert", "next_amp_observation"])).mean()
        r_pol = style_reward(disc(td["amp_observation"], td["next", "amp_observation"])).mean()
    assert r_exp > r_pol + 0.2
