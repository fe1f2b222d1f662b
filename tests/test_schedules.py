"""Teacher and learning-rate schedules (spec section 5; regression item 11 of section 9)."""
import json
import math

import pytest
import torch
from tensordict.nn import AddStateIndependentNormalScale, TensorDictModule
from torch import nn
from torchrl.modules import IndependentNormal, ProbabilisticActor, ValueOperator

from torchrl_mmppo.objectives import MMPPOLoss
from torchrl_mmppo.schedules import (
    LR_SCHEDULES,
    AdaptiveKLLR,
    CosineDecayLR,
    FixedLR,
    LinearDecayLR,
    TeacherFlags,
    TeacherSchedule,
    make_lr_schedule,
)

torch.set_num_threads(1)


# ------------------------------------------------------------------------------ helpers
def _mmppo_loss(teacher_loss_coef=1.0):
    net = nn.Sequential(nn.Linear(3, 2), AddStateIndependentNormalScale(2))
    actor = ProbabilisticActor(
        TensorDictModule(net, [("observation", "x")], ["loc", "scale"]),
        in_keys=["loc", "scale"],
        distribution_class=IndependentNormal,
    )
    critic = ValueOperator(nn.Linear(3, 1), in_keys=[("observation", "x")])
    return MMPPOLoss(actor, critic, teacher_coef_mode="mse", teacher_loss_coef=teacher_loss_coef)


class _DaggerLossStub(nn.Module):
    """Stands in for DAggerLoRALoss: all the schedule touches is its ``teacher_coef`` buffer."""

    def __init__(self):
        super().__init__()
        self.register_buffer("teacher_coef", torch.tensor(1.0))


def _optimizer(*lrs):
    groups = [{"params": [nn.Parameter(torch.zeros(1))], "lr": lr} for lr in lrs]
    return torch.optim.SGD(groups, lr=lrs[0])


def _run_iterations(sched, n):
    """Step ``n`` learning iterations; return the lr of every group after each one."""
    seen = []
    for _ in range(n):
        sched.optimizer.step()  # a (gradient-free) optimizer step comes first in a real loop
        sched.step_iteration()
        seen.append([g["lr"] for g in sched.optimizer.param_groups])
    return seen


def _reference_loop(rho0, rho_range, rho_decay, rho_m, lam0, lam_range, lam_decay, lam_m, n, increase=False):
    """The reference's stateful update at the end of every iteration (the behaviour to reproduce)."""
    rho, lam, out = rho0, lam0, []
    for k in range(n):
        out.append((rho, lam))
        if (k + 1) % rho_m == 0:
            rho = max(rho_range[0], rho - (1 - rho_decay) * (rho_range[1] - rho_range[0]))
        if (k + 1) % lam_m == 0:
            if increase:
                lam = min(lam_range[1], lam + (1 - lam_decay) * (lam_range[1] - lam_range[0]))
            else:
                lam = max(lam_range[0], lam * lam_decay)
    return out


