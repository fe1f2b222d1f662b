"""make_dagger_network: a frozen, LoRA-adapted copy of the student, under ("dagger", ...)."""
import pytest
import torch
from tensordict.nn import TensorDictModule, TensorDictSequential
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_mmppo.modules import LoRALinear, lora_parameters, make_actor, make_dagger_network

BACKBONES = ["mlp", "transformer"]


def _actor(backbone, synth, spec, action_spec):
    torch.manual_seed(0)
    if backbone == "transformer":
        return make_actor(spec, action_spec, backbone="transformer", transformer=synth.small_transformer)
    return make_actor(spec, action_spec, hidden_sizes=(32, 32))


def _log_std(actor):
    return actor.module[0].module.scale.state_independent_scale


@pytest.mark.parametrize("backbone", BACKBONES)
def test_outputs_under_dagger_and_start_equal_to_student(backbone, synth, spec, action_spec):
    student = _actor(backbone, synth, spec, action_spec)
    dagger = make_dagger_network(student, r=4)
    td = synth.td(spec)
    student_out = student(td.clone())
    out = dagger(td.clone())
    assert set(out.keys(True, True)) >= {("dagger", "loc"), ("dagger", "scale"), ("dagger", "action")}
    assert "loc" not in out.keys() and "action" not in out.keys()
    assert set(out["dagger"].keys()) == {"loc", "scale", "action"}  # no log-prob
    assert torch.equal(out["dagger", "loc"], student_out["loc"])  # B = 0: same function
    assert torch.equal(out["dagger", "scale"], student_out["scale"])
    assert list(dagger.in_keys) == list(student.in_keys)


@pytest.mark.parametrize("backbone", BACKBONES)
def test_base_frozen_and_default_lora_targets(backbone, synth, spec, action_spec):
    """Spec section 9 item 2: only LoRA parameters train; the student itself is untouched."""
    student = _actor(backbone, synth, spec, action_spec)
    dagger = make_dagger_network(student)
    lora = {id(p) for p in lora_parameters(dagger)}
    for name, p in dagger.named_parameters():
        assert p.requires_grad == (id(p) in lora), name
    assert all(p.requires_grad for p in student.parameters())
    adapted = [n for n, m in dagger.named_modules() if isinstance(m, LoRALinear)]
    if backbone == "transformer":
        assert len(adapted) == 4 * synth.small_transformer["num_layers"]
        assert {n.rsplit(".", 1)[-1] for n in adapted} == {"q_proj", "k_proj", "v_proj", "out_proj"}
    else:
        assert len(adapted) == 3  # every Linear of the 2-hidden-layer MLP
    assert all(m.r == 8 and m.scaling == 2.0 for m in dagger.modules() if isinstance(m, LoRALinear))
    if backbone == "transformer":
        targets, expected = ("q_proj",), [f"layers.{i}.attn.q_proj" for i in range(2)]
    else:
        targets, expected = ("mlp.0",), ["mlp.0"]
    custom = make_dagger_network(student, r=2, target_modules=targets)
    names = [n for n, m in custom.named_modules() if isinstance(m, LoRALinear)]
    assert [n.split("backbone.", 1)[1].replace("transformer.", "") for n in names] == expected

@pytest.mark.parametrize("backbone", BACKBONES)
def test_spec9_item9_std_storage_is_not_shared(backbone, synth, spec, action_spec, tmp_path):
    student = _actor(backbone, synth, spec, action_spec)
    dagger = make_dagger_network(student)
    s_std, d_std = _log_std(student), dagger.module[0].body.module.scale.state_independent_scale
    assert s_std.data_ptr() != d_std.data_ptr()
    assert s_std.requires_grad and not d_std.requires_grad
    # load a checkpoint into both: still separate storage
    path = tmp_path / "ckpt.pt"
    torch.save({"student": student.state_dict(), "dagger": dagger.state_dict()}, path)
    ckpt = torch.load(path)
    student.load_state_dict(ckpt["student"])
    dagger.load_state_dict(ckpt["dagger"])
    assert s_std.data_ptr() != d_std.data_ptr()
    before = d_std.detach().clone()
    with torch.no_grad():
        s_std.add_(0.5)
    assert torch.equal(d_std, before)
    td = synth.td(spec)
    assert not torch.allclose(student(td.clone())["scale"], dagger(td.clone())["dagger", "scale"])
    # no parameter or buffer of the DAgger network aliases the student's
    student_ptrs = {t.data_ptr() for t in list(student.parameters()) + list(student.buffers())}
    assert not any(t.data_ptr() in student_ptrs for t in list(dagger.parameters()) + list(dagger.buffers()))


