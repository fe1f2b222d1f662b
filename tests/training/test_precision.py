import functools

import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule

from torchrl_mmppo.training.precision import autocast_forward


def test_bf16_forward_fp32_outputs_and_unchanged_state_dict():
    torch.manual_seed(0)
    lin = torch.nn.Linear(16, 8)
    ref = torch.nn.Linear(16, 8)
    ref.load_state_dict(lin.state_dict())
    module = TensorDictModule(torch.nn.Sequential(lin, torch.nn.Tanh()), ["x"], ["y"])
    keys = set(module.state_dict())
    assert autocast_forward([module], "cpu") == 1
    x = torch.randn(5, 16)
    y = module(TensorDict({"x": x}, [5]))["y"]
    assert y.dtype == torch.float32
    bf16 = torch.tanh(torch.nn.functional.linear(x.bfloat16(), ref.weight.bfloat16(), ref.bias.bfloat16())).float()
    fp32 = torch.tanh(ref(x))
    assert torch.allclose(y, bf16, atol=1e-2) and not torch.equal(y, fp32)
    assert set(module.state_dict()) == keys and lin.weight.dtype == torch.float32
    y.sum().backward()
    assert lin.weight.grad is not None and lin.weight.grad.dtype == torch.float32


def test_wrapping_is_idempotent_and_skips_parameterless():
    module = TensorDictModule(torch.nn.Linear(2, 2), ["x"], ["y"])
    assert autocast_forward([module, module], "cpu") == 2  # counted twice, wrapped once
    forward = module.module.forward
    assert isinstance(forward, functools.partial) and not isinstance(forward.args[0], functools.partial)
    assert autocast_forward([TensorDictModule(torch.nn.Identity(), ["x"], ["y"])], "cpu") == 0


def test_actor_and_dagger_networks_run_in_bf16():
    """make_actor / make_dagger_network return ProbabilisticActors (TensorDictSequentials): the
    network inside must be wrapped, not the ModuleList of the sequence (which is never called)."""
    from torchrl.data import Bounded, Composite, Unbounded

    from torchrl_mmppo.modules import make_actor, make_critic, make_dagger_network

    spec = Composite(observation=Composite(q=Unbounded(shape=(4, 6)), shape=(4,)), shape=(4,))
    actor = make_actor(spec, Bounded(-1, 1, shape=(4, 3)), hidden_sizes=(8,))
    dagger = make_dagger_network(actor, r=2)
    critic = make_critic(spec, hidden_sizes=(8,))
    assert autocast_forward([actor, dagger, critic], "cpu") == 3
    seen = []
    for net in (actor, dagger, critic):
        first = next(m for m in net.modules() if isinstance(m, torch.nn.Linear))
        first.register_forward_hook(lambda mod, args, out: seen.append(out.dtype))
    td = spec.rand()
    with torch.no_grad():
        out = critic(dagger(actor(td)))
    assert seen == [torch.bfloat16] * 3
    assert out["loc"].dtype == out["dagger", "loc"].dtype == out["state_value"].dtype == torch.float32