# ----------------------------------------------------------------------- teacher schedule
class TestTeacherSchedule:
    def test_gates(self):
        sched = TeacherSchedule(
            0.5, 0.1, teacher_supervising_intervals=3, teacher_apply_interval=2,
            teacher_updating_intervals=4, teacher_update_interval=3,
        )
        assert [k for k in range(12) if sched.imitation_applies(k)] == [3, 5, 7, 9, 11]
        assert [k for k in range(12) if sched.dagger_update(k)] == [5, 8, 11]

    def test_default_intervals(self):
        sched = TeacherSchedule(0.5, 0.1)
        assert [k for k in range(12) if sched.imitation_applies(k)] == [4, 9]
        assert all(sched.dagger_update(k) for k in range(12))

    def test_rho_linear_anneal_by_hand(self):
        sched = TeacherSchedule(0.8, 0.1, teacher_coef_range=(0.2, 0.8), teacher_coef_decay=0.9, teacher_coef_decay_interval=3)
        step = (1 - 0.9) * (0.8 - 0.2)
        for k, n in [(0, 0), (2, 0), (3, 1), (5, 1), (6, 2), (29, 9), (30, 10), (31, 10), (1000, 10)]:
            assert sched.rho(k) == pytest.approx(max(0.2, 0.8 - n * step)), k
        assert sched.rho(10_000) == pytest.approx(0.2) and sched.rho(10_000) >= 0.2

    def test_lambda_multiplicative_decay_by_hand(self):
        sched = TeacherSchedule(
            0.5, 0.5, teacher_loss_coef_range=(0.1, 1.0), teacher_loss_coef_decay=0.5, teacher_loss_coef_decay_interval=10
        )
        assert [sched.lambda_I(k) for k in (0, 9, 10, 19, 20, 29, 30, 500)] == [0.5, 0.5, 0.25, 0.25, 0.125, 0.125, 0.1, 0.1]

    @pytest.mark.parametrize("increase", [False, True])
    def test_pure_functions_match_the_stateful_reference(self, increase):
        kwargs = dict(
            teacher_coef_range=(0.2, 0.8), teacher_coef_decay=0.8, teacher_coef_decay_interval=7,
            teacher_loss_coef_range=(0.0001, 0.0025), teacher_loss_coef_decay=0.9 if increase else 0.7,
            teacher_loss_coef_decay_interval=5, teacher_loss_coef_direction="increase" if increase else "decay",
        )
        lam0 = 0.0001 if increase else 0.0025
        sched = TeacherSchedule(0.8, lam0, **kwargs)
        expected = _reference_loop(0.8, (0.2, 0.8), 0.8, 7, lam0, (0.0001, 0.0025), kwargs["teacher_loss_coef_decay"], 5, 120, increase)
        for k, (rho, lam) in enumerate(expected):
            assert sched.rho(k) == pytest.approx(rho, abs=1e-12), k
            assert sched.lambda_I(k) == pytest.approx(lam, abs=1e-12), k
        lams = [sched.lambda_I(k) for k in range(120)]
        assert lams[-1] == pytest.approx(0.0025 if increase else 0.0001)

    def test_constant_without_decay(self):
        sched = TeacherSchedule(0.3, 0.2, teacher_coef_decay_interval=1, teacher_loss_coef_decay_interval=1)
        assert {sched.rho(k) for k in range(50)} == {0.3} and {sched.lambda_I(k) for k in range(50)} == {0.2}

    def test_apply_writes_the_loss_buffers_in_place(self):
        loss, dagger = _mmppo_loss(), _DaggerLossStub()
        coef_buffer, rho_buffer = loss.teacher_loss_coef, dagger.teacher_coef
        sched = TeacherSchedule(
            0.8, 0.5, teacher_coef_range=(0.2, 0.8), teacher_coef_decay=0.5, teacher_coef_decay_interval=2,
            teacher_loss_coef_range=(0.1, 0.5), teacher_loss_coef_decay=0.5, teacher_loss_coef_decay_interval=2,
            teacher_apply_interval=2,
        )
        for k in range(8):
            values = sched.apply(k, loss, dagger)
            assert loss.teacher_loss_coef is coef_buffer and dagger.teacher_coef is rho_buffer
            expected_lambda = sched.lambda_I(k) if (k + 1) % 2 == 0 else 0.0
            assert float(coef_buffer) == pytest.approx(expected_lambda)
            assert float(rho_buffer) == pytest.approx(sched.rho(k))
            assert values == TeacherFlags(
                imitation_applies=(k + 1) % 2 == 0,
                dagger_update=True,
                teacher_coef=sched.rho(k),
                teacher_loss_coef=sched.lambda_I(k),
                imitation_coef=expected_lambda,
            )
        assert float(coef_buffer) == pytest.approx(0.1)  # k = 7: max(0.1, 0.5 * 0.5**3)
        assert sched.last_iteration == 7

    def test_disabled_is_plain_ppo(self):
        sched = TeacherSchedule()
        assert not sched.enabled
        assert not any(sched.imitation_applies(k) or sched.dagger_update(k) for k in range(20))
        assert sched.rho(3) is None and sched.lambda_I(3) is None
        loss = _mmppo_loss(teacher_loss_coef=0.7)
        sched.apply(4, loss)
        assert float(loss.teacher_loss_coef) == 0.0
        sched.apply(4, _mmppo_loss(teacher_loss_coef=None))  # nothing to write
        with pytest.raises(ValueError, match="teacher_coef=None"):
            sched.apply(4, loss, _DaggerLossStub())

    def test_enabled_needs_an_imitation_buffer(self):
        with pytest.raises(ValueError, match="teacher_loss_coef=None"):
            TeacherSchedule(0.5, 0.1).apply(4, _mmppo_loss(teacher_loss_coef=None))
        with pytest.raises(AttributeError, match="teacher_coef"):
            TeacherSchedule(0.5, 0.1).apply(4, None, nn.Module())

    @pytest.mark.parametrize(
        "args, kwargs, match",
        [
            ((0.5, None), {}, "together"),
            ((None, 0.1), {}, "together"),
            ((1.5, 0.1), {}, "teacher_coef"),
            ((0.5, -0.1), {}, "teacher_loss_coef"),
            ((0.5, 0.1), {"teacher_coef_range": (0.8, 0.2)}, "teacher_coef_range"),
            ((0.5, 0.1), {"teacher_coef_decay": 1.5}, "teacher_coef_decay"),
            ((0.5, 0.1), {"teacher_loss_coef_decay": -0.1}, "teacher_loss_coef_decay"),
            ((0.5, 0.1), {"teacher_coef_decay_interval": 0}, "teacher_coef_decay_interval"),
            ((0.5, 0.1), {"teacher_apply_interval": 0}, "teacher_apply_interval"),
            ((0.5, 0.1), {"teacher_update_interval": 2.5}, "teacher_update_interval"),
            ((0.5, 0.1), {"teacher_supervising_intervals": -1}, "teacher_supervising_intervals"),
            ((0.5, 0.1), {"teacher_loss_coef_direction": "up"}, "direction"),
            ((0.9, 0.1), {"teacher_coef_range": (0.2, 0.8), "teacher_coef_decay": 0.9}, "teacher_coef_range"),
        ],
    )
    def test_invalid_settings(self, args, kwargs, match):
        with pytest.raises(ValueError, match=match):
            TeacherSchedule(*args, **kwargs)

    def test_iteration_must_be_a_non_negative_int(self):
        with pytest.raises(ValueError, match="iteration"):
            TeacherSchedule(0.5, 0.1).rho(-1)

    def test_state_dict_round_trip(self):
        kwargs = dict(teacher_coef_range=(0.2, 0.8), teacher_coef_decay=0.5, teacher_coef_decay_interval=3)
        sched = TeacherSchedule(0.8, 0.1, **kwargs)
        sched.apply(41, _mmppo_loss())
        state = json.loads(json.dumps(sched.state_dict()))  # survives a JSON checkpoint (tuples -> lists)
        resumed = TeacherSchedule(0.8, 0.1, **kwargs)
        resumed.load_state_dict(state)
        assert resumed.last_iteration == 41 and resumed.rho(42) == sched.rho(42)
        other = TeacherSchedule(0.8, 0.1, teacher_coef_range=(0.2, 0.8), teacher_coef_decay=0.7, teacher_coef_decay_interval=3)
        with pytest.raises(ValueError, match="teacher_coef_decay"):
            other.load_state_dict(state)
        other.load_state_dict(state, strict=False)
        assert other.last_iteration == 41


