"""make_actor / make_critic: keys from the spec, Gaussian head, both backbones, masking, errors."""
import math

import pytest
import torch
from torch.distributions import Independent, Normal
from torchrl.data import Composite, Unbounded
from torchrl.modules import ProbabilisticActor, ValueOperator

from torchrl_mmppo.modules import MMTransformer, make_actor, make_critic
from torchrl_mmppo.modules.builders import TRANSFORMER_PRESETS, TermMLP, TermTransformer

BACKBONES = ["mlp", "transformer"]


def _kwargs(backbone, synth):
    if backbone == "transformer":
        return {"backbone": "transformer", "transformer": synth.small_transformer}
    return {"backbone": "mlp", "hidden_sizes": (32, 32)}


def _terms(spec, group):
    return [(group, k) for k in spec[group].keys()]


@pytest.mark.parametrize("backbone", BACKBONES)
def test_actor_keys_come_from_the_spec(backbone, synth, spec, action_spec):
    actor = make_actor(spec, action_spec, **_kwargs(backbone, synth))
    assert isinstance(actor, ProbabilisticActor)
    expected = _terms(spec, "observation") + _terms(spec, "ref_observation") + ["ref_mask"]
    assert list(actor.module[0].in_keys) == expected
    assert set(actor.out_keys) == {"loc", "scale", "action", "action_log_prob"}
    # a new term in the env is picked up without touching the builder
    spec2 = synth.spec()
    spec2["observation", "prev_action"] = Unbounded(shape=(6, 56))
    assert ("observation", "prev_action") in make_actor(spec2, action_spec, **_kwargs(backbone, synth)).in_keys


@pytest.mark.parametrize("backbone", BACKBONES)
def test_actor_outputs_gaussian_with_state_independent_floored_std(backbone, synth, spec, action_spec):
    actor = make_actor(spec, action_spec, init_std=0.3, min_std=1e-3, **_kwargs(backbone, synth))
    td = actor(synth.td(spec))
    a = synth.action_dim
    assert td["loc"].shape == (6, a) and td["scale"].shape == (6, a)
    assert td["action"].shape == (6, a) and td["action_log_prob"].shape == (6,)
    torch.testing.assert_close(td["scale"], torch.full((6, a), 0.3), rtol=0, atol=1e-6)
    expected = Independent(Normal(td["loc"], td["scale"]), 1).log_prob(td["action"])
    torch.testing.assert_close(td["action_log_prob"], expected)
    assert td["loc"].abs().max() < 0.5  # small initial mean (last layer scaled by 0.01)
    log_std = actor.module[0].module.scale.state_independent_scale
    with torch.no_grad():
        log_std.fill_(-30.0)
    torch.testing.assert_close(actor(synth.td(spec))["scale"], torch.full((6, a), 1e-3))


@pytest.mark.parametrize("backbone", BACKBONES)
def test_student_log_std_is_trained(backbone, synth, spec, action_spec):
    """Spec section 9 item 9 (first half): the std is a parameter that receives gradient."""
    actor = make_actor(spec, action_spec, **_kwargs(backbone, synth))
    log_std = actor.module[0].module.scale.state_independent_scale
    assert log_std.requires_grad and any(p is log_std for p in actor.parameters())
    td = synth.td(spec)
    td["action"] = torch.rand(6, synth.action_dim) * 2 - 1
    dist = actor.get_dist(td)
    (-dist.log_prob(td["action"]).mean()).backward()
    assert log_std.grad is not None and log_std.grad.abs().max() > 0


@pytest.mark.parametrize("backbone", BACKBONES)
def test_one_backbone_pass_per_actor_call(backbone, synth, spec, action_spec):
    actor = make_actor(spec, action_spec, **_kwargs(backbone, synth))
    calls = []
    actor.module[0].module.backbone.register_forward_hook(lambda *a: calls.append(1))
    actor(synth.td(spec))
    assert len(calls) == 1


