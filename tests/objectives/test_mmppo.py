"""MMPPOLoss, SmoothL2Loss and L2Loss (spec sections 2, 3, 8 and the regressions of section 9)."""
import math
from dataclasses import fields

import pytest
import torch
from tensordict import TensorDict
from torch import nn
from torchrl.objectives import ClipPPOLoss

from torchrl_mmppo.envs.mirror import MirrorOperator, TermMirror
from torchrl_mmppo.objectives.mirror import mirror_loss
from torchrl_mmppo.objectives import L2Loss, MMPPOLoss, SmoothL2Loss
from torchrl_mmppo.objectives.mmppo import TEACHER_COEF_MODES

PPO_TERMS = ("loss_objective", "loss_critic", "loss_entropy")
NET_MODES = ("original_kl", "norm", "mse", "huber")  # the modes that read mu_D (a DAgger network can supply it)


def _linear(actor):
    return actor.module[0].module[0]


def _log_std(actor):
    return actor.module[0].module[1].state_independent_scale


def _set_gaussian(actor, weight, bias, std):
    with torch.no_grad():
        _linear(actor).weight.copy_(torch.as_tensor(weight, dtype=torch.float32))
        _linear(actor).bias.copy_(torch.as_tensor(bias, dtype=torch.float32))
        _log_std(actor).copy_(torch.as_tensor(std, dtype=torch.float32).log())


def _grads(loss):
    return {n: (None if p.grad is None else p.grad.clone()) for n, p in loss.named_parameters()}


def _nonzero(g):
    return g is not None and bool(g.abs().sum() > 0)


@pytest.fixture
def nets(make_actor, make_critic, make_batch):
    actor, critic = make_actor(), make_critic()
    return actor, critic, make_batch(actor=actor)