# --------------------------------------------------------------------------- adaptive KL
class TestAdaptiveKLLR:
    def test_rule(self):
        sched = AdaptiveKLLR(_optimizer(1e-3), desired_kl=0.01)
        assert sched.needs_kl
        assert sched.step_minibatch(kl=0.03) == pytest.approx(1e-3 / 1.5)
        assert sched.step_minibatch(kl=0.004) == pytest.approx(1e-3)
        for kl in (0.01, 0.02, 0.005, 0.0):  # inside the band, on its edges, and a zero KL: unchanged
            assert sched.step_minibatch(kl=kl) == pytest.approx(1e-3)
        assert sched.step_minibatch(kl=torch.tensor(0.001)) == pytest.approx(1.5e-3)

    def test_floor_cap_and_all_groups(self):
        opt = _optimizer(1e-3, 2e-3)
        sched = AdaptiveKLLR(opt, lr=1e-3, desired_kl=0.01, min_lr=1e-4, max_lr=1e-2)
        for _ in range(30):
            sched.step_minibatch(kl=1.0)
        assert sched.lr == 1e-4 and [g["lr"] for g in opt.param_groups] == [1e-4, 1e-4]
        for _ in range(30):
            sched.step_minibatch(kl=1e-6)
        assert sched.lr == 1e-2 and [g["lr"] for g in opt.param_groups] == [1e-2, 1e-2]

    def test_restriction_epochs(self):
        sched = AdaptiveKLLR(
            _optimizer(1e-2), desired_kl=0.01, min_lr=1e-4, max_lr=1e-2,
            max_lr_after_certain_epoch=5e-3, max_lr_restriction_epoch=10,
            min_lr_after_certain_epoch=5e-5, min_lr_restriction_epoch=20,
        )
        assert sched.bounds(10) == (1e-4, 1e-2) and sched.bounds(11) == (1e-4, 5e-3)
        assert sched.bounds(20) == (1e-4, 5e-3) and sched.bounds(21) == (5e-5, 5e-3)
        assert sched.step_minibatch(kl=0.01, iteration=10) == 1e-2
        assert sched.step_minibatch(kl=0.01, iteration=11) == 5e-3  # clamped into the new cap
        for _ in range(40):
            sched.step_minibatch(kl=1.0, iteration=20)
        assert sched.lr == 1e-4
        for _ in range(40):
            sched.step_minibatch(kl=1.0, iteration=21)
        assert sched.lr == 5e-5
        # the internal counter follows step_iteration
        counted = AdaptiveKLLR(_optimizer(1e-2), max_lr_after_certain_epoch=5e-3, max_lr_restriction_epoch=2)
        _run_iterations(counted, 3)
        assert counted.iteration == 3 and counted.step_minibatch(kl=0.01) == 5e-3

    @pytest.mark.parametrize(
        "kwargs, match",
        [
            ({"lr": 1e-1}, r"\[min_lr, max_lr\]"),
            ({"lr": 1e-5}, r"\[min_lr, max_lr\]"),
            ({"min_lr": 1e-2, "max_lr": 1e-3, "lr": 5e-3}, r"\[min_lr, max_lr\]"),
            ({"desired_kl": 0.0}, "desired_kl"),
            ({"factor": 1.0}, "factor"),
            ({"max_lr_after_certain_epoch": 1e-5}, "floor"),
        ],
    )
    def test_invalid_settings(self, kwargs, match):
        with pytest.raises(ValueError, match=match):
            AdaptiveKLLR(_optimizer(1e-3), **kwargs)

    def test_needs_a_finite_kl(self):
        sched = AdaptiveKLLR(_optimizer(1e-3))
        with pytest.raises(ValueError, match="KL"):
            sched.step_minibatch()
        with pytest.raises(ValueError, match="finite"):
            sched.step_minibatch(kl=float("nan"))

    def test_state_dict_round_trip(self):
        sched = AdaptiveKLLR(_optimizer(1e-3))
        sched.step_minibatch(kl=1.0)
        _run_iterations(sched, 2)
        resumed = AdaptiveKLLR(_optimizer(1e-3))
        resumed.load_state_dict(sched.state_dict())
        assert resumed.lr == sched.lr == resumed.optimizer.param_groups[0]["lr"] and resumed.iteration == 2


