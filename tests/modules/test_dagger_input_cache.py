"""DAggerInputCache and LoRALinear.given_base_output: the DAgger network's frozen input layer computed
once per batch. The loss, its gradients and the random numbers drawn must be those without the cache."""
import warnings

import pytest
import torch
from torchrl.data import Bounded

from tests.objectives.test_dagger import _spec  # the same small observation spec
from torchrl_mmppo import modules as nets
from torchrl_mmppo.modules.dagger import input_layer
from torchrl_mmppo.objectives import DAggerLoRALoss
from torchrl_mmppo.training.precision import autocast_forward

torch.set_num_threads(1)

KEY = ("dagger", "input_base")


def _networks(backbone="mlp", dropout=0.0, seed=0):
    torch.manual_seed(seed)
    action_spec = Bounded(-1, 1, shape=(16, 6))
    if backbone == "transformer":
        student = nets.make_actor(_spec(16), action_spec, backbone="transformer",
                                  transformer={"d_model": 16, "num_heads": 2, "num_layers": 1})
    else:
        student = nets.make_actor(_spec(16), action_spec, hidden_sizes=(32, 32))
    dagger = nets.make_dagger_network(student, r=4, dropout=dropout)
    with torch.no_grad():  # adapters that are not zero, and a student the DAgger network must follow
        for p in nets.lora_parameters(dagger):
            p.normal_(0.0, 0.2)
        for p in student.parameters():
            p.add_(torch.randn_like(p) * 0.1)
    return student, dagger


def _batch(n, seed=1):
    torch.manual_seed(seed)
    td = _spec(n).rand()
    td["ref_mask"] = torch.arange(n) % 4 != 0
    td["ref_observation", "ref_q"][~td["ref_mask"]] = 0.0  # the env stores masked references as zero
    return td


def _flat_input(dagger, td):
    mlp = next(m for m in dagger.modules() if hasattr(m, "flat_input"))
    return mlp.flat_input(*[td[k] for k in dagger.in_keys])


def _base_calls(layer):
    calls = []
    return calls, layer.base.register_forward_hook(lambda m, a, o: calls.append(o.shape[0]))


def test_input_layer_is_the_first_lora_layer_of_an_mlp_and_none_for_a_transformer():
    _, dagger = _networks()
    layer = input_layer(dagger)
    assert isinstance(layer, nets.LoRALinear) and layer.in_features == 10 + 30 + 20 + 1
    _, tdagger = _networks("transformer")
    assert input_layer(tdagger) is None
    with pytest.raises(TypeError, match="MLP backbone"):
        nets.DAggerInputCache(tdagger, chunk_size=8)
    with pytest.raises(ValueError, match="chunk_size"):
        nets.DAggerInputCache(dagger, chunk_size=0)


def test_cache_is_the_base_layer_of_each_chunk_of_the_minibatch_size():
    """37 rows in chunks of 16: rows 0-15, 16-31 and the last 16 (21-36); each chunk is exactly the
    base layer computed on those 16 rows, the mini-batches' own size."""
    _, dagger = _networks()
    layer = input_layer(dagger)
    td = _batch(37)
    calls, hook = _base_calls(layer)
    out = nets.DAggerInputCache(dagger, chunk_size=16)(td)[KEY]
    hook.remove()
    assert calls == [16, 16, 16]
    x = _flat_input(dagger, td)
    with torch.no_grad():
        for start in (0, 16, 21):
            assert torch.equal(out[start:start + 16], layer.base(x[start:start + 16]))
        torch.testing.assert_close(out, layer.base(x), rtol=0, atol=1e-6)
    assert not out.requires_grad and out.shape == (37, 32)
    one = nets.DAggerInputCache(dagger, chunk_size=64).compute(td)  # fewer rows than a chunk: one call
    assert one.shape == (37, 32)


def test_cache_pass_draws_no_random_numbers_and_restores_the_modes():
    """With LoRA dropout on and the network in train mode (as in the update), the cache pass runs in
    eval mode: no dropout mask is drawn, so the update's random numbers are those without the cache."""
    _, dagger = _networks(dropout=0.3)
    dagger.train()
    td = _batch(32)
    state = torch.get_rng_state()
    nets.DAggerInputCache(dagger, chunk_size=16).compute(td)
    assert torch.equal(torch.get_rng_state(), state)
    assert all(m.training for m in dagger.modules())


