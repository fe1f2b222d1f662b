"""PackTensors: one matrix in the replay buffer, the exact same mini-batches out."""
import pytest
import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, SamplerWithoutReplacement, TensorDictReplayBuffer

from torchrl_mmppo.transforms import PackTensors

N = 32


def make_batch(seed=0):
    g = torch.Generator().manual_seed(seed)
    return TensorDict({
        ("observation", "q"): torch.randn(N, 5, generator=g),
        ("observation", "history"): torch.randn(N, 3, 4, generator=g),
        ("ref_observation", "joints"): torch.randn(N, 7, generator=g),
        "ref_mask": torch.rand(N, generator=g) > 0.5,
        "action_log_prob": torch.randn(N, generator=g),
        "done": torch.rand(N, 1, generator=g) > 0.9,
        "step": torch.arange(N),
        "value64": torch.randn(N, 2, generator=g, dtype=torch.float64),
    }, [N])


def buffer(pack: bool, batch_size=8, blocks=()):
    return TensorDictReplayBuffer(storage=LazyTensorStorage(N), sampler=SamplerWithoutReplacement(),
                                  batch_size=batch_size, transform=PackTensors(blocks=blocks) if pack else None)


BLOCK = [("ref_observation", "joints"), "ref_mask", ("observation", "q"), "missing", "step"]


def test_blocks_are_matrices_of_their_own_and_samples_are_the_stored_rows():
    data = make_batch()
    rb = buffer(pack=True, blocks=[BLOCK, [("observation", "q"), "done"]])
    rb.extend(data)
    stored = rb.storage[:]
    # the block's float/bool keys in its order (absent and int keys skipped); a key is in one block only
    assert stored["packed", "0"].shape == (N, 7 + 1 + 5)
    assert torch.equal(stored["packed", "0"], torch.cat([data["ref_observation", "joints"],
                                                         data["ref_mask"].float()[:, None], data["observation", "q"]], -1))
    assert torch.equal(stored["packed", "1"], data["done"].float())
    assert stored["packed", "rest"].shape == (N, 12 + 1) and set(stored.keys()) == {"packed", "step", "value64", "index"}
    for mb in rb:
        rows = mb["step"]
        for key in data.keys(True, True):
            assert mb[key].dtype == data[key].dtype, key
            assert torch.equal(mb[key], data[key][rows]), key
        assert "packed" not in mb.keys()
        joints, q = mb["ref_observation", "joints"], mb["observation", "q"]
        assert joints.is_contiguous() is False and q.data_ptr() == joints.data_ptr() + 8 * 4  # one row-major block
    rb.empty()
    with pytest.raises(ValueError, match="layout differs"):
        rb.extend(make_batch().exclude("done"))
    with pytest.raises(TypeError, match="sequence of key sequences"):
        PackTensors(blocks=("a", "b"))


def test_storage_holds_one_matrix_and_samples_are_the_stored_rows():
    data = make_batch()
    rb = buffer(pack=True)
    rb.extend(data)
    stored = rb.storage[:]
    # float32 and bool leaves in one [N, 5 + 12 + 7 + 1 + 1 + 1] matrix; int64 and float64 kept apart
    assert stored["packed"].shape == (N, 27) and stored["packed"].dtype == torch.float32
    assert set(stored.keys()) == {"packed", "step", "value64", "index"}
    seen = []
    for mb in rb:
        rows = mb["step"]
        seen.append(rows)
        for key in data.keys(True, True):
            assert mb[key].dtype == data[key].dtype, key
            assert torch.equal(mb[key], data[key][rows]), key
        assert "packed" not in mb.keys()
    assert torch.equal(torch.cat(seen).sort().values, torch.arange(N))  # without replacement, every row once


def test_a_batch_with_another_layout_is_refused():
    rb = buffer(pack=True)
    rb.extend(make_batch())
    rb.empty()
    with pytest.raises(ValueError, match="layout differs"):
        rb.extend(make_batch().exclude("ref_mask"))


def test_packed_key_clash_is_a_clear_error():
    with pytest.raises(KeyError, match="already has the key 'packed'"):
        buffer(pack=True).extend(make_batch().set("packed", torch.zeros(N)))


def test_not_an_env_transform():
    with pytest.raises(RuntimeError, match="replay-buffer transform"):
        PackTensors()._call(make_batch())