# -------------------------------------------------------------------- linear and cosine (item 11)
@pytest.mark.parametrize("name", ["linear", "cosine"])
def test_regression_11_decay_over_total_iterations(name):
    """Never negative, never below min_lr, monotone, min_lr exactly after the LAST iteration, and flat after."""
    total, lr0, min_lr = 10, 1e-3, 1e-5
    sched = make_lr_schedule(name, _optimizer(lr0), total_iterations=total, min_lr=min_lr)
    seen = [lr[0] for lr in _run_iterations(sched, 3 * total)]
    assert all(lr >= min_lr > 0 for lr in seen)
    assert all(a >= b for a, b in zip(seen, seen[1:]))
    assert seen[total - 2] > min_lr  # not reached early (the reference stepped per mini-batch against epochs)
    assert seen[total - 1] == pytest.approx(min_lr) and set(seen[total - 1:]) == {seen[total - 1]}
    for k, lr in enumerate(seen, start=1):
        p = min(k, total) / total
        shape = 1 - p if name == "linear" else 0.5 * (1 + math.cos(math.pi * p))
        assert lr == pytest.approx(min_lr + (lr0 - min_lr) * shape, rel=1e-9, abs=1e-15)


@pytest.mark.parametrize("cls", [LinearDecayLR, CosineDecayLR])
def test_decay_every_group_and_zero_floor(cls):
    sched = cls(_optimizer(1e-3, 4e-3), total_iterations=5)
    first = sched.optimizer.param_groups[0]["lr"], sched.optimizer.param_groups[1]["lr"]
    assert first == (1e-3, 4e-3)
    seen = _run_iterations(sched, 8)
    assert seen[4] == [0.0, 0.0] and seen[7] == [0.0, 0.0]
    assert all(lr >= 0 for step in seen for lr in step)
    assert seen[1][1] == pytest.approx(4 * seen[1][0])