# ------------------------------------------------------------------------------- construction
class TestConstruction:
    def test_default_keys(self, nets):
        actor, critic, _ = nets
        keys = MMPPOLoss(actor, critic).tensor_keys
        assert keys.dagger_action == ("dagger", "action")
        assert keys.dagger_loc == ("dagger", "loc")
        assert keys.dagger_scale == ("dagger", "scale")
        assert keys.is_mirrored == "is_mirrored"
        assert (keys.advantage, keys.value_target, keys.value) == ("advantage", "value_target", "state_value")
        assert (keys.action, keys.sample_log_prob) == ("action", "action_log_prob")

    @pytest.mark.parametrize("name", [f.name for f in fields(MMPPOLoss._AcceptedKeys)])
    def test_set_keys_every_key(self, nets, name):
        actor, critic, _ = nets
        loss = MMPPOLoss(actor, critic, teacher_loss_coef=1.0)
        loss.set_keys(**{name: ("renamed", name)})
        assert getattr(loss.tensor_keys, name) == ("renamed", name)
        loss.set_keys(**{name: None})
        assert getattr(loss.tensor_keys, name) == getattr(MMPPOLoss.default_keys(), name)

    @pytest.mark.parametrize(
        "name, mode",
        [
            ("advantage", "kl"),
            ("value_target", "kl"),
            ("sample_log_prob", "kl"),
            ("action", "kl"),
            ("dagger_action", "kl"),
            ("dagger_loc", "original_kl"),
            ("dagger_scale", "original_kl"),
            ("dagger_loc", "mse"),
        ],
    )
    def test_renamed_key_is_read(self, nets, name, mode):
        # ("value" is left out: TorchRL reads it from the critic's output too, which keeps its own key)
        actor, critic, batch = nets
        reference = MMPPOLoss(actor, critic, teacher_coef_mode=mode, teacher_loss_coef=1.0)(batch)
        loss = MMPPOLoss(actor, critic, teacher_coef_mode=mode, teacher_loss_coef=1.0)
        old = getattr(loss.tensor_keys, name)
        new = ("renamed", name)
        loss.set_keys(**{name: new})
        renamed = batch.clone()
        renamed.set(new, renamed.get(old))
        renamed.del_(old)
        out = loss(renamed)
        for key in (*PPO_TERMS, "loss_imitation"):
            torch.testing.assert_close(out[key], reference[key], rtol=0, atol=0)
        if name.startswith("dagger"):
            with pytest.raises(KeyError, match=name):
                MMPPOLoss(actor, critic, teacher_coef_mode=mode, teacher_loss_coef=1.0)(renamed)

    def test_renamed_is_mirrored_is_read(self, nets):
        actor, critic, batch = nets
        loss = MMPPOLoss(actor, critic, teacher_coef_mode="mse", teacher_loss_coef=1.0)
        flag = torch.zeros(batch.shape, dtype=torch.bool)
        flag[::2] = True
        batch.set("flag", flag)
        plain = loss(batch)["imitation"]
        loss.set_keys(is_mirrored="flag")
        torch.testing.assert_close(loss(batch)["imitation"], loss(batch[1::2])["imitation"])
        assert not torch.allclose(loss(batch)["imitation"], plain)

    def test_unknown_key_raises(self, nets):
        actor, critic, _ = nets
        with pytest.raises(ValueError, match="not an accepted tensordict key"):
            MMPPOLoss(actor, critic).set_keys(dagger_mean="x")

    def test_unknown_mode_lists_valid_ones(self, nets):
        actor, critic, _ = nets
        with pytest.raises(ValueError) as err:
            MMPPOLoss(actor, critic, teacher_coef_mode="l1", teacher_loss_coef=1.0)
        for mode in TEACHER_COEF_MODES:
            assert repr(mode) in str(err.value)

    @pytest.mark.parametrize(
        "mode, missing",
        [
            ("kl", ("dagger", "action")),
            ("original_kl", ("dagger", "loc")),
            ("original_kl", ("dagger", "scale")),
            ("norm", ("dagger", "loc")),
            ("mse", ("dagger", "loc")),
            ("huber", ("dagger", "loc")),
        ],
    )
    def test_missing_key_names_key_and_mode(self, nets, mode, missing):
        actor, critic, batch = nets
        loss = MMPPOLoss(actor, critic, teacher_coef_mode=mode, teacher_loss_coef=1.0)
        with pytest.raises(KeyError) as err:
            loss(batch.exclude(missing))
        assert repr(missing) in str(err.value) and repr(mode) in str(err.value)

    def test_no_dagger_keys_needed_without_imitation(self, nets):
        actor, critic, batch = nets
        out = MMPPOLoss(actor, critic)(batch.exclude("dagger"))
        assert "loss_imitation" not in out.keys() and "imitation" not in out.keys()

    def test_invalid_settings(self, nets):
        actor, critic, _ = nets
        with pytest.raises(ValueError, match="teacher_loss_coef"):
            MMPPOLoss(actor, critic, teacher_loss_coef=-0.1)
        with pytest.raises(ValueError, match="together"):
            MMPPOLoss(actor, critic, mirror_loss_coeff=0.1)
        op = MirrorOperator({"x": TermMirror.identity(3)}, action=TermMirror.identity(2))
        with pytest.raises(ValueError, match="together"):
            MMPPOLoss(actor, critic, mirror=op)

    def test_teacher_loss_coef_is_a_schedulable_buffer(self, nets):
        actor, critic, batch = nets
        loss = MMPPOLoss(actor, critic, teacher_coef_mode="mse", teacher_loss_coef=0.5)
        buf = dict(loss.named_buffers())["teacher_loss_coef"]
        assert buf.dtype == torch.float32 and buf.ndim == 0 and "teacher_loss_coef" in loss.state_dict()
        l_imit = loss(batch)["imitation"]
        loss.teacher_loss_coef = 0.25  # in-place, the same tensor
        assert dict(loss.named_buffers())["teacher_loss_coef"] is buf and float(buf) == 0.25
        torch.testing.assert_close(loss(batch)["loss_imitation"], 0.25 * l_imit)
        loss.teacher_loss_coef.fill_(0.0)
        out = loss(batch)
        assert float(out["loss_imitation"].detach()) == 0.0 and float(out["imitation"]) > 0
        out["loss_imitation"].backward()
        assert all(not _nonzero(p.grad) for p in loss.parameters())

    def test_dagger_network_is_not_a_submodule(self, nets, make_dagger_network):
        actor, critic, _ = nets
        dnet = make_dagger_network()
        loss = MMPPOLoss(actor, critic, dagger_network=dnet, teacher_coef_mode="original_kl", teacher_loss_coef=1.0)
        ids = {id(p) for p in loss.parameters()}
        assert loss.dagger_network is dnet
        assert not any(id(p) in ids for p in dnet.parameters())
        assert not any("dagger" in k for k in loss.state_dict())


