"""``MMPPOLoss(teacher_loss_coef=None)`` is a drop-in ``ClipPPOLoss``: every construction and call
pattern of TorchRL's own PPO tests (``test/objectives/test_ppo.py``) behaves the same: the same
outputs bit for bit, the same gradients, the same keys and state, and the same errors.

The networks follow TorchRL's test mocks: a ``TanhNormal`` actor over ``NormalParamExtractor``, a
linear critic, a shared-trunk ``ActorValueOperator``, and a composite action distribution.
"""
import functools
import inspect

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import CompositeDistribution, NormalParamExtractor, TensorDictModule
from torch import nn
from torchrl.data import Bounded, Composite
from torchrl.modules import ActorValueOperator, ProbabilisticActor, TanhNormal, ValueOperator
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.utils import ValueEstimators

from torchrl_mmppo.objectives import MMPPOLoss

OBS, ACT, B, T = 3, 4, 6, 5
# the mock batches' next observations are random, not the following step's: MMPPOLoss warns (once) when its
# value estimator runs on them, where ClipPPOLoss says nothing; the outputs are still compared bit for bit
NOT_A_TRAJECTORY = pytest.mark.filterwarnings("ignore:MMPPOLoss. the batch has no 'advantage'")


def _actor(composite=False, seed=0):
    torch.manual_seed(seed)
    spec = Bounded(-torch.ones(ACT), torch.ones(ACT), (ACT,))
    net = nn.Sequential(nn.Linear(OBS, 2 * ACT), NormalParamExtractor())
    if composite:
        dist = functools.partial(
            CompositeDistribution, distribution_map={"action1": TanhNormal}, name_map={"action1": ("action", "action1")}
        )
        module = TensorDictModule(net, ["observation"], [("params", "action1", "loc"), ("params", "action1", "scale")])
        return ProbabilisticActor(module, in_keys=["params"], distribution_class=dist, return_log_prob=True,
                                  spec=Composite({"action": {"action1": spec}}))
    module = TensorDictModule(net, ["observation"], ["loc", "scale"])
    return ProbabilisticActor(module, in_keys=["loc", "scale"], distribution_class=TanhNormal, return_log_prob=True, spec=spec)


def _critic(seed=1):
    torch.manual_seed(seed)
    return ValueOperator(nn.Linear(OBS, 1), in_keys=["observation"])


def _shared(seed=2):
    torch.manual_seed(seed)
    trunk = TensorDictModule(nn.Linear(OBS, 5), ["observation"], ["hidden"])
    head = TensorDictModule(nn.Sequential(nn.Linear(5, 2 * ACT), NormalParamExtractor()), ["hidden"], ["loc", "scale"])
    actor = ProbabilisticActor(head, in_keys=["loc", "scale"], distribution_class=TanhNormal, return_log_prob=True)
    model = ActorValueOperator(trunk, actor, ValueOperator(nn.Linear(5, 1), in_keys=["hidden"]))
    return model.get_policy_operator(), model.get_value_operator()


def _data(batch=(B,), composite=False, seed=3, with_value=True, with_advantage=True):
    """A PPO batch in TorchRL's mock layout (with ``next`` for the value estimators)."""
    gen = torch.Generator().manual_seed(seed)

    def rnd(*shape):
        return torch.randn(*batch, *shape, generator=gen)

    action = rnd(ACT).clamp(-0.99, 0.99)
    td = TensorDict(
        {
            "observation": rnd(OBS),
            "next": {"observation": rnd(OBS), "reward": rnd(1), "done": torch.zeros(*batch, 1, dtype=torch.bool),
                     "terminated": torch.zeros(*batch, 1, dtype=torch.bool)},
            "action_log_prob": rnd() / 10 - 2.0,
        },
        batch,
    )
    if composite:
        td.set(("action", "action1"), action)
        td.set(("action", "action1_log_prob"), td.pop("action_log_prob"))
    else:
        td.set("action", action)
        td.set("loc", rnd(ACT))
        td.set("scale", rnd(ACT).abs() + 0.1)
    if with_advantage:
        td.set("advantage", rnd(1))
        td.set("value_target", rnd(1))
    if with_value:
        td.set("state_value", rnd(1))
    return td


def _outcome(fn):
    """``("ok", value)`` or ``("raised", type, message)``: what a call did."""
    try:
        return ("ok", fn())
    except Exception as err:  # noqa: BLE001 (the comparison is the point)
        return ("raised", type(err), str(err))