@pytest.mark.parametrize("name", ["linear", "cosine"])
def test_decay_resume(name):
    straight = make_lr_schedule(name, _optimizer(1e-3), total_iterations=12, min_lr=1e-4)
    expected = _run_iterations(straight, 12)
    first = make_lr_schedule(name, _optimizer(1e-3), total_iterations=12, min_lr=1e-4)
    _run_iterations(first, 5)
    state = first.state_dict()
    resumed = make_lr_schedule(name, _optimizer(1e-3), total_iterations=12, min_lr=1e-4)
    resumed.load_state_dict(state)
    assert resumed.iteration == 5 and resumed.lr == pytest.approx(expected[4][0])
    assert [lr[0] for lr in _run_iterations(resumed, 7)] == pytest.approx([lr[0] for lr in expected[5:]])


def test_decay_invalid_settings():
    with pytest.raises(ValueError, match="min_lr"):
        LinearDecayLR(_optimizer(1e-3), 10, min_lr=1e-2)
    with pytest.raises(ValueError, match="total_iterations"):
        CosineDecayLR(_optimizer(1e-3), 0)
    with pytest.raises(ValueError, match="total_iterations"):
        make_lr_schedule("linear", _optimizer(1e-3))


def test_fixed_lr():
    sched = make_lr_schedule("fixed", _optimizer(0.1), lr=1e-3)
    assert isinstance(sched, FixedLR) and not sched.needs_kl
    sched.step_minibatch(kl=5.0)
    assert [lr[0] for lr in _run_iterations(sched, 5)] == [1e-3] * 5


def test_make_lr_schedule_names():
    assert {type(make_lr_schedule(n, _optimizer(1e-3), total_iterations=3)) for n in LR_SCHEDULES} == {
        FixedLR, AdaptiveKLLR, LinearDecayLR, CosineDecayLR,
    }
    with pytest.raises(ValueError) as err:
        make_lr_schedule("step", _optimizer(1e-3))
    for name in ("fixed", "adaptive", "linear", "cosine"):
        assert repr(name) in str(err.value)


# --------------------------------------------------------------------------- adaptive KL, one decision per update
class TestAdaptiveKLPerIteration:
    def test_minibatch_rule_climbs_within_an_update_and_ends_at_the_floor(self):
        # the KL against the behaviour policy is 0 at the first mini-batch and grows with every step:
        # the per-mini-batch rule raises the lr early and lowers it late, ending each update at min_lr
        sched = AdaptiveKLLR(_optimizer(5e-5), desired_kl=0.01, min_lr=5e-5, max_lr=1e-2)
        kls = [0.0, 0.001, 0.002, 0.004, 0.008, 0.015, 0.025, 0.03, 0.03, 0.03, 0.03, 0.03, 0.03, 0.03]
        used = []
        for kl in kls:
            used.append(sched.lr)
            sched.step_minibatch(kl)
        assert max(used) == pytest.approx(5e-5 * 1.5 ** 3)  # kl 0.0 leaves it; 0.001, 0.002, 0.004 raise it
        assert sched.lr == pytest.approx(5e-5)

    def test_iteration_rule_holds_the_lr_within_an_update(self):
        opt = _optimizer(1e-3)
        sched = AdaptiveKLLR(opt, desired_kl=0.01, decide="iteration")
        for kl in (0.0, 0.001, 0.03):
            assert sched.step_minibatch(kl) == 1e-3
            assert opt.param_groups[0]["lr"] == 1e-3
        assert sched.step_iteration() == pytest.approx(1e-3 / 1.5)  # last KL 0.03 > 2 * 0.01
        for kl in (0.0, 0.002):
            sched.step_minibatch(kl)
        assert sched.step_iteration() == pytest.approx(1e-3)  # last KL 0.002 < 0.005: raised again
        sched.step_minibatch(0.01)
        assert sched.step_iteration() == pytest.approx(1e-3)  # within [desired/2, 2 desired]: unchanged
        assert sched.iteration == 3

    def test_iteration_rule_without_minibatches_keeps_the_lr(self):
        sched = AdaptiveKLLR(_optimizer(1e-3), decide="iteration")
        assert sched.step_iteration() == 1e-3

    def test_unknown_decision_names_the_valid_ones(self):
        with pytest.raises(ValueError, match=r"decide must be one of \['minibatch', 'iteration'\]"):
            AdaptiveKLLR(_optimizer(1e-3), decide="epoch")