def test_mmppo_loss_and_gradients_are_bit_identical_with_packed_mini_batches(tmp_path):
    from torchrl.data import Bounded, Categorical, Composite, Unbounded

    from torchrl_mmppo.modules import make_actor, make_critic
    from torchrl_mmppo.objectives import MMPPOLoss

    spec = Composite(
        observation=Composite(q=Unbounded(shape=(N, 5)), history=Unbounded(shape=(N, 3, 4)), shape=(N,)),
        ref_observation=Composite(joints=Unbounded(shape=(N, 7)), shape=(N,)),
        privileged=Composite(p=Unbounded(shape=(N, 6)), shape=(N,)),
        ref_mask=Categorical(2, shape=(N,), dtype=torch.bool), shape=(N,))
    torch.manual_seed(0)
    actor = make_actor(spec, Bounded(-1, 1, shape=(N, 3)), hidden_sizes=(16,))
    critic = make_critic(spec, hidden_sizes=(16,))
    data = spec.rand()
    with torch.no_grad():
        actor(data)
        critic(data)
    g = torch.Generator().manual_seed(1)
    data["advantage"] = torch.randn(N, 1, generator=g)
    data["value_target"] = torch.randn(N, 1, generator=g)
    data["dagger", "action"] = torch.randn(N, 3, generator=g)
    loss = MMPPOLoss(actor, critic, teacher_loss_coef=0.5, return_student_loc=True)

    def losses_and_grads(pack, blocks=()):
        rb = buffer(pack, blocks=blocks)
        rb.extend(data)
        torch.manual_seed(3)
        out = []
        for mb in rb:
            terms = loss(mb)
            total = sum(v for k, v in terms.items() if k.startswith("loss_"))
            grads = torch.autograd.grad(total, [p for p in loss.parameters() if p.requires_grad])
            out.append((terms.detach(), grads))
        return out

    for (a, ga), (b, gb) in zip(losses_and_grads(False), losses_and_grads(True), strict=True):
        for key in a.keys():
            assert torch.equal(a[key], b[key]), key
        assert all(torch.equal(x, y) for x, y in zip(ga, gb))
    # the actor's terms as one block (its input is then a view of the mini-batch): the same again
    data["ref_observation"].apply_(lambda v: v * data["ref_mask"].unsqueeze(-1))  # masked rows zero, as the env
    for (a, ga), (b, gb) in zip(losses_and_grads(False), losses_and_grads(True, [actor.in_keys]), strict=True):
        for key in a.keys():
            assert torch.equal(a[key], b[key]), key
        assert all(torch.equal(x, y) for x, y in zip(ga, gb, strict=True))


@pytest.mark.parametrize("fill", [N, N - 5])
def test_row_gather_storage_gets_exactly_what_lazy_tensor_storage_gets(fill):
    """A 1-D integer index (what a sampler draws) is gathered with index_select, with the same
    values, keys, dtypes and batch size as LazyTensorStorage; a partly filled storage gathers only
    from its filled rows; every other index goes through LazyTensorStorage.get unchanged."""
    from torchrl_mmppo.transforms import RowGatherStorage

    data = make_batch()[:fill]
    ours, theirs = RowGatherStorage(N), LazyTensorStorage(N)
    for storage in (ours, theirs):
        storage.set(torch.arange(fill), data)
    gathers = []
    original = torch.Tensor.index_select

    def counting(self, *args, **kwargs):
        gathers.append(self.shape)
        return original(self, *args, **kwargs)

    index = torch.randint(0, fill, (11,))
    torch.Tensor.index_select = counting
    try:
        mine = ours.get(index)
    finally:
        torch.Tensor.index_select = original
    assert len(gathers) == len(list(data.keys(True, True)))  # one index_select per leaf, no advanced indexing
    expected = theirs.get(index)
    assert mine.batch_size == expected.batch_size == torch.Size([11])
    assert set(mine.keys(True, True)) == set(expected.keys(True, True))
    for key in expected.keys(True, True):
        assert mine[key].dtype == expected[key].dtype and torch.equal(mine[key], expected[key])
    for other in (slice(1, 4), 3, torch.rand(fill) > 0.5, torch.tensor([[0, 1], [2, 3]])):
        assert (ours.get(other) == theirs.get(other)).all()
    with pytest.raises(IndexError):
        ours.get(torch.tensor([fill + N]))  # out of range is an error, as with td[index]


def test_row_gather_storage_in_a_packed_buffer_samples_the_same_mini_batches():
    from torchrl_mmppo.transforms import RowGatherStorage

    batches = []
    for storage in (RowGatherStorage(N), LazyTensorStorage(N)):
        torch.manual_seed(3)
        rb = TensorDictReplayBuffer(storage=storage, sampler=SamplerWithoutReplacement(), batch_size=8,
                                    transform=PackTensors(blocks=[[("observation", "q"), "ref_mask"]]))
        rb.extend(make_batch())
        batches.append([rb.sample() for _ in range(4)])
    for mine, theirs in zip(*batches):
        assert set(mine.keys(True, True)) == set(theirs.keys(True, True))
        assert all(torch.equal(mine[k], theirs[k]) for k in theirs.keys(True, True))


@pytest.mark.parametrize("blocks", [(), [["contacts", ("observation", "pose")]]])
def test_wide_bools_integers_and_high_rank_leaves_round_trip_exactly(blocks):
    """Bools several columns wide (rank 2 and 3), float leaves of rank 4, int32/int64 leaves (rank 1 to 3,
    values float32 cannot hold) come back with their values, dtypes and shapes; only floats and bools are packed."""
    g = torch.Generator().manual_seed(5)
    big = 2**24 + 1  # not a float32: an integer leaf packed as one would come back changed
    data = TensorDict({
        "contacts": torch.rand(N, 4, generator=g) > 0.5,
        ("observation", "flags"): torch.rand(N, 2, 3, generator=g) > 0.5,
        ("observation", "pose"): torch.randn(N, 2, 3, 4, generator=g),
        "clip_index": torch.randint(0, 50, (N,), generator=g, dtype=torch.int32),
        "cells": big + torch.randint(0, 1000, (N, 2, 2), generator=g),
        "step": torch.arange(N),
    }, [N])
    rb = buffer(pack=True, blocks=blocks)
    rb.extend(data)
    stored = rb.storage[:]
    assert set(stored.keys()) == {"packed", "clip_index", "cells", "step", "index"}
    matrices = [stored["packed"]] if not blocks else [stored["packed", "0"], stored["packed", "rest"]]
    assert sum(m.shape[-1] for m in matrices) == 4 + 2 * 3 + 2 * 3 * 4
    for mb in rb:
        rows = mb["step"]
        for key in data.keys(True, True):
            value = mb[key]
            assert value.dtype == data[key].dtype and value.shape == data[key][rows].shape, key
            assert torch.equal(value, data[key][rows]), key
