"""LoRA: exact maths, merging, freezing, and the spec section 9 regressions (items 1 and 2)."""
import pytest
import torch
from torch import nn

from torchrl_mmppo.modules import LoRALinear, MMTransformer, inject_lora, lora_parameters, merge_lora


def _transformer(num_layers=2):
    torch.manual_seed(0)
    return MMTransformer(
        {"joints": 12, "vel": (3, 12)}, 5, ref_terms={"ref": 20}, d_model=16, num_heads=2, num_layers=num_layers
    )


def _inputs(n=7):
    g = torch.Generator().manual_seed(1)
    obs = {"joints": torch.randn(n, 12, generator=g), "vel": torch.randn(n, 3, 12, generator=g)}
    ref = {"ref": torch.randn(n, 20, generator=g)}
    mask = torch.arange(n) % 2 == 0
    return obs, ref, mask


def _randomise_lora(module, std=0.05):
    with torch.no_grad():
        for m in module.modules():
            if isinstance(m, LoRALinear):
                m.lora_B.normal_(0.0, std)


def test_lora_linear_matches_hand_formula():
    torch.manual_seed(0)
    base = nn.Linear(6, 4)
    layer = LoRALinear(base, r=3, alpha=12)
    _randomise_lora(layer, std=0.3)
    x = torch.randn(5, 6)
    expected = x @ base.weight.T + base.bias + (12 / 3) * (x @ layer.lora_A.T @ layer.lora_B.T)
    torch.testing.assert_close(layer(x), expected, rtol=0, atol=1e-5)
    assert layer.scaling == 4.0
    assert layer.lora_A.shape == (3, 6) and layer.lora_B.shape == (4, 3)
    assert not base.weight.requires_grad and not base.bias.requires_grad


def test_zero_initialised_lora_leaves_output_unchanged():
    net = _transformer()
    obs, ref, mask = _inputs()
    before = net(obs, ref, mask)
    names = inject_lora(net, r=4, alpha=8, dropout=0.05)
    assert all(isinstance(net.get_submodule(n), LoRALinear) for n in names)
    assert all(not m.lora_B.detach().any() for m in net.modules() if isinstance(m, LoRALinear))
    assert torch.equal(net(obs, ref, mask), before)


def test_merge_and_unmerge_reproduce_outputs():
    net = _transformer()
    obs, ref, mask = _inputs()
    inject_lora(net, r=4, alpha=8, dropout=0.05)
    _randomise_lora(net)
    net.eval()
    adapted = net(obs, ref, mask)
    weights = {n: m.base.weight.clone() for n, m in net.named_modules() if isinstance(m, LoRALinear)}
    merge_lora(net)
    assert all(m.merged for m in net.modules() if isinstance(m, LoRALinear))
    torch.testing.assert_close(net(obs, ref, mask), adapted, rtol=0, atol=1e-6)
    merge_lora(net)  # idempotent
    torch.testing.assert_close(net(obs, ref, mask), adapted, rtol=0, atol=1e-6)
    for name, m in net.named_modules():
        if isinstance(m, LoRALinear):
            assert not torch.equal(m.base.weight, weights[name])
            m.unmerge()
            torch.testing.assert_close(m.base.weight, weights[name], rtol=0, atol=1e-6)
    torch.testing.assert_close(net(obs, ref, mask), adapted, rtol=0, atol=1e-6)


def test_spec9_item1_lora_on_out_proj_changes_output_and_gets_gradients():
    net = _transformer()
    obs, ref, mask = _inputs()
    before = net(obs, ref, mask).detach()
    names = inject_lora(net, r=4, alpha=8, dropout=0.0, target_modules=("out_proj",))
    assert names == ["layers.0.attn.out_proj", "layers.1.attn.out_proj"]
    _randomise_lora(net, std=0.2)
    out = net(obs, ref, mask)
    assert (out - before).abs().max() > 1e-3
    out.square().sum().backward()
    for name in names:
        layer = net.get_submodule(name)
        assert layer.lora_A.grad is not None and layer.lora_A.grad.abs().max() > 0, name
        assert layer.lora_B.grad is not None and layer.lora_B.grad.abs().max() > 0, name


def test_spec9_item1_refuses_fused_multihead_attention_out_proj():
    """The reference's defect: an adapter on nn.MultiheadAttention.out_proj is never called."""
    net = nn.ModuleDict({"mha": nn.MultiheadAttention(8, 2, batch_first=True), "head": nn.Linear(8, 1)})
    with pytest.raises(ValueError, match="MultiheadAttention"):
        inject_lora(net, target_modules=("out_proj",))


def test_spec9_item2_only_lora_trains_and_base_stays_bit_identical():
    net = _transformer()
    obs, ref, mask = _inputs()
    inject_lora(net, r=4, alpha=8, dropout=0.05)
    lora = {id(p) for p in lora_parameters(net)}
    assert len(lora) == 2 * 4 * 2  # (A, B) x (q, k, v, out) x 2 layers
    for name, p in net.named_parameters():
        assert p.requires_grad == (id(p) in lora), name
    base_before = {n: p.detach().clone() for n, p in net.named_parameters() if id(p) not in lora}
    out_before = net(obs, ref, mask).detach()
    # even an optimizer over ALL parameters, with weight decay, must not move the base
    optim = torch.optim.AdamW(net.parameters(), lr=1e-2, weight_decay=0.1)
    for _ in range(3):
        optim.zero_grad()
        (net(obs, ref, mask) - 1.0).square().mean().backward()
        optim.step()
    for name, p in net.named_parameters():
        if id(p) not in lora:
            assert p.grad is None, name
            assert torch.equal(p, base_before[name]), name
    assert (net(obs, ref, mask) - out_before).abs().max() > 1e-4