def _assert_same_construction(make, **kwargs):
    ref = _outcome(lambda: ClipPPOLoss(*make(), **kwargs))
    ours = _outcome(lambda: MMPPOLoss(*make(), teacher_loss_coef=None, **kwargs))
    assert ref[0] == ours[0], (ref, ours)
    if ref[0] == "raised":
        assert ours[1:] == ref[1:]
        return None, None
    ref, ours = ref[1], ours[1]
    assert ours.in_keys == ref.in_keys and ours.out_keys == ref.out_keys
    assert {k: v for k, v in vars(ours.tensor_keys).items() if k in vars(ref.tensor_keys)} == vars(ref.tensor_keys)
    assert set(ours.state_dict()) == set(ref.state_dict())
    assert [n for n, _ in ours.named_parameters()] == [n for n, _ in ref.named_parameters()]
    for (name, b_ref), (_, b_ours) in zip(ref.named_buffers(), ours.named_buffers()):
        torch.testing.assert_close(b_ours, b_ref, rtol=0, atol=0, msg=name)
    return ref, ours


def _assert_same_call(ref, ours, data, prepare=None, seed=0):
    """Same output keys and values, bit for bit, and the same gradients of the summed loss terms."""
    results = []
    for loss in (ref, ours):
        if prepare is not None:
            prepare(loss)
        torch.manual_seed(seed)  # Monte-Carlo entropy draws the same samples
        results.append(_outcome(lambda loss=loss: loss(data.clone())))
    (kind_ref, *rest_ref), (kind_ours, *rest_ours) = results
    assert kind_ref == kind_ours, (results[0], results[1])
    if kind_ref == "raised":
        assert rest_ours == rest_ref
        return None
    out_ref, out_ours = rest_ref[0], rest_ours[0]
    assert set(out_ours.keys(True, True)) == set(out_ref.keys(True, True))
    for key in out_ref.keys(True, True):
        torch.testing.assert_close(out_ours[key], out_ref[key], rtol=0, atol=0, msg=str(key))
    grads = []
    for loss, out in ((ref, out_ref), (ours, out_ours)):
        loss.zero_grad(set_to_none=True)
        total = sum(v.sum() for k, v in out.items() if k.startswith("loss_"))
        total.backward()
        grads.append({n: p.grad for n, p in loss.named_parameters()})
    for name, grad in grads[0].items():
        if grad is None:
            assert grads[1][name] is None, name
        else:
            torch.testing.assert_close(grads[1][name], grad, rtol=0, atol=0, msg=name)
    assert any(g is not None and bool(g.abs().sum() > 0) for g in grads[0].values())
    return out_ref


# ---------------------------------------------------------------------------------- signature
def test_every_inherited_default_is_clip_ppo_loss_default():
    ours, ref = inspect.signature(MMPPOLoss.__init__).parameters, inspect.signature(ClipPPOLoss.__init__).parameters
    for name, param in ours.items():
        if name in ref and name not in ("self", "kwargs"):
            assert param.default == ref[name].default, name
    own = {"dagger_network", "teacher_coef_mode", "teacher_loss_coef", "huber_delta", "mirror_loss_coeff", "mirror",
           "return_student_loc", "return_behavior_kl"}
    assert set(ours) - set(ref) == own  # every other argument reaches ClipPPOLoss untouched (**kwargs)


# --------------------------------------------------------------------- construction x call
CONSTRUCTIONS = {
    "defaults": {},
    "clip_epsilon": dict(clip_epsilon=0.1),
    "asymmetric_clip": dict(clip_epsilon=(0.1, 0.3)),
    "asymmetric_clip_with_float_value_clip": dict(clip_epsilon=(0.1, 0.3), clip_value=0.2),
    "asymmetric_clip_with_value_clip_true": dict(clip_epsilon=(0.1, 0.3), clip_value=True),
    "bad_asymmetric_clip": dict(clip_epsilon=(0.1, 0.2, 0.3)),
    "clip_value_true": dict(clip_value=True),
    "clip_value_false": dict(clip_value=False),
    "clip_value_float": dict(clip_value=0.5),
    "clip_value_tensor": dict(clip_value=torch.tensor(0.5)),
    "no_entropy_bonus": dict(entropy_bonus=False),
    "entropy_coeff": dict(entropy_coeff=0.05),
    "samples_mc_entropy": dict(samples_mc_entropy=3),
    "critic_coeff": dict(critic_coeff=0.5),
    "critic_coeff_zero": dict(critic_coeff=0.0),
    "l1": dict(loss_critic_type="l1"),
    "l2": dict(loss_critic_type="l2"),
    "smooth_l1": dict(loss_critic_type="smooth_l1"),
    "bad_critic_type": dict(loss_critic_type="huber2"),
    "normalize_advantage": dict(normalize_advantage=True),
    "normalize_advantage_exclude_dims": dict(normalize_advantage=True, normalize_advantage_exclude_dims=(1,)),
    "reduction_none": dict(reduction="none"),
    "reduction_mean": dict(reduction="mean"),
    "reduction_sum": dict(reduction="sum"),
    "separate_losses": dict(separate_losses=True),
    "not_functional": dict(functional=False),
    "max_importance_ratio": dict(max_importance_ratio=1.5),
    "device": dict(device="cpu"),
    "removed_critic_coef": dict(critic_coef=0.5),
}