@pytest.mark.parametrize("dropout", [0.0, 0.3])
def test_loss_with_the_cache_equals_the_loss_without_it(dropout):
    """The first call checks the cache against a fresh computation; later calls skip the base matmul.
    Loss, distance and LoRA gradients are bit-identical to the loss without the key, dropout included."""
    student, dagger = _networks(dropout=dropout)
    loss_fn = DAggerLoRALoss(dagger, student, teacher_coef=0.3)
    layer = input_layer(dagger)
    td = _batch(32)
    cache = nets.DAggerInputCache(dagger, chunk_size=16)

    def run(mb, seed):
        torch.manual_seed(seed)
        out = loss_fn(mb)
        grads = torch.autograd.grad(out["loss_dagger"], nets.lora_parameters(dagger))
        return out, grads

    calls, hook = _base_calls(layer)
    for step, rows in enumerate((slice(0, 16), slice(16, 32), slice(8, 24))):
        mb = td[rows].clone()
        plain, plain_grads = run(mb, seed=step)
        cached_mb = cache(mb.clone())
        base_calls = len(calls)
        cached, cached_grads = run(cached_mb, seed=step)
        # the first cached call is the check (one fresh base computation); then none
        assert len(calls) - base_calls == (1 if step == 0 else 0)
        for k in ("loss_dagger", "dagger_student_distance"):
            assert torch.equal(plain[k], cached[k])
        assert all(torch.equal(a, b) for a, b in zip(plain_grads, cached_grads))
    hook.remove()
    assert loss_fn._input_base_checked == {((16, 32), torch.float32): True}


def test_a_cache_that_differs_is_warned_about_and_ignored():
    student, dagger = _networks()
    loss_fn = DAggerLoRALoss(dagger, student, teacher_coef=0.3)
    mb = _batch(16)
    expected = loss_fn(mb)["loss_dagger"]
    bad = nets.DAggerInputCache(dagger, chunk_size=16)(mb.clone())
    bad[KEY] = bad[KEY] + 1e-3
    calls, hook = _base_calls(input_layer(dagger))
    with pytest.warns(UserWarning, match="differs from a fresh computation"):
        first = loss_fn(bad)["loss_dagger"]
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # warned once per shape
        second = loss_fn(bad)["loss_dagger"]
    hook.remove()
    assert torch.equal(first, expected) and torch.equal(second, expected)
    assert calls == [16, 16]  # computed afresh both times


def test_cache_under_bf16_autocast_equals_the_loss_without_it():
    """With the trainer's run.precision=bf16 the cache is the bf16 output of the autocast forward."""
    student, dagger = _networks()
    autocast_forward([student, dagger], "cpu")
    loss_fn = DAggerLoRALoss(dagger, student, teacher_coef=0.3)
    td = _batch(32)
    cached_td = nets.DAggerInputCache(dagger, chunk_size=16)(td.clone())
    assert cached_td[KEY].dtype == torch.bfloat16
    for rows in (slice(0, 16), slice(16, 32)):
        plain = loss_fn(td[rows].clone())["loss_dagger"]
        assert torch.equal(loss_fn(cached_td[rows].clone())["loss_dagger"], plain)
    assert loss_fn._input_base_checked == {((16, 32), torch.bfloat16): True}


def test_loss_refuses_a_cache_for_a_network_without_an_input_layer():
    student, dagger = _networks("transformer")
    mb = _batch(16)
    mb[KEY] = torch.zeros(16, 16)
    with pytest.raises(ValueError, match="no LoRA input layer"):
        DAggerLoRALoss(dagger, student)(mb)


def test_given_base_output_refusals():
    layer = nets.LoRALinear(torch.nn.Linear(4, 3), r=2)
    x = torch.randn(5, 4)
    with torch.no_grad():
        base = layer.base(x)
    with layer.given_base_output(base):
        with pytest.raises(RuntimeError, match="requires grad"):  # a layer behind a trainable one
            layer(x.clone().requires_grad_(True))
        with pytest.raises(ValueError, match="shape"):
            layer(x[:3])
    with pytest.raises(ValueError, match="requires grad"):
        with layer.given_base_output(base.clone().requires_grad_(True)):
            pass
    layer.merge()
    with pytest.raises(RuntimeError, match="merged"):
        with layer.given_base_output(base):
            pass
    layer.unmerge()
    with layer.given_base_output(base):  # the context is left clean: the next call computes base(x)
        pass
    assert layer._given_base_output is None
