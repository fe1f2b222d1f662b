import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import AddStateIndependentNormalScale, TensorDictModule
from torch import nn
from torch.distributions import Independent, Normal
from torchrl.data import LazyTensorStorage, ReplayBuffer, TensorDictReplayBuffer
from torchrl.data.replay_buffers import SamplerWithoutReplacement
from torchrl.modules import IndependentNormal, ProbabilisticActor, ValueOperator

from torchrl_mmppo.envs.mirror import MirrorOperator, TermMirror
from torchrl_mmppo.transforms import SymmetryAugment
from torchrl_mmppo.objectives.mirror import mirror_loss

torch.set_num_threads(1)
OBS, ACT = 4, 3


def operator():
    """A small embodiment: obs ``[l, r, lateral, up]``, ref ``[l, r]``, action ``[l, r, lateral]``."""
    return MirrorOperator(
        {"q": TermMirror.from_pairs(OBS, swap=[(0, 1)], negate=[2])},
        action=TermMirror.from_pairs(ACT, swap=[(0, 1)], negate=[2]),
        ref_observation={"target": TermMirror.from_pairs(2, swap=[(0, 1)])},
        privileged={"height": TermMirror.identity(1)},
        amp=TermMirror.from_pairs(2, swap=[(0, 1)], negate=[1]),
    )


def matrix(m: TermMirror) -> torch.Tensor:
    """The matrix ``M`` with ``m(x) = M x``."""
    return m(torch.eye(m.dim)).T


def linear_actor(kind: str, seed: int = 0):
    """A Gaussian actor over ``("observation", "q")`` whose mean is ``W q + b``: generic, equivariant or invariant."""
    op = operator()
    gen = torch.Generator().manual_seed(seed)
    w, b = torch.randn(ACT, OBS, generator=gen), torch.randn(ACT, generator=gen)
    mo, ma = matrix(op.terms["observation"]["q"]), matrix(op.action)
    if kind == "equivariant":  # W M_o = M_a W
        w, b = 0.5 * (w + ma @ w @ mo), 0.5 * (b + ma @ b)
    elif kind == "invariant":  # W M_o = W
        w = 0.5 * (w + w @ mo)
    linear = nn.Linear(OBS, ACT)
    scale = AddStateIndependentNormalScale(ACT, scale_lb=1e-3)
    with torch.no_grad():
        linear.weight.copy_(w)
        linear.bias.copy_(b)
        s = torch.randn(ACT, generator=gen) * 0.2
        scale.state_independent_scale.copy_(0.5 * (s + s[op.action.perm]) if kind == "equivariant" else s)
    return ProbabilisticActor(
        TensorDictModule(nn.Sequential(linear, scale), [("observation", "q")], ["loc", "scale"]),
        in_keys=["loc", "scale"], distribution_class=IndependentNormal, return_log_prob=True,
    )


def ppo_batch(b=6, seed=1, actor=None):
    g = torch.Generator().manual_seed(seed)
    r = lambda *s: torch.randn(*s, generator=g)  # noqa: E731
    td = TensorDict(
        {
            "observation": {"q": r(b, OBS)},
            "ref_observation": {"target": r(b, 2)},
            "privileged": {"height": r(b, 1)},
            "ref_mask": torch.rand(b, generator=g) > 0.3,
            "amp_observation": r(b, 2),
            "loc": r(b, ACT),
            "scale": r(b, ACT).exp(),
            "action": r(b, ACT),
            "action_log_prob": r(b),
            "state_value": r(b, 1),
            "advantage": r(b, 1),
            "value_target": r(b, 1),
            "dagger": {"loc": r(b, ACT), "scale": r(b, ACT).exp(), "action": r(b, ACT)},
            "next": {"observation": {"q": r(b, OBS)}, "amp_observation": r(b, 2), "reward": r(b, 1),
                     "done": torch.zeros(b, 1, dtype=torch.bool)},
        },
        [b],
    )
    if actor is not None:
        with torch.no_grad():
            actor(td)
    return td


# --- regression spec 9 item 8: augmentation doubles ------------------------------------------------