@pytest.mark.parametrize("batch", [(B,), (2, T)], ids=["flat", "time"])
@pytest.mark.parametrize("name", list(CONSTRUCTIONS))
def test_same_as_clip_ppo_loss(name, batch):
    ref, ours = _assert_same_construction(lambda: (_actor(), _critic()), **CONSTRUCTIONS[name])
    if ref is None:
        return
    _assert_same_call(ref, ours, _data(batch))
    _assert_same_call(ref, ours, _data(batch, with_value=False))  # no stored state_value


@pytest.mark.parametrize("kwargs", [{}, dict(clip_value=0.5), dict(loss_critic_type="l2")])
def test_without_critic_network(kwargs):
    ref, ours = _assert_same_construction(lambda: (_actor(), None), **kwargs)
    out = _assert_same_call(ref, ours, _data())
    assert "loss_critic" not in out.keys()
    assert _assert_same_call(ref, ours, _data(with_advantage=False)) is None  # both raise: no critic


def test_without_critic_network_but_critic_coeff():
    # ClipPPOLoss refuses a critic_coeff without a critic at its first call; so does MMPPOLoss
    ref, ours = _assert_same_construction(lambda: (_actor(), None), critic_coeff=0.3)
    assert _assert_same_call(ref, ours, _data()) is None


def test_keyword_networks():
    ref = ClipPPOLoss(actor_network=_actor(), critic_network=_critic())
    ours = MMPPOLoss(actor_network=_actor(), critic_network=_critic())
    _assert_same_call(ref, ours, _data())
    ref, ours = ClipPPOLoss(actor=_actor(), critic=_critic()), MMPPOLoss(actor=_actor(), critic=_critic())
    _assert_same_call(ref, ours, _data())


def test_shared_trunk():
    ref, ours = _assert_same_construction(_shared, separate_losses=True)
    _assert_same_call(ref, ours, _data())


@pytest.mark.parametrize("separate_losses", [False, True])
def test_composite_action_distribution(separate_losses):
    kwargs = dict(separate_losses=separate_losses, entropy_coeff={("action", "action1"): 0.02})
    ref, ours = _assert_same_construction(lambda: (_actor(composite=True), _critic()), **kwargs)
    prepare = lambda loss: loss.set_keys(action=("action", "action1"), sample_log_prob=("action", "action1_log_prob"))  # noqa: E731
    _assert_same_call(ref, ours, _data(composite=True), prepare)


@pytest.mark.parametrize("estimator", [ValueEstimators.GAE, ValueEstimators.TD0, ValueEstimators.TD1,
                                       ValueEstimators.TDLambda, ValueEstimators.VTrace])
@NOT_A_TRAJECTORY
def test_advantage_computed_inside(estimator):
    """No stored advantage: the loss's own value estimator computes it, as in ClipPPOLoss."""
    ref, ours = _assert_same_construction(lambda: (_actor(), _critic()), clip_value=0.2)
    prepare = lambda loss: loss.make_value_estimator(estimator, gamma=0.9)  # noqa: E731
    _assert_same_call(ref, ours, _data((2, T), with_advantage=False), prepare)


@pytest.mark.parametrize("key", ["advantage", "value_target", "value", "action", "sample_log_prob"])
def test_renamed_keys(key):
    ref, ours = _assert_same_construction(lambda: (_actor(), _critic()), clip_value=0.2)
    data = _data()
    old = getattr(ref.tensor_keys, key)
    data.set(("renamed", key), data.pop(old))

    def rename(loss):
        loss.set_keys(**{key: ("renamed", key)})

    _assert_same_call(ref, ours, data, rename)
    assert ours.in_keys == ref.in_keys