@pytest.mark.parametrize("backbone", BACKBONES)
def test_masked_reference_is_ignored_and_valid_reference_used(backbone, synth, spec, action_spec):
    actor = make_actor(spec, action_spec, **_kwargs(backbone, synth))
    with torch.no_grad():  # make the head big enough that the reference visibly matters
        head = actor.module[0].module.backbone
        head = head.head if isinstance(head, TermTransformer) else head.mlp[-1]
        head.weight.mul_(100.0)
    td = synth.td(spec)
    mask = td["ref_mask"]
    assert mask.any() and (~mask).any()
    other = td.clone()
    for key in spec["ref_observation"].keys():
        other["ref_observation", key] = torch.randn_like(other["ref_observation", key]) * 5
    loc, loc_other = actor(td)["loc"], actor(other)["loc"]
    torch.testing.assert_close(loc[~mask], loc_other[~mask], rtol=0, atol=1e-6)
    assert (loc[mask] - loc_other[mask]).abs().max() > 1e-3


def test_mlp_input_is_terms_then_masked_reference_then_mask(synth, spec, action_spec):
    actor = make_actor(spec, action_spec, hidden_sizes=(8,))
    mlp = actor.module[0].module.backbone
    assert isinstance(mlp, TermMLP)
    assert mlp.mlp[0].in_features == (56 + 56 + 1 + 3 + 12) + 5 * (56 + 7 + 15) + 1
    assert isinstance(mlp.mlp[1], torch.nn.ELU)
    seen = []
    mlp.mlp.register_forward_pre_hook(lambda m, args: seen.append(args[0]))
    td = synth.td(spec)
    actor(td)
    x = seen[0]
    obs = torch.cat([td["observation", k] for k in spec["observation"].keys()], -1)
    ref = torch.cat([td["ref_observation", k] for k in spec["ref_observation"].keys()], -1)
    m = td["ref_mask"].float().unsqueeze(-1)
    torch.testing.assert_close(x, torch.cat([obs, ref * m, m], -1), rtol=0, atol=0)


@pytest.mark.parametrize("backbone", BACKBONES)
def test_history_observations(backbone, synth):
    spec = synth.spec(history=4)
    actor = make_actor(spec, synth.action_spec(), **_kwargs(backbone, synth))
    td = actor(synth.td(spec))
    assert td["loc"].shape == (6, synth.action_dim)
    critic = make_critic(spec, obs_groups=("observation",), **_kwargs(backbone, synth))
    assert critic(synth.td(spec))["state_value"].shape == (6, 1)


@pytest.mark.parametrize("backbone", BACKBONES)
def test_critic_reads_privileged_and_reference(backbone, synth, spec):
    critic = make_critic(spec, **_kwargs(backbone, synth))
    assert isinstance(critic, ValueOperator)
    assert list(critic.in_keys) == _terms(spec, "privileged") + _terms(spec, "ref_observation") + ["ref_mask"]
    assert critic.out_keys == ["state_value"]
    assert critic(synth.td(spec))["state_value"].shape == (6, 1)
    both = make_critic(spec, obs_groups=("observation", "privileged"), **_kwargs(backbone, synth))
    assert both.in_keys[: len(spec["observation"].keys())] == _terms(spec, "observation")
    assert both(synth.td(spec))["state_value"].shape == (6, 1)


@pytest.mark.parametrize("backbone", BACKBONES)
def test_critic_falls_back_to_observation_and_works_without_reference(backbone, synth):
    spec = synth.spec(privileged=False, reference=False)
    critic = make_critic(spec, **_kwargs(backbone, synth))
    assert list(critic.in_keys) == _terms(spec, "observation")
    assert critic(synth.td(spec))["state_value"].shape == (6, 1)
    actor = make_actor(spec, synth.action_spec(), **_kwargs(backbone, synth))
    assert list(actor.in_keys) == _terms(spec, "observation")


def test_unbatched_and_batched_specs_build_the_same_network(synth):
    a = make_actor(synth.spec(batch=()), synth.action_spec(batch=()), hidden_sizes=(8,))
    b = make_actor(synth.spec(batch=(3, 2)), synth.action_spec(batch=(3, 2)), hidden_sizes=(8,))
    assert a.in_keys == b.in_keys
    assert [p.shape for p in a.parameters()] == [p.shape for p in b.parameters()]
    td = synth.td(synth.spec(batch=(3, 2)))
    assert b(td)["action"].shape == (3, 2, synth.action_dim)


def _mm(module):
    return [m for m in module.modules() if isinstance(m, MMTransformer)][0]