# ----------------------------------------------------------------------- equality with TorchRL
@pytest.mark.parametrize("reduction", ["none", "mean", "sum"])
@pytest.mark.parametrize("clip_value", [True, False, 0.5])
@pytest.mark.parametrize("normalize_advantage", [False, True])
def test_equals_clip_ppo_without_imitation(nets, reduction, clip_value, normalize_advantage):
    actor, critic, batch = nets
    kwargs = dict(
        clip_epsilon=0.1,  # small, so some ratios clip
        entropy_coeff=0.01,
        critic_coeff=0.5,
        clip_value=clip_value,
        normalize_advantage=normalize_advantage,
        loss_critic_type="l2",
        reduction=reduction,
    )
    ref_loss, loss = ClipPPOLoss(actor, critic, **kwargs), MMPPOLoss(actor, critic, **kwargs)
    ref, out = ref_loss(batch), loss(batch)
    assert set(out.keys()) == set(ref.keys())
    for key in ref.keys():
        torch.testing.assert_close(out[key], ref[key], rtol=0, atol=0)
    assert float(ref["clip_fraction"]) > 0
    sum(ref[k].sum() for k in PPO_TERMS).backward()
    ref_grads = _grads(ref_loss)
    loss.zero_grad()
    sum(out[k].sum() for k in PPO_TERMS).backward()
    for name, grad in _grads(loss).items():
        torch.testing.assert_close(grad, ref_grads[name], rtol=0, atol=0)


# ------------------------------------------------------------------------- hand-computed modes
# student: W = I, b = 0 so mu_S = x; sigma_S = (0.5, 2.0)
X = [[0.3, -1.0], [1.5, 0.2]]
SIGMA_S = [0.5, 2.0]
MU_D = [[0.0, 1.0], [-0.5, 0.7]]
SIGMA_D = [[1.0, 0.5], [0.2, 3.0]]
A_D = [[0.1, 0.2], [2.0, -1.0]]


def _hand(mode):
    """The batch mean of the per-sample imitation term, written out with math.* only."""
    per = []
    for x, mu_d, s_d, a_d in zip(X, MU_D, SIGMA_D, A_D):
        if mode == "kl":
            v = sum(
                0.5 * ((a - m) / s) ** 2 + math.log(s) + 0.5 * math.log(2 * math.pi)
                for a, m, s in zip(a_d, x, SIGMA_S)
            )
        elif mode == "original_kl":
            v = sum(
                math.log(ss / sd) + (sd**2 + (md - ms) ** 2) / (2 * ss**2) - 0.5
                for md, sd, ms, ss in zip(mu_d, s_d, x, SIGMA_S)
            )
        elif mode == "norm":
            v = math.sqrt(sum((ms - md) ** 2 for ms, md in zip(x, mu_d)))
        elif mode == "mse":
            v = sum((ms - md) ** 2 for ms, md in zip(x, mu_d)) / 2
        else:  # huber, delta = 1
            v = sum(0.5 * e**2 if abs(e) < 1 else abs(e) - 0.5 for e in (ms - md for ms, md in zip(x, mu_d))) / 2
        per.append(v)
    return sum(per) / len(per)


@pytest.fixture
def hand_setup(make_actor, make_critic, make_batch):
    actor, critic = make_actor(obs_dim=2, act_dim=2), make_critic(obs_dim=2)
    _set_gaussian(actor, torch.eye(2), torch.zeros(2), SIGMA_S)
    batch = make_batch(batch=2, obs_dim=2, act_dim=2)
    batch.set(("observation", "x"), torch.tensor(X))
    batch.set(("dagger", "loc"), torch.tensor(MU_D))
    batch.set(("dagger", "scale"), torch.tensor(SIGMA_D))
    batch.set(("dagger", "action"), torch.tensor(A_D))
    return actor, critic, batch