def test_augmentation_doubles_the_batch():
    op, batch = operator(), ppo_batch()
    before = batch.clone()
    out = SymmetryAugment(op)(batch)
    assert out.batch_size == (12,)
    assert out["is_mirrored"].tolist() == [False] * 6 + [True] * 6
    assert (out[:6].exclude("is_mirrored") == before).all(), "the first half is the original batch"
    assert (batch == before).all() and "is_mirrored" not in batch.keys(), "the input is not modified"
    m = out[6:]
    torch.testing.assert_close(m["observation", "q"], op.terms["observation"]["q"](before["observation", "q"]))
    torch.testing.assert_close(m["next", "observation", "q"], op.terms["observation"]["q"](before["next", "observation", "q"]))
    torch.testing.assert_close(m["ref_observation", "target"], before["ref_observation", "target"].flip(-1))
    torch.testing.assert_close(m["action"], op.action(before["action"]))
    torch.testing.assert_close(m["loc"], op.action(before["loc"]))
    torch.testing.assert_close(m["scale"], before["scale"][:, op.action.perm])
    torch.testing.assert_close(m["amp_observation"], op.amp(before["amp_observation"]))
    assert not torch.equal(m["action"], before["action"])


def test_reused_entries_equal_the_originals():
    out = SymmetryAugment(operator())(ppo_batch())
    for key in ["action_log_prob", "state_value", "advantage", "value_target", "ref_mask", ("next", "reward"),
                ("next", "done"), ("privileged", "height")]:
        assert torch.equal(out[6:][key], out[:6][key]), key


@pytest.mark.parametrize("action_offset", [0.0, 0.3])
def test_old_log_prob_is_exact_for_the_mirrored_half(action_offset):
    """The mirror is an isometry of the diagonal Gaussian: reusing action_log_prob is exact, not an approximation.

    Also with an affine action mirror (an offset on a negated entry, as for an asymmetric joint range).
    """
    actor = linear_actor("generic")
    batch = ppo_batch(actor=actor)
    op = operator()
    op.action = TermMirror([1, 0, 2], [1.0, 1.0, -1.0], [0.0, 0.0, action_offset])
    m = SymmetryAugment(op)(batch)[6:]
    torch.testing.assert_close(m["action"][:, 2], action_offset - batch["action"][:, 2])
    log_prob = Independent(Normal(m["loc"], m["scale"]), 1).log_prob(m["action"])
    torch.testing.assert_close(log_prob, batch["action_log_prob"])


def test_augmenting_twice_or_without_batch_dims_is_refused():
    augment = SymmetryAugment(operator())
    with pytest.raises(ValueError, match="augment twice"):
        augment(augment(ppo_batch()))
    with pytest.raises(ValueError, match="batch dimension"):
        augment(ppo_batch()[0])
    with pytest.raises(KeyError, match="'observation', 'extra'"):
        augment(ppo_batch().set(("observation", "extra"), torch.zeros(6, 1)))
    with pytest.raises(TypeError, match="MirrorOperator"):
        SymmetryAugment(lambda td: td)


def test_works_on_collector_shaped_batches():
    batch = ppo_batch(b=12).reshape(3, 4)
    out = SymmetryAugment(operator())(batch)
    assert out.batch_size == (6, 4) and out["is_mirrored"][3:].all() and not out["is_mirrored"][:3].any()


# --- regression spec 9 item 8: equivariance, not invariance, is enforced ---------------------------


def test_equivariant_actor_has_zero_mirror_loss():
    op, actor = operator(), linear_actor("equivariant")
    assert mirror_loss(actor, ppo_batch(), op).item() == pytest.approx(0.0, abs=1e-10)


def test_invariant_actor_is_penalised():
    op = operator()
    actor = linear_actor("invariant")
    batch = ppo_batch()
    with torch.no_grad():
        mirrored = op.mirror_tensordict(batch.select("observation"), action_keys=())
        torch.testing.assert_close(actor(mirrored.clone())["loc"], actor(batch.select("observation").clone())["loc"])
    assert mirror_loss(actor, batch, op).item() > 1e-2
    assert mirror_loss(linear_actor("generic"), batch, op).item() > 1e-2