def test_inject_lora_returns_names_and_matches_suffixes_only():
    net = nn.Sequential()
    net.add_module("enc", nn.Linear(3, 4))
    net.add_module("my_q_proj", nn.Linear(4, 4))
    net.add_module("q_proj", nn.Linear(4, 4))
    net.add_module("scale", nn.Module())
    net.scale.log_std = nn.Parameter(torch.zeros(4))
    assert inject_lora(net, r=2, target_modules=("q_proj",)) == ["q_proj"]
    assert isinstance(net.my_q_proj, nn.Linear) and not isinstance(net.my_q_proj, LoRALinear)
    assert not net.scale.log_std.requires_grad and not net.enc.weight.requires_grad
    # full qualified names and a bare string work too
    assert inject_lora(net, r=2, target_modules="enc") == ["enc"]


def test_inject_lora_raises_when_nothing_matches():
    net = nn.Sequential(nn.Linear(3, 4))
    with pytest.raises(ValueError, match=r"no nn.Linear matched .* layers are: \[0\]"):
        inject_lora(net, target_modules=("q_proj",))
    inject_lora(net, target_modules=("0",))
    with pytest.raises(ValueError, match="no nn.Linear matched"):  # already adapted: nothing left
        inject_lora(net, target_modules=("0",))


@pytest.mark.parametrize("kwargs", [{"r": 0}, {"r": 2.5}, {"dropout": 1.0}])
def test_lora_linear_rejects_bad_arguments(kwargs):
    with pytest.raises(ValueError):
        LoRALinear(nn.Linear(2, 2), **kwargs)
    with pytest.raises(TypeError):
        LoRALinear(nn.Conv1d(2, 2, 1))


def test_merged_state_travels_with_the_checkpoint():
    net = _transformer()
    obs, ref, mask = _inputs()
    inject_lora(net, r=4, dropout=0.0)
    _randomise_lora(net)
    adapted = net(obs, ref, mask).detach()
    merge_lora(net)
    fresh = _transformer()
    inject_lora(fresh, r=4, dropout=0.0)
    fresh.load_state_dict(net.state_dict())
    assert all(m.merged for m in fresh.modules() if isinstance(m, LoRALinear))
    torch.testing.assert_close(fresh(obs, ref, mask), adapted, rtol=0, atol=1e-6)


def test_loading_an_unmerged_checkpoint_into_a_merged_layer_clears_the_flag():
    net = _transformer()
    obs, ref, mask = _inputs()
    inject_lora(net, r=4, dropout=0.0)
    _randomise_lora(net)
    state = {k: v.clone() for k, v in net.state_dict().items()}
    adapted = net(obs, ref, mask).detach()
    merge_lora(net)
    net.load_state_dict(state)
    assert not any(m.merged for m in net.modules() if isinstance(m, LoRALinear))
    torch.testing.assert_close(net(obs, ref, mask), adapted, rtol=0, atol=1e-6)


@pytest.mark.parametrize("alpha", [0, -16.0, float("nan"), float("inf")])
def test_lora_alpha_must_be_positive_and_finite(alpha):
    """Before: alpha <= 0 was accepted (a zero or sign-flipped update, silently)."""
    with pytest.raises(ValueError, match=r"LoRA alpha must be a finite number > 0 \(the update is scaled by alpha / r\)"):
        LoRALinear(nn.Linear(2, 2), r=2, alpha=alpha)
    with pytest.raises(ValueError, match="LoRA alpha"):
        inject_lora(nn.Sequential(nn.Linear(2, 2)), r=2, alpha=alpha, target_modules=("0",))


@pytest.mark.parametrize("x_requires_grad", [False, True])
def test_under_autocast_the_input_is_cast_once_with_the_same_outputs_and_gradients(x_requires_grad):
    """bf16 autocast: x is cast once for the base layer and the adapter (autocast alone casts it twice);
    outputs and gradients are those of the plain formula under autocast, bit for bit."""
    torch.manual_seed(0)
    layer = LoRALinear(nn.Linear(12, 6), r=3, alpha=6)
    with torch.no_grad():
        layer.lora_B.normal_()
    x = torch.randn(5, 12, requires_grad=x_requires_grad)
    casts = []

    class Count(torch.overrides.TorchFunctionMode):
        def __torch_function__(self, func, types, args=(), kwargs=None):
            if func is torch.Tensor.to:
                casts.append(func)
            return func(*args, **(kwargs or {}))

    with torch.autocast("cpu", dtype=torch.bfloat16):
        with Count():
            y = layer(x)
        h = (x @ layer.lora_A.t()) * layer.scaling
        expected = torch.addmm(layer.base(x), h, layer.lora_B.t())
    assert y.dtype == expected.dtype == torch.bfloat16 and torch.equal(y, expected)
    assert len(casts) == (0 if x_requires_grad else 1)
    params = [layer.lora_A, layer.lora_B] + ([x] if x_requires_grad else [])
    g = torch.randn_like(y)
    for a, b in zip(torch.autograd.grad(y, params, g), torch.autograd.grad(expected, params, g), strict=True):
        assert torch.equal(a, b)