@pytest.mark.parametrize("mode", TEACHER_COEF_MODES)
def test_mode_against_hand_computed_value(hand_setup, mode):
    actor, critic, batch = hand_setup
    out = MMPPOLoss(actor, critic, teacher_coef_mode=mode, teacher_loss_coef=0.3)(batch)
    expected = _hand(mode)
    assert expected > 0.05  # the cases are not degenerate
    torch.testing.assert_close(out["imitation"], torch.tensor(expected), rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(out["loss_imitation"], torch.tensor(0.3 * expected), rtol=1e-5, atol=1e-6)
    assert not out["imitation"].requires_grad and out["loss_imitation"].requires_grad


def test_huber_delta_is_used(hand_setup):
    actor, critic, batch = hand_setup
    out = MMPPOLoss(actor, critic, teacher_coef_mode="huber", teacher_loss_coef=1.0, huber_delta=0.25)(batch)
    errs = [ms - md for x, mu_d in zip(X, MU_D) for ms, md in zip(x, mu_d)]
    expected = sum(0.5 * e**2 if abs(e) < 0.25 else 0.25 * (abs(e) - 0.125) for e in errs) / len(errs)
    torch.testing.assert_close(out["imitation"], torch.tensor(expected), rtol=1e-5, atol=1e-6)


def test_original_kl_uses_pre_squash_gaussian_of_tanh_normal(make_actor, make_critic, make_batch):
    actor, critic = make_actor(obs_dim=2, act_dim=2, tanh=True), make_critic(obs_dim=2)
    _set_gaussian(actor, torch.eye(2), torch.zeros(2), SIGMA_S)
    batch = make_batch(batch=2, obs_dim=2, act_dim=2, actor=actor)
    batch.set(("observation", "x"), torch.tensor(X))
    batch.set(("dagger", "loc"), torch.tensor(MU_D))
    batch.set(("dagger", "scale"), torch.tensor(SIGMA_D))
    out = MMPPOLoss(actor, critic, teacher_coef_mode="original_kl", teacher_loss_coef=1.0)(batch)
    torch.testing.assert_close(out["imitation"], torch.tensor(_hand("original_kl")), rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("mode", NET_MODES)
def test_dagger_network_matches_stored_keys(nets, make_dagger_network, mode):
    actor, critic, batch = nets
    dnet = make_dagger_network()
    dnet.train()
    with torch.no_grad():
        stored = dnet(batch.exclude("dagger"))
    from_storage = MMPPOLoss(actor, critic, teacher_coef_mode=mode, teacher_loss_coef=1.0)(stored)
    loss = MMPPOLoss(actor, critic, dagger_network=dnet, teacher_coef_mode=mode, teacher_loss_coef=1.0)
    recomputed = loss(batch.exclude("dagger"))
    torch.testing.assert_close(recomputed["imitation"], from_storage["imitation"])
    assert all(m.training for m in dnet.modules())  # its mode is restored


# --------------------------------------------------------------------------------- reductions
@pytest.mark.parametrize("mode", TEACHER_COEF_MODES)
def test_reductions(nets, mode):
    actor, critic, batch = nets
    outs = {
        r: MMPPOLoss(actor, critic, teacher_coef_mode=mode, teacher_loss_coef=0.5, reduction=r)(batch)
        for r in ("none", "mean", "sum")
    }
    for key in PPO_TERMS:
        assert outs["none"][key].shape == batch.shape
        assert outs["mean"][key].shape == outs["sum"][key].shape == ()
        torch.testing.assert_close(outs["none"][key].mean(), outs["mean"][key])
        torch.testing.assert_close(outs["none"][key].sum(), outs["sum"][key])
    assert outs["none"]["loss_imitation"].shape == batch.shape
    torch.testing.assert_close(outs["none"]["loss_imitation"].mean(), outs["mean"]["loss_imitation"])
    # the imitation term is a batch mean by definition (spec section 3), also under reduction="sum"
    torch.testing.assert_close(outs["sum"]["loss_imitation"], outs["mean"]["loss_imitation"])
    for r in outs:
        torch.testing.assert_close(outs[r]["imitation"], outs["mean"]["imitation"])


def test_multi_dim_batch(nets, make_batch, make_actor):
    actor, critic, _ = nets
    flat = make_batch(batch=12, actor=actor)
    loss = MMPPOLoss(actor, critic, teacher_coef_mode="original_kl", teacher_loss_coef=1.0)
    torch.testing.assert_close(loss(flat.reshape(3, 4))["imitation"], loss(flat)["imitation"])


# ---------------------------------------------------------------------------- row selection
@pytest.mark.parametrize("mode", TEACHER_COEF_MODES)
def test_mirrored_rows_never_reach_imitation(nets, mode):
    actor, critic, batch = nets
    loss = MMPPOLoss(actor, critic, teacher_coef_mode=mode, teacher_loss_coef=1.0)
    original = loss(batch)["imitation"]
    mirrored = batch.clone()
    mirrored.set(("observation", "x"), -5 * mirrored.get(("observation", "x")))
    mirrored.set("dagger", mirrored.get("dagger").apply(lambda t: t.abs() * 40 + 3))
    both = torch.cat([batch, mirrored])
    flag = torch.arange(2 * batch.numel()) >= batch.numel()
    both.set("is_mirrored", flag)
    torch.testing.assert_close(loss(both)["imitation"], original)
    per = MMPPOLoss(actor, critic, teacher_coef_mode=mode, teacher_loss_coef=1.0, reduction="none")(both)
    assert bool((per["loss_imitation"][flag] == 0).all()) and bool((per["loss_imitation"][~flag] != 0).all())
    both.set("is_mirrored", flag[:, None])  # [*B, 1] is accepted too
    torch.testing.assert_close(loss(both)["imitation"], original)
    with pytest.raises(ValueError, match="is_mirrored"):
        both.set("is_mirrored", flag.float())
        loss(both)


def test_torchrl_loss_mask_is_respected(nets):
    actor, critic, batch = nets
    loss = MMPPOLoss(actor, critic, teacher_coef_mode="mse", teacher_loss_coef=1.0)
    valid = torch.ones(batch.shape, dtype=torch.bool)
    valid[:3] = False
    batch.set(("collector", "mask"), valid)
    torch.testing.assert_close(loss(batch)["imitation"], loss(batch[3:].exclude("collector"))["imitation"])


# -------------------------------------------------------------------------- gradient isolation
@pytest.mark.parametrize(
    "mode, with_network",
    [(m, False) for m in TEACHER_COEF_MODES] + [(m, True) for m in NET_MODES],  # kl reads the stored action only
)
def test_imitation_gradient_reaches_only_the_actor(nets, make_dagger_network, mode, with_network):
    actor, critic, batch = nets
    dnet = make_dagger_network() if with_network else None
    loss = MMPPOLoss(actor, critic, dagger_network=dnet, teacher_coef_mode=mode, teacher_loss_coef=1.0)
    if with_network:
        batch = batch.exclude("dagger")
    loss(batch)["loss_imitation"].backward()
    for name, param in loss.named_parameters():
        if name.startswith("critic_network_params"):
            assert not _nonzero(param.grad), name
        elif name.endswith("state_independent_scale"):
            # sigma_S enters the kl / original_kl modes only
            assert _nonzero(param.grad) == (mode in ("kl", "original_kl")), name
        else:
            assert name.startswith("actor_network_params") and _nonzero(param.grad), name
    if dnet is not None:
        assert all(p.grad is None for p in dnet.parameters())
    for value in batch.values(include_nested=True, leaves_only=True):
        assert value.grad is None and not value.requires_grad


# --------------------------------------------------------------------- forward-pass economy
def _count_calls(module):
    calls = []
    module.register_forward_hook(lambda *_: calls.append(1))
    return calls


@pytest.mark.parametrize("mode", TEACHER_COEF_MODES)
def test_actor_runs_once_per_call(nets, make_dagger_network, mode):
    actor, critic, batch = nets
    dnet = make_dagger_network()
    actor_calls, dagger_calls = _count_calls(_linear(actor)), _count_calls(_linear(dnet))
    loss = MMPPOLoss(actor, critic, dagger_network=dnet, teacher_coef_mode=mode, teacher_loss_coef=1.0)
    loss(batch.exclude("dagger") if mode != "kl" else batch)
    assert len(actor_calls) == 1
    assert len(dagger_calls) == (0 if mode == "kl" else 1)


# --------------------------------------------------------------------- spec section 9 regressions
@pytest.mark.parametrize("mode", TEACHER_COEF_MODES)
def test_regression_3_one_combined_backward(nets, mode):
    """Item 3: the imitation term joins the PPO terms in ONE backward; no PPO gradient is lost."""
    actor, critic, batch = nets
    loss = MMPPOLoss(actor, critic, teacher_coef_mode=mode, teacher_loss_coef=0.7, entropy_coeff=0.01)
    out = loss(batch)
    terms = (*PPO_TERMS, "loss_imitation")
    params = dict(loss.named_parameters())
    separate = {
        term: dict(zip(params, torch.autograd.grad(out[term], list(params.values()), retain_graph=True, allow_unused=True)))
        for term in terms
    }
    sum(out[t] for t in terms).backward()
    for name, param in params.items():
        expected = sum(g if (g := separate[t][name]) is not None else torch.zeros_like(param) for t in terms)
        torch.testing.assert_close(param.grad, expected, rtol=1e-5, atol=1e-7)
    weight = "actor_network_params.module.0.module.0.weight"
    ppo_part = sum(separate[t][weight] for t in ("loss_objective", "loss_entropy") if separate[t][weight] is not None)
    assert _nonzero(ppo_part) and _nonzero(separate["loss_imitation"][weight])
    # the PPO gradient survives: the combined gradient is not the imitation gradient alone
    assert not torch.allclose(params[weight].grad, separate["loss_imitation"][weight])
    assert _nonzero(params["critic_network_params.module.weight"].grad)


def test_regression_4_original_kl_recomputed_twice(nets, make_dagger_network):
    """Item 4: "original_kl" with a DAgger network never back-propagates through a freed graph."""
    actor, critic, batch = nets
    dnet = make_dagger_network()
    loss = MMPPOLoss(actor, critic, dagger_network=dnet, teacher_coef_mode="original_kl", teacher_loss_coef=1.0)
    data = batch.exclude("dagger")
    first = loss(data)
    (first["loss_objective"] + first["loss_imitation"]).backward()
    second = loss(data)
    second["loss_imitation"].backward()  # after another backward: must not raise
    third = loss(data)
    (third["loss_imitation"] + third["loss_critic"]).backward()
    torch.testing.assert_close(first["imitation"], second["imitation"])
    assert all(p.grad is None for p in dnet.parameters())
    assert _nonzero(_log_std(actor).grad)


def test_regression_9_log_std_is_trained(nets):
    """Item 9: the state-independent log-std is a loss parameter and gets a PPO gradient."""
    actor, critic, batch = nets
    loss = MMPPOLoss(actor, critic, teacher_coef_mode="kl", teacher_loss_coef=1.0)
    log_std = _log_std(actor)
    assert any(p is log_std for p in loss.parameters())
    loss(batch)["loss_objective"].backward()
    assert _nonzero(log_std.grad)
    before = log_std.detach().clone()
    opt = torch.optim.SGD(loss.parameters(), lr=0.1)
    opt.step()
    assert not torch.equal(log_std.detach(), before)  # the collection policy sees the update


@pytest.mark.parametrize("mode", TEACHER_COEF_MODES)
def test_regression_10_batch_size_invariance(nets, mode):
    """Item 10: the imitation term is a batch mean: repeating the batch 3x changes nothing."""
    actor, critic, batch = nets
    loss = MMPPOLoss(actor, critic, teacher_coef_mode=mode, teacher_loss_coef=0.5)
    once = loss(batch)
    once["loss_imitation"].backward()
    grad_once = _linear(actor).weight.grad.clone()
    loss.zero_grad()
    thrice = loss(torch.cat([batch, batch, batch]))
    thrice["loss_imitation"].backward()
    torch.testing.assert_close(thrice["loss_imitation"], once["loss_imitation"])
    torch.testing.assert_close(_linear(actor).weight.grad, grad_once)


# -------------------------------------------------------------------------------- mirror term
@pytest.fixture
def mirror_op():
    return MirrorOperator(
        {"x": TermMirror.from_pairs(3, swap=[(0, 1)], negate=[2])},
        action=TermMirror.from_pairs(2, swap=[(0, 1)]),
    )


def test_mirror_term(nets, mirror_op):
    actor, critic, batch = nets
    loss = MMPPOLoss(actor, critic, mirror_loss_coeff=0.2, mirror=mirror_op)
    out = loss(batch)
    expected = mirror_loss(actor, batch, mirror_op)
    assert expected.item() > 0
    torch.testing.assert_close(out["loss_mirror"], 0.2 * expected)
    assert "loss_mirror" in loss.out_keys
    out["loss_mirror"].backward()
    assert _nonzero(_linear(actor).weight.grad)
    assert not _nonzero(dict(loss.named_parameters())["critic_network_params.module.weight"].grad)


def test_mirror_term_uses_original_rows_only(nets, mirror_op):
    actor, critic, batch = nets
    loss = MMPPOLoss(actor, critic, mirror_loss_coeff=1.0, mirror=mirror_op, teacher_loss_coef=1.0)
    both = torch.cat([batch, mirror_op.mirror_tensordict(batch)])
    both.set("is_mirrored", torch.arange(both.numel()) >= batch.numel())
    torch.testing.assert_close(loss(both)["loss_mirror"], mirror_loss(actor, batch, mirror_op))


def test_mirror_term_is_zero_for_an_equivariant_actor(make_actor, make_critic, make_batch):
    actor, critic = make_actor(obs_dim=2, act_dim=2), make_critic(obs_dim=2)
    _set_gaussian(actor, torch.eye(2), torch.zeros(2), [1.0, 1.0])
    op = MirrorOperator({"x": TermMirror([1, 0])}, action=TermMirror([1, 0]))
    out = MMPPOLoss(actor, critic, mirror_loss_coeff=1.0, mirror=op)(make_batch(obs_dim=2, act_dim=2, actor=actor))
    assert out["loss_mirror"].item() == 0.0


# ------------------------------------------------------------------------ SmoothL2 / L2 losses
@pytest.mark.parametrize(
    "delta, x, expected",
    [
        (1.0, [0.5, 3.0], (0.5 * 0.25 + 1.0 * (3.0 - 0.5)) / 2),
        (2.0, [0.5, -3.0, 1.9], (0.5 * 0.25 + 2.0 * (3.0 - 1.0) + 0.5 * 1.9**2) / 3),
        (0.1, [0.05, 0.2], (0.5 * 0.05**2 + 0.1 * (0.2 - 0.05)) / 2),
    ],
)
def test_smooth_l2_loss(delta, x, expected):
    target = torch.tensor([1.0] * len(x))
    value = SmoothL2Loss(delta)(torch.tensor(x) + target, target)
    torch.testing.assert_close(value, torch.tensor(expected))
    assert SmoothL2Loss(delta, reduction="none")(torch.tensor(x), torch.zeros(len(x))).shape == (len(x),)
    with pytest.raises(ValueError, match="delta"):
        SmoothL2Loss(0.0)


def test_l2_loss():
    torch.testing.assert_close(L2Loss()(torch.tensor([1.0, -3.0, 2.0]), torch.tensor([0.0, 0.0, 1.0])), torch.tensor(11.0 / 3))
    assert isinstance(L2Loss(), nn.Module) and isinstance(SmoothL2Loss(), nn.Module)


def test_kl_gaussian_diagnostic(hand_setup):
    actor, critic, batch = hand_setup
    old_loc, old_scale = torch.tensor([[0.0, -0.5], [1.0, 0.0]]), torch.tensor([[1.0, 1.0], [0.4, 2.5]])
    batch.set("loc", old_loc)
    batch.set("scale", old_scale)
    assert "kl_gaussian" not in MMPPOLoss(actor, critic)(batch).keys()  # opt-in: ClipPPOLoss's outputs only
    loss = MMPPOLoss(actor, critic, return_behavior_kl=True)
    assert "kl_gaussian" in loss.out_keys
    out = loss(batch)
    per = [
        sum(math.log(s1 / s0) + (s0**2 + (m0 - m1) ** 2) / (2 * s1**2) - 0.5 for m0, s0, m1, s1 in zip(lo, so, x, SIGMA_S))
        for lo, so, x in zip(old_loc.tolist(), old_scale.tolist(), X)
    ]
    torch.testing.assert_close(out["kl_gaussian"], torch.tensor(sum(per) / 2))
    assert not out["kl_gaussian"].requires_grad
    batch.set("is_mirrored", torch.tensor([False, True]))
    torch.testing.assert_close(loss(batch)["kl_gaussian"], torch.tensor(per[0]))
    with pytest.raises(KeyError, match="behavior_loc"):
        loss(batch.exclude("loc"))
    loss.set_keys(behavior_loc="old_loc")
    batch.rename_key_("loc", "old_loc")
    torch.testing.assert_close(loss(batch)["kl_gaussian"], torch.tensor(per[0]))


def test_non_functional_loss(nets, mirror_op):
    actor, critic, batch = nets
    kwargs = dict(teacher_coef_mode="original_kl", teacher_loss_coef=1.0, mirror_loss_coeff=0.5, mirror=mirror_op)
    ref = MMPPOLoss(actor, critic, **kwargs)(batch)
    out = MMPPOLoss(actor, critic, functional=False, **kwargs)(batch)
    for key in (*PPO_TERMS, "loss_imitation", "loss_mirror"):
        torch.testing.assert_close(out[key], ref[key])
    (out["loss_imitation"] + out["loss_mirror"]).backward()
    assert _nonzero(_linear(actor).weight.grad)


def test_forward_with_td_keyword(nets):
    actor, critic, batch = nets
    loss = MMPPOLoss(actor, critic, teacher_coef_mode="mse", teacher_loss_coef=1.0)
    torch.testing.assert_close(loss(tensordict=batch)["imitation"], loss(batch)["imitation"])
    assert isinstance(loss(batch), TensorDict)


def test_mirror_loss_with_a_given_target_equals_the_recomputed_one(nets, mirror_op):
    actor, _, batch = nets
    from torchrl_mmppo.objectives.utils import gaussian_loc_scale

    loc = gaussian_loc_scale(actor.get_dist(batch.clone(False)))[0]
    torch.testing.assert_close(mirror_loss(actor, batch, mirror_op, target_loc=loc), mirror_loss(actor, batch, mirror_op))
    # a wrong target changes the value: the argument is really used
    assert not torch.allclose(mirror_loss(actor, batch, mirror_op, target_loc=loc + 1.0), mirror_loss(actor, batch, mirror_op))


def test_mirrored_flag_with_a_trailing_one_selects_the_same_rows_in_both_losses(nets, make_dagger_network):
    """MMPPOLoss and DAggerLoRALoss read ``is_mirrored`` through one helper: ``[B]`` and ``[B, 1]`` agree."""
    from torchrl_mmppo.objectives import DAggerLoRALoss

    actor, critic, batch = nets
    flag = torch.zeros(batch.shape, dtype=torch.bool)
    flag[::3] = True
    loss = MMPPOLoss(actor, critic, teacher_coef_mode="mse", teacher_loss_coef=1.0)
    dagger = DAggerLoRALoss(make_dagger_network(), actor, teacher_coef=0.5)
    flat, column = batch.clone().set("is_mirrored", flag), batch.clone().set("is_mirrored", flag[:, None])
    kept = batch[~flag]
    torch.testing.assert_close(loss(column)["imitation"], loss(flat)["imitation"])
    torch.testing.assert_close(loss(column)["imitation"], loss(kept)["imitation"])
    torch.testing.assert_close(dagger(column)["loss_dagger"], dagger(flat)["loss_dagger"])
    torch.testing.assert_close(dagger(column)["loss_dagger"], dagger(kept)["loss_dagger"])
    with pytest.raises(ValueError, match="is_mirrored"):
        dagger(batch.clone().set("is_mirrored", flag.float()))