@pytest.mark.parametrize(
    "extra",
    [
        {"loc": torch.zeros(B, 7), "scale": torch.ones(B, 7)},  # an unrelated Gaussian of another shape
        {"is_mirrored": torch.zeros(B)},  # not a bool
        {"is_mirrored": torch.ones(B, 3)},  # nor of the batch shape
        {("dagger", "loc"): torch.zeros(B, 1)},  # DAgger keys unread with imitation off
    ],
    ids=["loc_scale_other_shape", "float_is_mirrored", "wide_is_mirrored", "dagger_keys"],
)
def test_unrelated_keys_are_ignored(extra):
    ref, ours = _assert_same_construction(lambda: (_actor(), _critic()))
    data = _data()
    for key, value in extra.items():
        data.set(key, value)
    _assert_same_call(ref, ours, data)


@pytest.mark.parametrize("trailing_one", [False, True])
@pytest.mark.parametrize("mask_key", ["auto", ("my", "valid")])
def test_loss_mask(mask_key, trailing_one):
    ref, ours = _assert_same_construction(lambda: (_actor(), _critic()), clip_value=0.2)
    data = _data((2, T))
    mask = torch.ones(2, T, dtype=torch.bool)
    mask[:, -2:] = False
    data.set(("collector", "mask") if mask_key == "auto" else mask_key, mask[..., None] if trailing_one else mask)

    def use_mask(loss):
        loss.loss_mask_key = mask_key

    masked = _assert_same_call(ref, ours, data, use_mask)
    unmasked = _assert_same_call(ref, ours, data.exclude("collector", "my"))
    assert not torch.equal(masked["loss_objective"], unmasked["loss_objective"])  # the mask was used


def test_flat_advantage_raises_the_same():
    ref, ours = _assert_same_construction(lambda: (_actor(), _critic()))
    data = _data()
    data.set("advantage", data.get("advantage").squeeze(-1))
    _assert_same_call(ref, ours, data)


@NOT_A_TRAJECTORY
def test_keyword_call():
    """TorchRL's ``notensordict`` pattern: keyword tensors in, a tuple of the out_keys' values out."""
    ref, ours = _assert_same_construction(lambda: (_actor(), _critic()))
    data = _data()
    kwargs = {k: data.get(k) for k in ref.in_keys if isinstance(k, str) and k in data.keys()}
    kwargs.update({f"next_{k}": data.get(("next", k)) for k in ("observation", "reward", "done", "terminated")})
    torch.manual_seed(0)
    out_ref = ref(**kwargs)
    torch.manual_seed(0)
    out_ours = ours(**kwargs)
    assert isinstance(out_ours, tuple) and len(out_ours) == len(out_ref) == len(ref.out_keys)
    for a, b in zip(out_ref, out_ours):
        torch.testing.assert_close(b, a, rtol=0, atol=0)


def test_schedulable_clip_buffers():
    sym, asym = MMPPOLoss(_actor(), _critic(), clip_epsilon=0.2), MMPPOLoss(_actor(), _critic(), clip_epsilon=(0.2, 0.28))
    sym.clip_epsilon = 0.1
    asym.clip_epsilon_high = 0.5
    assert float(sym.clip_epsilon) == pytest.approx(0.1) and float(asym.clip_epsilon_high) == 0.5
    with pytest.raises(AttributeError, match="asymmetric"):
        asym.clip_epsilon = 0.1
    with pytest.raises(AttributeError, match="symmetric"):
        sym.clip_epsilon_low = 0.1


def test_imitation_with_asymmetric_clip_and_no_critic():
    """The imitation term also composes with the patterns above (asymmetric clip, actor-only loss)."""
    loss = MMPPOLoss(_actor(), None, clip_epsilon=(0.1, 0.3), teacher_coef_mode="mse", teacher_loss_coef=0.5)
    data = _data()
    data.set(("dagger", "loc"), torch.zeros(B, ACT))
    out = loss(data)
    assert "loss_critic" not in out.keys() and float(out["imitation"]) > 0
    out["loss_imitation"].backward()
    assert all(p.grad is not None for n, p in loss.named_parameters() if n.startswith("actor_network_params"))
