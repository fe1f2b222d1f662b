"""Bad arguments and bad batches are refused or named (issue 14, item 11), never turned into a wrong loss."""
import re
import warnings

import pytest
import torch

from tensordict import TensorDict
from torchrl.objectives import ClipPPOLoss

from torchrl_mmppo.objectives import DAggerLoRALoss, MMPPOLoss


@pytest.fixture
def nets(make_actor, make_critic, make_batch):
    actor, critic = make_actor(), make_critic()
    return actor, critic, make_batch(actor=actor)


@pytest.mark.parametrize("kwargs, message", [
    (dict(clip_epsilon=-0.2), r"clip_epsilon values must be non-negative, got \(-0.2, -0.2\)"),
    (dict(clip_epsilon=1.5), r"clip_epsilon low must be < 1"),
    (dict(clip_epsilon=float("nan")), "clip_epsilon must be a finite number, got nan"),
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


@pytest.mark.parametrize("clip_epsilon", [(-0.1, 0.2), (0.2, -0.1), (1.2, 0.3), (0.1, 0.2, 0.3)])
def test_asymmetric_clip_epsilon_errors_are_clip_ppo_losss(nets, clip_epsilon):
    """Before: MMPPOLoss said "must be in (0, 1)" where TorchRL's own suite expects ClipPPOLoss's
    "non-negative" (test_ppo_asymmetric_clip_epsilon_validation): same type, same message."""
    actor, critic, _ = nets
    with pytest.raises(ValueError) as theirs:
        ClipPPOLoss(actor, critic, clip_epsilon=clip_epsilon)
    with pytest.raises(ValueError) as ours:
        MMPPOLoss(actor, critic, clip_epsilon=clip_epsilon)
    assert str(ours.value) == str(theirs.value)
    if min(clip_epsilon) < 0:
        assert "non-negative" in str(ours.value)


@pytest.mark.parametrize("clip_epsilon", [(0.0, 0.2), (0.2, 1.5), 0.0])
def test_what_clip_ppo_loss_accepts_is_accepted(nets, clip_epsilon):
    """Before: refused by MMPPOLoss's (0, 1) rule though ClipPPOLoss takes them (a zero lower bound,
    a DAPO-style upper bound above 1); the losses then agree."""
    actor, critic, batch = nets
    theirs, ours = ClipPPOLoss(actor, critic, clip_epsilon=clip_epsilon), MMPPOLoss(actor, critic, clip_epsilon=clip_epsilon)
    torch.testing.assert_close(ours(batch.clone())["loss_objective"], theirs(batch.clone())["loss_objective"], rtol=0, atol=0)


def _rollout(actor, steps=6, seed=0):
    """One env's trajectory in a collector's layout (next observation = the following one), no advantage."""
    gen = torch.Generator().manual_seed(seed)
    obs = torch.randn(steps + 1, 3, generator=gen)
    done = torch.zeros(steps, 1, dtype=torch.bool)
    td = TensorDict({("observation", "x"): obs[:-1],
                     "next": {("observation", "x"): obs[1:], "reward": torch.randn(steps, 1, generator=gen),
                              "done": done, "terminated": done.clone()}}, [steps])
    with torch.no_grad():
        actor(td)
    return td


@pytest.mark.parametrize("drop", ["next", ("next", "reward"), ("next", "done"), ("next", "observation", "x")])
def test_a_batch_without_its_next_entries_is_named(nets, drop):
    """Before: AttributeError: 'NoneType' object has no attribute 'device', from inside TorchRL's GAE."""
    actor, critic, _ = nets
    batch = _rollout(actor).exclude(drop)
    with pytest.raises(KeyError, match=re.escape(repr(drop if isinstance(drop, tuple) else ("next", "reward")))) as err:
        MMPPOLoss(actor, critic)(batch)
    assert "value estimator (GAE)" in str(err.value) and "'advantage'" in str(err.value)
    stored = _rollout(actor).exclude(drop).set("advantage", torch.ones(6, 1)).set("value_target", torch.ones(6, 1))
    MMPPOLoss(actor, critic)(stored)  # with a stored advantage nothing under 'next' is read, as in ClipPPOLoss


def test_the_estimator_on_a_shuffled_batch_warns_once(nets):
    """Before: GAE ran silently over a shuffled mini-batch as if it were one trajectory."""
    actor, critic, _ = nets
    rollout = _rollout(actor)
    loss = MMPPOLoss(actor, critic)
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        loss(rollout.clone())  # a trajectory: no warning
    shuffled = rollout[torch.tensor([3, 0, 5, 1, 4, 2])]
    with pytest.warns(RuntimeWarning, match=r"at 5 of 5 steps that did not end an episode the next observation"):
        loss(shuffled.clone())
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        loss(shuffled.clone())  # once
