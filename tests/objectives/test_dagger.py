"""DAggerLoRALoss: the formula, gradients (LoRA only), keys, mirrored rows, schedulable rho, and a
small optimisation where the DAgger network provably moves toward the student (both backbones)."""
import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.data import Bounded, Categorical, Composite, Unbounded

from torchrl_mmppo import modules as nets
from torchrl_mmppo.objectives import DAggerLoRALoss, SmoothL2Loss

torch.set_num_threads(1)

A = 6
BACKBONES = ["mlp", "transformer"]


def _spec(batch=16):
    b = (batch,)
    return Composite(
        observation=Composite(q=Unbounded(shape=b + (10,)), qd=Unbounded(shape=b + (3, 10)), shape=b),
        ref_observation=Composite(ref_q=Unbounded(shape=b + (20,)), shape=b),
        ref_mask=Categorical(2, shape=b, dtype=torch.bool),
        shape=b,
    )


def _student(backbone, seed=0):
    torch.manual_seed(seed)
    spec = _spec()
    action_spec = Bounded(-1, 1, shape=(16, A))
    if backbone == "transformer":
        transformer = {"d_model": 16, "num_heads": 2, "num_layers": 2}
        return nets.make_actor(spec, action_spec, backbone="transformer", transformer=transformer)
    return nets.make_actor(spec, action_spec, hidden_sizes=(32, 32))


def _batch(seed=1, n=16):
    torch.manual_seed(seed)
    td = _spec(n).rand()
    td["ref_mask"] = torch.arange(n) % 4 != 0
    return td