@pytest.mark.parametrize("backbone", BACKBONES)
def test_collector_policy_student_then_dagger(backbone, synth, spec, action_spec):
    student = _actor(backbone, synth, spec, action_spec)
    dagger = make_dagger_network(student)
    policy = TensorDictSequential(student, dagger)
    td = synth.td(spec)
    with set_exploration_type(ExplorationType.RANDOM):
        out = policy(td)
    for key in ("loc", "scale", "action", "action_log_prob", ("dagger", "loc"), ("dagger", "action")):
        assert key in out.keys(True), key
    assert not torch.equal(out["dagger", "action"], out["dagger", "loc"])  # sampled
    assert not torch.equal(out["dagger", "action"], out["action"])  # its own sample
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        out = policy(synth.td(spec))
    assert torch.equal(out["dagger", "action"], out["dagger", "loc"])


def test_dagger_dropout_and_rank_are_configurable(synth, spec, action_spec):
    student = _actor("mlp", synth, spec, action_spec)
    dagger = make_dagger_network(student, r=3, alpha=9, dropout=0.1)
    layers = [m for m in dagger.modules() if isinstance(m, LoRALinear)]
    assert all(m.r == 3 and m.scaling == 3.0 and m.lora_dropout.p == 0.1 for m in layers)


def test_rejects_actors_it_cannot_copy(synth):
    module = TensorDictModule(torch.nn.Linear(3, 2), in_keys=["x"], out_keys=["loc"])
    with pytest.raises(TypeError, match="ProbabilisticActor"):
        make_dagger_network(module)


def test_returned_in_eval_mode_so_collection_is_deterministic(synth, spec, action_spec):
    student = _actor("mlp", synth, spec, action_spec)
    dagger = make_dagger_network(student, dropout=0.3)
    with torch.no_grad():
        for p in lora_parameters(dagger):
            p.normal_(0.0, 0.1)
    assert not any(m.training for m in dagger.modules())
    td = synth.td(spec)
    assert torch.equal(dagger(td.clone())["dagger", "loc"], dagger(td.clone())["dagger", "loc"])
    dagger.train()  # the dropout is there: train mode makes the mean stochastic
    assert not torch.equal(dagger(td.clone())["dagger", "loc"], dagger(td.clone())["dagger", "loc"])


def test_any_probabilistic_actor_works_and_intermediate_keys_do_not_leak():
    from tensordict import TensorDict
    from tensordict.nn import NormalParamExtractor
    from torchrl.modules import ProbabilisticActor, TanhNormal

    torch.manual_seed(0)
    encoder = TensorDictModule(torch.nn.Linear(3, 8), in_keys=["obs"], out_keys=["hidden"])
    head = TensorDictModule(
        torch.nn.Sequential(torch.nn.Tanh(), torch.nn.Linear(8, 4), NormalParamExtractor()),
        in_keys=["hidden"], out_keys=["loc", "scale"],
    )
    student = ProbabilisticActor(TensorDictSequential(encoder, head), in_keys=["loc", "scale"],
                                 distribution_class=TanhNormal, return_log_prob=True)
    dagger = make_dagger_network(student, r=2)
    assert [n for n, m in dagger.named_modules() if isinstance(m, LoRALinear)] == \
        ["module.0.body.module.0.module", "module.0.body.module.1.module.1"]
    td = TensorDict({"obs": torch.randn(5, 3)}, [5])
    out = dagger(td.clone())
    assert set(out.keys(True, True)) == {"obs", ("dagger", "loc"), ("dagger", "scale"), ("dagger", "action")}
    ref = student(td.clone())
    assert torch.equal(out["dagger", "loc"], ref["loc"]) and torch.equal(out["dagger", "scale"], ref["scale"])
    assert isinstance(dagger.get_dist(td.clone()), TanhNormal)
