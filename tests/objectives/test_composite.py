"""DAggerMMPPOLoss: the two losses composed, with outputs that sum and the schedule as the one gate."""
import pytest
import torch

from torchrl_mmppo.objectives import DAggerLoRALoss, DAggerMMPPOLoss, MMPPOLoss
from torchrl_mmppo.schedules import TeacherSchedule


@pytest.fixture
def parts(make_actor, make_critic, make_dagger_network, make_batch):
    actor, critic, dnet = make_actor(), make_critic(), make_dagger_network()
    ppo = MMPPOLoss(actor, critic, teacher_coef_mode="mse", teacher_loss_coef=0.5, return_student_loc=True)
    return ppo, DAggerLoRALoss(dnet, actor, teacher_coef=0.3), dnet, make_batch(actor=actor)


def _grads(module):
    return {n: None if p.grad is None else p.grad.clone() for n, p in module.named_parameters()}


def test_equals_the_two_losses_run_by_hand(parts):
    ppo, dagger, dnet, batch = parts
    by_hand = ppo(batch)
    by_hand.update(dagger(batch.clone().set("student_loc", by_hand["student_loc"])))
    sum(v for k, v in by_hand.items() if k.startswith("loss_")).backward()
    ppo_grads, dagger_grads = _grads(ppo), _grads(dnet)
    ppo.zero_grad(set_to_none=True)
    dnet.zero_grad(set_to_none=True)

    out = DAggerMMPPOLoss(ppo, dagger)(batch)
    assert set(out.keys()) == set(by_hand.keys())
    for key in by_hand.keys():
        torch.testing.assert_close(out[key], by_hand[key], rtol=0, atol=0)
    sum(v for k, v in out.items() if k.startswith("loss_")).backward()
    for got, want in ((_grads(ppo), ppo_grads), (_grads(dnet), dagger_grads)):
        for name, grad in want.items():
            if grad is None:
                assert got[name] is None, name
            else:
                torch.testing.assert_close(got[name], grad, rtol=0, atol=0)
    assert any(g is not None and bool(g.abs().sum() > 0) for g in dagger_grads.values())


def test_the_student_runs_once(parts):
    ppo, dagger, _, batch = parts
    calls = []
    linear = ppo.actor_network.module[0].module[0]  # the student's mean layer
    linear.register_forward_hook(lambda *_: calls.append(1))
    DAggerMMPPOLoss(ppo, dagger)(batch)
    assert len(calls) == 1


def test_schedule_is_the_one_gate(parts):
    ppo, dagger, dnet, batch = parts
    loss = DAggerMMPPOLoss(ppo, dagger)
    sched = TeacherSchedule(0.7, 0.4, teacher_apply_interval=2, teacher_update_interval=3)
    for k in range(6):
        flags = sched.apply(k, loss)
        assert loss.dagger_update == flags.dagger_update == ((k + 1) % 3 == 0)
        assert float(ppo.teacher_loss_coef) == pytest.approx(0.4 if (k + 1) % 2 == 0 else 0.0)
        assert float(dagger.teacher_coef) == pytest.approx(0.7)
        dnet.zero_grad(set_to_none=True)
        out = loss(batch)
        assert ("loss_dagger" in out.keys()) == flags.dagger_update
        assert ("loss_dagger" in loss.out_keys) == flags.dagger_update
        sum(v for key, v in out.items() if key.startswith("loss_")).backward()
        grads = [p.grad for p in dnet.parameters()]
        if flags.dagger_update:
            assert any(g is not None and bool(g.abs().sum() > 0) for g in grads)
        else:
            assert all(g is None for g in grads)  # an optimizer step leaves the DAgger network as it is
        if not flags.imitation_applies:
            assert float(out["loss_imitation"].detach()) == 0.0 and float(out["imitation"]) > 0
    with pytest.raises(ValueError, match="not both"):
        sched.apply(0, loss, dagger)


def test_invalid_parts(parts, make_actor, make_critic):
    ppo, dagger, _, _ = parts
    with pytest.raises(ValueError, match="return_student_loc=True"):
        DAggerMMPPOLoss(MMPPOLoss(make_actor(), make_critic(), teacher_loss_coef=1.0), dagger)
    with pytest.raises(TypeError, match="DAggerLoRALoss"):
        DAggerMMPPOLoss(ppo, ppo)
    with pytest.raises(TypeError, match="MMPPOLoss"):
        DAggerMMPPOLoss(dagger, dagger)


def test_kl_imitation_gradient_reaches_the_student_loc(make_actor, make_critic, make_dagger_network, make_batch):
    """``kl`` mode through the composed loss: ``loss_imitation`` = c * mean_rows(-log pi_S(a_D | s)) back-propagates
    into the student's mean layer as c * mean_rows((mu_S - a_D) / sigma_S^2) x^T, by hand (mu_S = W x + b)."""
    actor = make_actor()
    ppo = MMPPOLoss(actor, make_critic(), teacher_coef_mode="kl", teacher_loss_coef=0.5, return_student_loc=True)
    loss = DAggerMMPPOLoss(ppo, DAggerLoRALoss(make_dagger_network(), actor, teacher_coef=0.3))
    batch = make_batch(actor=actor)
    loss(batch)["loss_imitation"].backward()
    params = dict(loss.named_parameters())
    prefix = "ppo_loss.actor_network_params.module.0.module."
    weight, bias, log_scale = (params[prefix + name] for name in ("0.weight", "0.bias", "1.state_independent_scale"))
    x, a_d = batch["observation", "x"], batch["dagger", "action"]
    with torch.no_grad():
        g_loc = 0.5 * (x @ weight.T + bias - a_d) / log_scale.exp() ** 2 / len(x)  # d loss / d mu_S, [B, A]
    assert bool(g_loc.abs().min() > 1e-4)  # every row and action dim pulls on the mean
    torch.testing.assert_close(weight.grad, g_loc.T @ x, rtol=1e-5, atol=1e-7)
    torch.testing.assert_close(bias.grad, g_loc.sum(0), rtol=1e-5, atol=1e-7)
