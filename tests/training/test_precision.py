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
