"""TermMLP builds its input with at most one copy, and none from a PackTensors block: same values.

The reference is the formula the network used before (issue 17): one ``torch.where`` per reference
term, then one concatenation, on every forward. Outputs and gradients must be bit-identical to an
MLP fed with that input, whichever path ``flat_input`` takes.
"""
import pytest
import torch
from torchrl.data import LazyTensorStorage, SamplerWithoutReplacement, TensorDictReplayBuffer

from torchrl_mmppo.modules import lora_parameters, make_actor, make_critic, make_dagger_network
from torchrl_mmppo.modules.builders import TermMLP
from torchrl_mmppo.transforms import PackTensors

from .conftest import make_action_spec, make_spec, make_td

N = 24


def old_input(net: TermMLP, *tensors):
    """The pre-issue-17 TermMLP input: where() per reference term, mask appended, one cat."""
    obs, ref, mask = net.split(tensors)
    parts = [x.flatten(x.ndim - nd) if nd > 1 else x for x, nd in zip(obs, net._obs_ndim)]
    ref = [x.flatten(x.ndim - nd) if nd > 1 else x for x, nd in zip(ref, net._ref_ndim)]
    if mask is None:
        return torch.cat(parts + ref, dim=-1)
    keep = mask.unsqueeze(-1)
    return torch.cat(parts + [torch.where(keep, x, 0.0) for x in ref] + [keep.to(parts[0].dtype)], dim=-1)


def bits(x):
    return x.view(torch.int32)


def backbone(actor):
    return actor.module[0].module.backbone


def data(spec, *, zero_masked=True, seed=0):
    td = make_td(spec, seed=seed)
    if zero_masked:  # what the env stores without a reference: v * 0.0 (so -0.0 for negative v)
        keep = td["ref_mask"].unsqueeze(-1).float()
        td["ref_observation"].apply_(lambda v: v * keep)
    return td


def packed_mini_batch(td, blocks):
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(td.shape[0]), sampler=SamplerWithoutReplacement(),
                                batch_size=td.shape[0] // 2, transform=PackTensors(blocks=blocks))
    rb.extend(td)
    return rb.sample()


def assert_same_as_old_path(net: TermMLP, tensors, *, is_view: bool):
    x_new, x_old = net.flat_input(*tensors), old_input(net, *tensors)
    assert torch.equal(x_new, x_old)
    assert (x_new.data_ptr() == tensors[0].data_ptr()) is is_view
    if not is_view:  # the copy path writes +0.0 like where(); the view keeps what was stored
        assert torch.equal(bits(x_new), bits(x_old))
    params = list(net.parameters())
    y_new, y_old = net(*tensors), net.mlp(x_old)
    assert torch.equal(y_new, y_old)
    g = torch.randn_like(y_new)
    for a, b in zip(torch.autograd.grad(y_new, params, g), torch.autograd.grad(y_old, params, g), strict=True):
        assert torch.equal(a, b)


@pytest.mark.parametrize("history", [1, 3])
def test_separate_terms_take_one_copy_with_the_old_values(history):
    spec = make_spec((N,), history=history)
    actor = make_actor(spec, make_action_spec((N,)), hidden_sizes=(32,))
    td = data(spec, zero_masked=False)  # junk, including NaN, in masked rows: zeroed as before
    td["ref_observation", "ref_joints"][~td["ref_mask"]] = float("nan")
    assert_same_as_old_path(backbone(actor), [td.get(k) for k in actor.in_keys], is_view=False)


def test_a_packed_block_is_the_input_without_a_copy():
    spec = make_spec((N,))
    actor = make_actor(spec, make_action_spec((N,)), hidden_sizes=(32,))
    mb = packed_mini_batch(data(spec), [actor.in_keys])
    tensors = [mb.get(k) for k in actor.in_keys]
    assert not bool(mb["ref_mask"].all()) and bool(mb["ref_mask"].any())
    assert_same_as_old_path(backbone(actor), tensors, is_view=True)


