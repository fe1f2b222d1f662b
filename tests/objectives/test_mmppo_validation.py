"""Bad arguments and bad batches are refused or named (issue 14, item 11), never turned into a wrong loss."""
import re
import warnings

import pytest
import torch

from torchrl_mmppo.objectives import DAggerLoRALoss, MMPPOLoss


@pytest.fixture
def nets(make_actor, make_critic, make_batch):
    actor, critic = make_actor(), make_critic()
    return actor, critic, make_batch(actor=actor)


@pytest.mark.parametrize("kwargs, message", [
    (dict(clip_epsilon=-0.2), r"clip_epsilon must be in \(0, 1\), got -0.2"),
    (dict(clip_epsilon=0.0), r"clip_epsilon must be in \(0, 1\)"),
    (dict(critic_coeff=-1.0), "critic_coeff must be a finite number >= 0, got -1.0"),
    (dict(entropy_coeff=-0.01), "entropy_coeff must be a finite number >= 0, got -0.01"),
    (dict(entropy_coeff=float("nan")), "entropy_coeff must be a finite number >= 0, got nan"),
    (dict(teacher_loss_coef=float("inf")), "teacher_loss_coef must be a finite number >= 0"),
])
def test_bad_coefficients_are_refused(nets, kwargs, message):
    """Before: accepted; a negative critic_coeff silently dropped the critic term."""
    actor, critic, _ = nets
    with pytest.raises(ValueError, match=message):
        MMPPOLoss(actor, critic, **kwargs)


def test_coefficients_set_after_construction_are_checked(nets):
    actor, critic, batch = nets
    loss = MMPPOLoss(actor, critic, teacher_coef_mode="mse", teacher_loss_coef=0.5)
    for name in ("teacher_loss_coef", "critic_coeff", "entropy_coeff"):
        with pytest.raises(ValueError, match=f"{name} must be a finite number >= 0, got -5.0"):
            setattr(loss, name, -5.0)
    assert float(loss.teacher_loss_coef) == 0.5
    loss.teacher_loss_coef = 2.0  # a valid value still updates the buffer in place
    assert float(loss.teacher_loss_coef) == 2.0
    off = MMPPOLoss(actor, critic)  # imitation disabled: setting its coefficient would do nothing
    with pytest.raises(ValueError, match="teacher_loss_coef is disabled"):
        off.teacher_loss_coef = 1.0


def test_dagger_teacher_coef_set_after_construction_is_checked(make_actor, make_dagger_network):
    loss = DAggerLoRALoss(make_dagger_network(), make_actor(), teacher_coef=0.8)
    with pytest.raises(ValueError, match=r"teacher_coef must be in \[0, 1\], got 5.0"):
        loss.teacher_coef = 5.0
    assert float(loss.teacher_coef) == pytest.approx(0.8)
    loss.teacher_coef = 0.3
    assert float(loss.teacher_coef) == pytest.approx(0.3)


def test_dagger_action_of_the_wrong_shape_is_refused(nets):
    """Before: a [N, 1] dagger action broadcast over the action dims into a wrong imitation loss."""
    actor, critic, batch = nets
    loss = MMPPOLoss(actor, critic, teacher_coef_mode="kl", teacher_loss_coef=1.0)
    batch.set(("dagger", "action"), batch.get(("dagger", "action"))[:, :1].clone())
    with pytest.raises(ValueError, match=r"\('dagger', 'action'\) has shape \(8, 1\) but the student's actions have shape \(8, 2\)"):
        loss(batch)


@pytest.mark.parametrize("shape", [(8, 3), (8, 2)])
def test_advantage_of_the_wrong_shape_is_refused(nets, shape):
    """Before: an [N, 3] advantage broadcast against the [N, 1] ratio into a wrong objective."""
    actor, critic, batch = nets
    batch.set("advantage", torch.randn(*shape))
    with pytest.raises(ValueError, match=rf"'advantage' has shape \({shape[0]}, {shape[1]}\); expected .* \(8, 1\)"):
        MMPPOLoss(actor, critic)(batch)


@pytest.mark.parametrize("key", ["advantage", ("observation", "x")])
def test_nan_input_is_named_once(nets, key):
    """Before: a NaN advantage or observation gave a NaN loss without a word."""
    actor, critic, batch = nets
    value = batch.get(key).clone()
    value[2] = float("nan")
    batch.set(key, value)
    loss = MMPPOLoss(actor, critic)
    with pytest.warns(RuntimeWarning, match=re.escape(f"input {key!r} holds ") + r"\d+ non-finite value"):
        out = loss(batch)
    assert not torch.isfinite(out["loss_objective"])
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # once per key: the second call is silent
        loss(batch)


def test_finite_batch_warns_nothing(nets):
    actor, critic, batch = nets
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        out = MMPPOLoss(actor, critic)(batch)
    assert torch.isfinite(out["loss_objective"])