def test_mirror_loss_trains_the_actor():
    op, actor = operator(), linear_actor("generic")
    loss = mirror_loss(actor, ppo_batch(), op)
    loss.backward()
    assert actor.module[0].module[0].weight.grad.abs().sum() > 0


# --- replay buffers -------------------------------------------------------------------------------


def test_as_replay_buffer_transform():
    rb = ReplayBuffer(storage=LazyTensorStorage(6), sampler=SamplerWithoutReplacement(), batch_size=3,
                      transform=SymmetryAugment(operator()))
    rb.extend(ppo_batch())
    sample = rb.sample()
    assert sample.batch_size == (6,) and sample["is_mirrored"].sum().item() == 3
    torch.testing.assert_close(sample[3:]["action"], operator().action(sample[:3]["action"]))


def test_on_tensordict_replay_buffer_samples():
    augment = SymmetryAugment(operator())
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(6), sampler=SamplerWithoutReplacement(), batch_size=3)
    rb.extend(ppo_batch())
    out = augment(rb.sample())
    assert out.batch_size == (6,)
    assert torch.equal(out[3:]["index"], out[:3]["index"])
    # Documented limitation: TensorDictReplayBuffer writes "index" after its transform, so a doubling
    # transform= fails there; apply the augment to the sample instead (above).
    rb_with_transform = TensorDictReplayBuffer(storage=LazyTensorStorage(6), batch_size=3, transform=augment)
    rb_with_transform.extend(ppo_batch())
    with pytest.raises(RuntimeError, match="shape mismatch"):
        rb_with_transform.sample()


# --- mirrored rows never reach the imitation / DAgger terms (real MMPPOLoss) ------------------------


def test_mirrored_rows_never_reach_the_imitation_term():
    from torchrl_mmppo.objectives import MMPPOLoss

    op = operator()
    actor = linear_actor("equivariant")
    critic = ValueOperator(nn.Linear(OBS, 1), in_keys=[("observation", "q")])
    batch = ppo_batch(actor=actor)
    augmented = SymmetryAugment(op)(batch)
    augmented[6:]["dagger", "loc"].add_(100.0)  # garbage where the DAgger data of mirrored rows would be
    augmented[6:]["dagger", "action"].add_(100.0)
    for mode in ["kl", "mse"]:
        loss = MMPPOLoss(actor, critic, teacher_coef_mode=mode, teacher_loss_coef=1.0, mirror=op, mirror_loss_coeff=1.0)
        ref = loss(batch.clone())
        out = loss(augmented.clone())
        torch.testing.assert_close(out["imitation"], ref["imitation"])
        leaked = loss(augmented.clone().exclude("is_mirrored"))
        assert (leaked["imitation"] - ref["imitation"]).abs() > 1.0, "without the flag the garbage would leak in"
        # The PPO terms see both halves; for an equivariant actor the mirrored half has the same ratio.
        torch.testing.assert_close(out["loss_objective"], ref["loss_objective"])
        assert out["loss_mirror"].item() == pytest.approx(0.0, abs=1e-10)


# --- issue 14: a batch without the keys the operator mirrors is refused, naming the key ----------------


@pytest.mark.parametrize("missing", ["action", "observation", "ref_observation", "privileged"])
def test_missing_mirrored_key_is_named(missing):
    """Before: the missing part was skipped and the "mirrored" half kept it un-mirrored."""
    batch = ppo_batch().exclude(missing)
    with pytest.raises(KeyError, match=f"the batch has no '{missing}'"):
        SymmetryAugment(operator())(batch)


def test_action_under_another_key_is_refused_then_accepted_when_named():
    batch = ppo_batch()
    batch.rename_key_("action", "act")
    with pytest.raises(KeyError, match="the batch has no 'action' to mirror.*pass it first in action_keys"):
        SymmetryAugment(operator())(batch)
    out = SymmetryAugment(operator(), action_keys=("act", "loc"))(batch)
    torch.testing.assert_close(out[6:]["act"], operator().action(batch["act"]))


def test_optional_action_keys_may_be_absent():
    batch = ppo_batch().exclude("loc")
    out = SymmetryAugment(operator())(batch)
    assert out.batch_size == (12,) and "loc" not in out.keys()
