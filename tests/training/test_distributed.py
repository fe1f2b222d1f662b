import os
import socket

import pytest
import torch
import torch.multiprocessing as mp

from torchrl_mmppo.training.distributed import DistContext


def test_single_process_helpers_are_noops():
    ctx = DistContext.from_env()
    assert (ctx.rank, ctx.world_size, ctx.is_rank0, ctx.active) == (0, 1, True, False)
    p = torch.nn.Parameter(torch.ones(3))
    p.grad = torch.full((3,), 2.0)
    ctx.all_reduce_grads([p])
    assert torch.equal(p.grad, torch.full((3,), 2.0))
    assert ctx.mean(0.5) == 0.5


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _worker(rank: int, world: int, port: int, queue):
    os.environ.update(RANK=str(rank), WORLD_SIZE=str(world), LOCAL_RANK=str(rank),
                      MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    torch.manual_seed(rank)  # different on purpose: broadcast must make them equal
    ctx = DistContext.from_env()
    net = torch.nn.Linear(3, 2)
    ctx.broadcast_parameters([net])
    params = list(net.parameters())
    for p in params:
        p.grad = torch.full_like(p, float(rank + 1))  # rank 0: 1, rank 1: 2
    params[1].grad = None if rank == 1 else params[1].grad  # a missing grad counts as zero
    ctx.all_reduce_grads(params)
    kl = ctx.mean(0.1 * (rank + 1))
    # plain lists, not tensors: a tensor in a multiprocessing queue is shared through a file
    # descriptor served by this process, which may have exited by the time the parent reads it
    queue.put((rank, [p.detach().tolist() for p in params], [p.grad.tolist() for p in params], kl))
    ctx.close()


def test_two_ranks_broadcast_and_average_gradients():
    world, port = 2, _free_port()
    ctx = mp.get_context("spawn")
    queue = ctx.Queue()
    procs = [ctx.Process(target=_worker, args=(r, world, port, queue)) for r in range(world)]
    for p in procs:
        p.start()
    out = {r: ([torch.tensor(x) for x in w], [torch.tensor(x) for x in g], kl)
           for r, w, g, kl in (queue.get(timeout=120) for _ in procs)}
    for p in procs:
        p.join(timeout=60)
        assert p.exitcode == 0
    (w0, g0, kl0), (w1, g1, kl1) = out[0], out[1]
    assert all(torch.equal(a, b) for a, b in zip(w0, w1))
    assert torch.equal(g0[0], torch.full_like(g0[0], 1.5)) and torch.equal(g1[0], g0[0])
    assert torch.equal(g0[1], torch.full_like(g0[1], 0.5)) and torch.equal(g1[1], g0[1])
    assert kl0 == kl1 == pytest.approx(0.15)