def test_actor_and_dagger_network_outputs_and_gradients_equal_unpacked():
    spec = make_spec((N,))
    actor = make_actor(spec, make_action_spec((N,)), hidden_sizes=(32,))
    critic = make_critic(spec, hidden_sizes=(32,))
    dagger = make_dagger_network(actor, r=4)
    with torch.no_grad():  # LoRA B is zero at injection: give it values so its gradient path is real
        for p in lora_parameters(dagger):
            p.normal_(0, 0.1)
    td = data(spec)
    mb = packed_mini_batch(td, [actor.in_keys])
    unpacked = td[mb["index"]]  # the same rows as separate tensors: the copy path
    first = mb.get(actor.in_keys[0])
    assert backbone(actor).flat_input(*[mb.get(k) for k in actor.in_keys]).data_ptr() == first.data_ptr()
    params = [p for m in (actor, critic, dagger) for p in m.parameters() if p.requires_grad]

    def run(batch):
        torch.manual_seed(0)
        outs = [actor.get_dist_params(batch.clone(False))["loc"], critic(batch.clone(False))["state_value"],
                dagger.get_dist_params(batch.clone(False))["dagger", "loc"]]
        total = sum((o * torch.linspace(-1, 1, o.shape[-1])).sum() for o in outs)
        grads = torch.autograd.grad(total, params, allow_unused=True)
        return outs, [g for g in grads if g is not None]

    (oa, ga), (ob, gb) = run(mb), run(unpacked)
    assert len(ga) == len(gb) > 6
    for a, b in zip(oa + ga, ob + gb, strict=True):
        assert torch.equal(a, b)


@pytest.mark.parametrize("spoil", ["junk_in_masked_row", "mask_column", "requires_grad", "not_adjacent"])
def test_the_view_is_refused_unless_it_holds_the_same_values(spoil):
    spec = make_spec((N,))
    actor = make_actor(spec, make_action_spec((N,)), hidden_sizes=(32,))
    net = backbone(actor)
    td = data(spec)
    blocks = [actor.in_keys]
    if spoil == "junk_in_masked_row":
        td["ref_observation", "ref_root_pose"][~td["ref_mask"]] = 3.0
    if spoil == "not_adjacent":
        blocks = [list(reversed(actor.in_keys))]
    mb = packed_mini_batch(td, blocks)
    tensors = [mb.get(k) for k in actor.in_keys]
    if spoil == "mask_column":  # the bool input no longer matches the stored 0/1 column
        tensors[-1] = torch.ones_like(tensors[-1])
    if spoil == "requires_grad":
        tensors = [t.detach().clone().requires_grad_(t.is_floating_point()) if i == 0 else t
                   for i, t in enumerate(tensors)]
        x_new, x_old = net.flat_input(*tensors), old_input(net, *tensors)
        g = torch.randn_like(x_new)
        assert torch.equal(torch.autograd.grad(x_new, tensors[0], g)[0], torch.autograd.grad(x_old, tensors[0], g)[0])
    assert_same_as_old_path(net, tensors, is_view=False)


def test_without_mask_or_reference():
    spec = make_spec((N,), reference=False)
    actor = make_actor(spec, make_action_spec((N,)), hidden_sizes=(32,))
    td = make_td(spec)
    assert_same_as_old_path(backbone(actor), [td.get(k) for k in actor.in_keys], is_view=False)
    mb = packed_mini_batch(td, [actor.in_keys])
    assert_same_as_old_path(backbone(actor), [mb.get(k) for k in actor.in_keys], is_view=True)


def test_multi_dim_batches_and_vmap_take_the_copy_path():
    spec = make_spec((4, 6))
    critic = make_critic(spec, hidden_sizes=(32,))
    td = data(spec)
    net = critic.module
    tensors = [td.get(k) for k in critic.in_keys]
    assert torch.equal(net(*tensors), net.mlp(old_input(net, *tensors)))
    flat = [t.reshape(24, *t.shape[2:]) for t in tensors]
    vmapped = torch.vmap(lambda *t: net(*t))(*flat)
    torch.testing.assert_close(vmapped, net.mlp(old_input(net, *flat)), rtol=0, atol=1e-6)