def _move_student(student, seed=5, std=0.3):
    """Perturb every student weight so that mu_S differs from the (copied) DAgger mean."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in student.parameters():
            p.add_(torch.randn(p.shape, generator=g) * std)


def _trained_student(backbone):
    """A student whose head is not the tiny initial one (as after stage 1)."""
    student = _student(backbone)
    backbone_net = student.module[0].module.backbone
    head = backbone_net.head if backbone == "transformer" else backbone_net.mlp[-1]
    with torch.no_grad():
        head.weight.mul_(100.0)
    return student


def _drift_student(student, backbone, std=0.3, seed=5):
    """Low-rank drift of the layers LoRA adapts (what stage-2 PPO could do to the student)."""
    g = torch.Generator().manual_seed(seed)
    targets = ("q_proj", "k_proj", "v_proj", "out_proj")
    with torch.no_grad():
        for name, m in student.named_modules():
            if isinstance(m, nn.Linear) and (backbone == "mlp" or name.rsplit(".", 1)[-1] in targets):
                u = torch.randn(m.out_features, 2, generator=g)
                v = torch.randn(2, m.in_features, generator=g)
                m.weight.add_(std * (u @ v) / m.in_features**0.5)


def _means(loss_fn, td):
    with torch.no_grad():
        mu_d = loss_fn.dagger_network(td.clone())["dagger", "loc"]
        mu_s = loss_fn.actor_network(td.clone())["loc"]
    return mu_d, mu_s


def _hand_smooth_l2(x, delta):
    ax = x.abs()
    return torch.where(ax < delta, 0.5 * x**2, delta * (ax - 0.5 * delta)).mean()


@pytest.mark.parametrize("rho,delta", [(0.8, 1.0), (0.3, 0.1), (0.0, 1.0)])
def test_loss_matches_the_formula(rho, delta):
    student = _student("mlp")
    dagger = nets.make_dagger_network(student, dropout=0.0)
    _move_student(student, std=0.1)
    loss_fn = DAggerLoRALoss(dagger, student, teacher_coef=rho, delta=delta)
    td = _batch()
    mu_d, mu_s = _means(loss_fn, td)
    out = loss_fn(td)
    x = mu_d - (rho * mu_d + (1 - rho) * mu_s)  # = (1 - rho)(mu_D - mu_S)
    torch.testing.assert_close(out["loss_dagger"], _hand_smooth_l2(x, delta), rtol=1e-6, atol=1e-7)
    if delta == 0.1:  # both branches are exercised
        assert (x.abs() >= delta).any() and (x.abs() < delta).any()
    torch.testing.assert_close(out["loss_dagger"], SmoothL2Loss(delta)(x, torch.zeros_like(x)))
    torch.testing.assert_close(out["dagger_student_distance"], (mu_d - mu_s).norm(dim=-1).mean())
    assert out["teacher_coef"].item() == pytest.approx(rho)
    assert not out["dagger_student_distance"].requires_grad and not out["teacher_coef"].requires_grad


@pytest.mark.parametrize("backbone", BACKBONES)
def test_gradients_reach_only_lora_parameters(backbone):
    student = _student(backbone)
    dagger = nets.make_dagger_network(student)
    _move_student(student)
    loss_fn = DAggerLoRALoss(dagger, student, teacher_coef=0.5)
    loss_fn(_batch())["loss_dagger"].backward()
    lora = {id(p) for p in nets.lora_parameters(dagger)}
    for name, p in dagger.named_parameters():
        if id(p) not in lora:
            assert p.grad is None, name
    assert any(p.grad is not None and p.grad.abs().max() > 0 for p in nets.lora_parameters(dagger))
    for name, p in student.named_parameters():  # the student runs under no_grad
        assert p.grad is None, name
    # the loss's own parameters are the DAgger network's: trainable ones are exactly LoRA
    trainable = [p for p in loss_fn.parameters() if p.requires_grad]
    assert {id(p) for p in trainable} == lora


def test_rho_one_gives_zero_loss_and_zero_gradient():
    student = _student("transformer")
    dagger = nets.make_dagger_network(student)
    _move_student(student)
    loss_fn = DAggerLoRALoss(dagger, student, teacher_coef=1.0)
    out = loss_fn(_batch())
    assert out["dagger_student_distance"] > 1e-2
    assert out["loss_dagger"].item() == 0.0
    out["loss_dagger"].backward()
    for p in nets.lora_parameters(dagger):
        assert p.grad is not None and not p.grad.any()


@pytest.mark.parametrize("backbone", BACKBONES)
def test_dagger_network_moves_toward_the_student(backbone):
    student = _trained_student(backbone)
    dagger = nets.make_dagger_network(student, r=4, alpha=8, dropout=0.0)
    _drift_student(student, backbone)
    base = {n: p.detach().clone() for n, p in dagger.named_parameters() if not p.requires_grad}
    student_state = {k: v.clone() for k, v in student.state_dict().items()}
    loss_fn = DAggerLoRALoss(dagger, student, teacher_coef=0.5)
    optim = torch.optim.AdamW(nets.lora_parameters(dagger), lr=1e-2)
    td = _batch()
    losses, distances = [], []
    for _ in range(30):
        out = loss_fn(td)
        optim.zero_grad()
        out["loss_dagger"].backward()
        optim.step()
        losses.append(out["loss_dagger"].item())
        distances.append(out["dagger_student_distance"].item())
    assert distances[0] > 0.3
    assert losses[-1] < 0.2 * losses[0], losses
    assert distances[-1] < 0.5 * distances[0], distances
    for name, p in dagger.named_parameters():
        if name in base:
            assert torch.equal(p, base[name]), name  # base weights bit-identical
    for k, v in student.state_dict().items():
        assert torch.equal(v, student_state[k]), k  # the student is not touched


def test_mirrored_rows_are_left_out():
    student = _student("mlp")
    dagger = nets.make_dagger_network(student, dropout=0.0)
    _move_student(student)
    loss_fn = DAggerLoRALoss(dagger, student)
    td = _batch(n=16)
    mirrored = torch.arange(16) >= 10
    clean = loss_fn(td[~mirrored])
    junk = td.clone()
    junk["observation", "q"][mirrored] = 1e3
    junk["is_mirrored"] = mirrored
    out = loss_fn(junk)
    torch.testing.assert_close(out["loss_dagger"], clean["loss_dagger"])
    torch.testing.assert_close(out["dagger_student_distance"], clean["dagger_student_distance"])
    junk["is_mirrored"] = torch.ones(16, dtype=torch.bool)
    empty = loss_fn(junk)["loss_dagger"]
    assert empty.item() == 0.0 and empty.requires_grad
    junk["is_mirrored"] = mirrored.float()
    with pytest.raises(ValueError, match="is_mirrored"):
        loss_fn(junk)


def test_input_tensordict_is_not_modified():
    student = _student("mlp")
    dagger = nets.make_dagger_network(student)
    td = _batch()
    stored = torch.randn(16, A)
    td["dagger", "loc"] = stored.clone()
    td["loc"] = stored.clone()
    keys = set(td.keys(True, True))
    DAggerLoRALoss(dagger, student)(td)
    assert set(td.keys(True, True)) == keys
    assert torch.equal(td["dagger", "loc"], stored) and torch.equal(td["loc"], stored)


def test_teacher_coef_is_a_schedulable_buffer():
    student = _student("mlp")
    dagger = nets.make_dagger_network(student, dropout=0.0)
    _move_student(student, std=0.05)  # |x| < delta everywhere
    loss_fn = DAggerLoRALoss(dagger, student, teacher_coef=0.8)
    assert "teacher_coef" in dict(loss_fn.named_buffers()) and "teacher_coef" in loss_fn.state_dict()
    buffer = loss_fn.teacher_coef
    td = _batch()
    at_08 = loss_fn(td)["loss_dagger"]
    loss_fn.teacher_coef = 0.6
    assert loss_fn.teacher_coef is buffer and buffer.item() == pytest.approx(0.6)
    at_06 = loss_fn(td)["loss_dagger"]
    # quadratic regime: the loss scales with (1 - rho)^2
    torch.testing.assert_close(at_06 / at_08, torch.tensor((0.4 / 0.2) ** 2), rtol=1e-4, atol=0)


def test_set_keys_with_generic_modules():
    torch.manual_seed(0)
    dagger = TensorDictModule(nn.Linear(3, 2), in_keys=["obs"], out_keys=["mu_d"])
    actor = TensorDictModule(nn.Linear(3, 2), in_keys=["obs"], out_keys=["mu_s"])
    loss_fn = DAggerLoRALoss(dagger, actor, teacher_coef=0.0)
    td = TensorDict({"obs": torch.randn(5, 3), ("aug", "flag"): torch.tensor([0, 0, 1, 0, 1]).bool()}, [5])
    with pytest.raises(KeyError, match=r"did not write \('dagger', 'loc'\)"):
        loss_fn(td)
    loss_fn.set_keys(dagger_loc="mu_d", loc="mu_s", is_mirrored=("aug", "flag"))
    keep = ~td["aug", "flag"]
    x = dagger(td.clone())["mu_d"][keep] - actor(td.clone())["mu_s"][keep]
    torch.testing.assert_close(loss_fn(td)["loss_dagger"], _hand_smooth_l2(x.detach(), 1.0))
    assert ("aug", "flag") in loss_fn.in_keys and "obs" in loss_fn.in_keys
    with pytest.raises(ValueError, match="not an accepted tensordict key"):
        loss_fn.set_keys(dagger_mean="x")


def test_reductions():
    student = _student("mlp")
    dagger = nets.make_dagger_network(student, dropout=0.0)
    _move_student(student)
    td = _batch()
    mean = DAggerLoRALoss(dagger, student, reduction="mean")(td)["loss_dagger"]
    total = DAggerLoRALoss(dagger, student, reduction="sum")(td)["loss_dagger"]
    none = DAggerLoRALoss(dagger, student, reduction="none")(td)["loss_dagger"]
    assert none.shape == (16, A)
    torch.testing.assert_close(none.mean(), mean)
    torch.testing.assert_close(none.sum(), total)


@pytest.mark.parametrize(
    "kwargs,match",
    [({"teacher_coef": 1.5}, "teacher_coef"), ({"delta": 0.0}, "delta"), ({"reduction": "max"}, "reduction")],
)
def test_bad_arguments_raise(kwargs, match):
    student = _student("mlp")
    with pytest.raises(ValueError, match=match):
        DAggerLoRALoss(nets.make_dagger_network(student), student, **kwargs)


@pytest.mark.parametrize("backbone", BACKBONES)
def test_composes_with_mmppo_loss_and_a_collector_policy(backbone):
    """Stage-2 wiring on both backbones: collect with (student, dagger), then the two losses each
    send gradient to their own parameters only (one backward each, separate optimizers)."""
    from tensordict.nn import TensorDictSequential
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    from torchrl_mmppo.objectives import MMPPOLoss

    student = _trained_student(backbone)
    critic = nets.make_critic(_spec(), backbone="mlp", hidden_sizes=(16,))
    dagger = nets.make_dagger_network(student)
    _drift_student(student, backbone)
    td = _batch()
    with set_exploration_type(ExplorationType.RANDOM), torch.no_grad():
        td = TensorDictSequential(student, dagger, critic)(td)
    td["advantage"] = torch.randn(16, 1)
    td["value_target"] = torch.randn(16, 1)
    ppo = MMPPOLoss(student, critic, dagger_network=dagger, teacher_coef_mode="original_kl", teacher_loss_coef=1.0)
    out = ppo(td)
    (out["loss_objective"] + out["loss_critic"] + out["loss_imitation"]).backward()
    lora = nets.lora_parameters(dagger)
    assert all(p.grad is None for p in lora)
    assert all(p.grad is not None for p in student.parameters())
    for p in student.parameters():
        p.grad = None
    DAggerLoRALoss(dagger, student)(td)["loss_dagger"].backward()
    assert all(p.grad is None for p in student.parameters())
    assert any(p.grad is not None and p.grad.abs().max() > 0 for p in lora)


def test_loss_runs_the_dagger_network_in_train_mode_and_restores_it():
    student = _student("mlp")
    dagger = nets.make_dagger_network(student, dropout=0.3)
    with torch.no_grad():
        for p in nets.lora_parameters(dagger):
            p.normal_(0.0, 0.1)
    loss_fn = DAggerLoRALoss(dagger, student)
    td = _batch()
    first, second = loss_fn(td)["loss_dagger"], loss_fn(td)["loss_dagger"]
    assert first.item() != second.item()  # LoRA dropout active inside the loss
    assert not any(m.training for m in dagger.modules())  # ...and eval mode restored
    no_dropout = nets.make_dagger_network(student, dropout=0.0)
    with torch.no_grad():
        for p in nets.lora_parameters(no_dropout):
            p.normal_(0.0, 0.1)
    loss_fn = DAggerLoRALoss(no_dropout, student)
    value = loss_fn(td)["loss_dagger"].item()
    assert value > 0 and value == loss_fn(td)["loss_dagger"].item()


@pytest.mark.parametrize("backbone", BACKBONES)
def test_student_loc_from_mmppo_loss_replaces_the_student_forward(backbone):
    """MMPPOLoss(return_student_loc=True) hands over the current student mean: DAggerLoRALoss then
    gives the same loss and LoRA gradients without running the student, and one backward of the
    summed losses gives each optimizer exactly the gradients of the separate backwards."""
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    from torchrl_mmppo.objectives import MMPPOLoss

    student = _trained_student(backbone)
    critic = nets.make_critic(_spec(), backbone="mlp", hidden_sizes=(16,))
    dagger = nets.make_dagger_network(student, dropout=0.0)
    _drift_student(student, backbone)
    td = _batch()
    with set_exploration_type(ExplorationType.RANDOM), torch.no_grad():
        td = critic(dagger(student(td)))
    td["advantage"] = torch.randn(16, 1)
    td["value_target"] = torch.randn(16, 1)
    td["is_mirrored"] = torch.arange(16) % 5 == 0
    ppo = MMPPOLoss(student, critic, teacher_loss_coef=1.0, return_student_loc=True)
    dagger_loss = DAggerLoRALoss(dagger, student, teacher_coef=0.5)
    assert "student_loc" in ppo.out_keys

    def grads(params):
        return [p.grad.clone() for p in params]

    lora, actor_critic = nets.lora_parameters(dagger), list(ppo.parameters())
    out = ppo(td)
    torch.testing.assert_close(out["student_loc"], _means(dagger_loss, td)[1])
    assert not out["student_loc"].requires_grad
    separate = dagger_loss(td)
    separate["loss_dagger"].backward()
    (out["loss_objective"] + out["loss_critic"] + out["loss_imitation"]).backward()
    expected_lora, expected_ac = grads(lora), grads(actor_critic)
    for p in lora + actor_critic:
        p.grad = None

    calls = []
    handle = student.module[0].module.register_forward_hook(lambda *a: calls.append(1))
    out = ppo(td)
    mb = td.clone().set("student_loc", out["student_loc"])
    fused = dagger_loss(mb)
    handle.remove()
    assert len(calls) == 1  # the ratio's forward only
    torch.testing.assert_close(fused["loss_dagger"], separate["loss_dagger"])
    (out["loss_objective"] + out["loss_critic"] + out["loss_imitation"] + fused["loss_dagger"]).backward()
    for got, want in zip(grads(lora) + grads(actor_critic), expected_lora + expected_ac):
        torch.testing.assert_close(got, want)


def test_student_loc_of_the_wrong_shape_is_named():
    student = _student("mlp")
    loss_fn = DAggerLoRALoss(nets.make_dagger_network(student), student)
    td = _batch().set("student_loc", torch.zeros(16, A + 1))
    with pytest.raises(ValueError, match="'student_loc' has shape"):
        loss_fn(td)