def test_transformer_presets_and_token_modes(synth, spec, action_spec):
    assert TRANSFORMER_PRESETS["paper"] == {"d_model": 256, "num_heads": 8, "num_layers": 2, "tokens": "term"}
    paper = _mm(make_actor(spec, action_spec, backbone="transformer"))
    assert paper.d_model == 256 and len(paper.layers) == 2 and paper.layers[0].attn.num_heads == 8
    assert len(paper.obs_tokenizers) == 5 and len(paper.ref_tokenizers) == 3  # one token per term
    # "paper_group": the paper's sizes, [CLS] obs [SEP] ref [SEP] with one obs and one ref token
    assert TRANSFORMER_PRESETS["paper_group"] == dict(TRANSFORMER_PRESETS["paper"], tokens="group")
    grouped = _mm(make_actor(spec, action_spec, backbone="transformer", transformer="paper_group"))
    assert grouped.d_model == 256 and len(grouped.layers) == 2 and grouped.layers[0].attn.num_heads == 8
    assert len(grouped.obs_tokenizers) == 1 and len(grouped.ref_tokenizers) == 1
    # "cpu": d_model 64, one token per observation group and history length
    hist_spec = synth.spec(history=4)
    mm = _mm(make_actor(hist_spec, action_spec, backbone="transformer", transformer="cpu"))
    assert mm.d_model == 64 and len(mm.layers) == 1
    assert [t.terms for t in mm.obs_tokenizers] == [("joints",), ("joints_vel", "root_height", "gravity", "end_effectors")]
    assert [t.terms for t in mm.ref_tokenizers] == [("ref_joints", "ref_root_pose", "ref_appendages")]
    critic = make_critic(spec, backbone="transformer", transformer="cpu", obs_groups=("observation", "privileged"))
    assert [len(t.terms) for t in _mm(critic).obs_tokenizers] == [5, 2]
    assert critic(synth.td(spec))["state_value"].shape == (6, 1)
    # explicit groups override the mode; a dict configuration works too
    actor = make_actor(spec, action_spec, backbone="transformer",
                       transformer=dict(synth.small_transformer, tokens="group"),
                       obs_token_groups={"joint_state": ["joints", "joints_vel"],
                                         "base": ["root_height", "gravity", "end_effectors"]})
    mm = _mm(actor)
    assert len(mm.obs_tokenizers) == 2 and len(mm.ref_tokenizers) == 1
    assert actor(synth.td(spec))["loc"].shape == (6, synth.action_dim)
    with pytest.raises(ValueError, match="unknown tokens mode 'word'"):
        make_actor(spec, action_spec, backbone="transformer", transformer=dict(synth.small_transformer, tokens="word"))


def test_bad_configuration_raises(synth, spec, action_spec):
    with pytest.raises(ValueError, match="unknown backbone 'lstm'"):
        make_actor(spec, action_spec, backbone="lstm")
    with pytest.raises(ValueError, match="unknown transformer preset 'huge'"):
        make_actor(spec, action_spec, backbone="transformer", transformer="huge")
    with pytest.raises(KeyError, match="no group 'observation'"):
        make_actor(Composite(other=Composite(x=Unbounded(shape=(3,)))), action_spec)
    with pytest.raises(ValueError, match="init_std > min_std"):
        make_actor(spec, action_spec, init_std=1e-4, min_std=1e-3)
    scale = make_actor(spec, action_spec, init_std=0.5, hidden_sizes=(4,))(synth.td(spec))["scale"]
    assert math.isclose(scale[0, 0].item(), 0.5, rel_tol=1e-6)


@pytest.mark.parametrize("backbone", BACKBONES)
def test_ref_mask_with_trailing_singleton_or_numeric_dtype(backbone, synth, spec, action_spec):
    actor = make_actor(spec, action_spec, **_kwargs(backbone, synth))
    td = synth.td(spec)
    expected = actor(td.clone())["loc"]
    other = td.clone()
    other["ref_mask"] = td["ref_mask"].unsqueeze(-1).float()
    torch.testing.assert_close(actor(other)["loc"], expected, rtol=0, atol=0)
    other["ref_mask"] = td["ref_mask"].unsqueeze(-1).expand(6, 2)
    with pytest.raises(ValueError, match=r"ref_mask has shape \(6, 2\)"):
        actor(other)
