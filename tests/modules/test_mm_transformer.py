"""MMTransformer: shapes, history, reference masking, attention maths and input checks."""
import pytest
import torch
from torch import nn
import torch.nn.functional as F

from torchrl_mmppo.modules import MMTransformer
from torchrl_mmppo.modules.mm_transformer import (
    SelfAttention,
    SwiGLUProjection,
    TemporalConvEncoder,
)

OBS = {"joints": (4, 10), "joints_vel": 10, "gravity": 3}
REF = {"ref_joints": 50, "ref_root": 35}


def _net(num_layers=2, **kwargs):
    torch.manual_seed(0)
    return MMTransformer(OBS, 6, ref_terms=REF, d_model=16, num_heads=4, num_layers=num_layers, **kwargs)


def _data(batch=(6,), seed=1):
    g = torch.Generator().manual_seed(seed)
    obs = {k: torch.randn(*batch, *((v,) if isinstance(v, int) else v), generator=g) for k, v in OBS.items()}
    ref = {k: torch.randn(*batch, v, generator=g) for k, v in REF.items()}
    return obs, ref


@pytest.mark.parametrize("batch", [(), (5,), (2, 3)])
def test_output_shape_for_any_batch_shape(batch):
    net = _net()
    obs, ref = _data(batch)
    assert net(obs).shape == (*batch, 6)
    assert net(obs, ref).shape == (*batch, 6)
    assert net(obs, ref, torch.ones(batch, dtype=torch.bool)).shape == (*batch, 6)


def test_history_terms_use_the_temporal_encoder():
    net = _net()
    kinds = {tok.terms: type(tok.encoder) for tok in net.obs_tokenizers}
    assert kinds[("joints",)] is TemporalConvEncoder
    assert kinds[("joints_vel",)] is SwiGLUProjection
    enc = net.obs_tokenizers[0].encoder
    assert enc(torch.randn(7, 4, 10)).shape == (7, 16)
    # the history is not pooled away: changing only the oldest frame changes the token
    x = torch.randn(2, 4, 10)
    y = x.clone()
    y[:, 0] += 1.0
    assert (enc(x) - enc(y)).abs().max() > 1e-4


def test_history_length_one_is_squeezed_and_wrong_history_raises():
    torch.manual_seed(0)
    net = MMTransformer({"q": (1, 5)}, 2, d_model=8, num_heads=2, num_layers=1)
    x = torch.randn(3, 1, 5)
    assert isinstance(net.obs_tokenizers[0].encoder, SwiGLUProjection)
    assert net({"q": x}).shape == (3, 2)
    with pytest.raises(ValueError, match=r"'joints' has shape \(6, 3, 10\), expected \[\*B, 4, 10\]"):
        obs, _ = _data()
        obs["joints"] = obs["joints"][:, :3]
        _net()(obs)


def test_masked_samples_equal_no_reference_on_a_mixed_batch():
    net = _net(num_layers=2)
    obs, ref = _data((9,))
    mask = torch.tensor([True, False, True, False, False, True, True, False, True])
    mixed = net(obs, ref, mask)
    no_ref = net(obs)
    all_ref = net(obs, ref, torch.ones(9, dtype=torch.bool))
    torch.testing.assert_close(mixed[~mask], no_ref[~mask], rtol=0, atol=1e-6)
    torch.testing.assert_close(mixed[mask], all_ref[mask], rtol=0, atol=1e-6)
    # the reference matters where it is valid (otherwise the check above would be vacuous)
    assert (all_ref[mask] - no_ref[mask]).abs().max() > 1e-3


def test_masked_reference_content_cannot_leak():
    net = _net()
    obs, ref = _data((4,))
    mask = torch.tensor([True, False, False, True])
    junk = {k: v.clone() for k, v in ref.items()}
    junk["ref_joints"][~mask] = float("nan")
    junk["ref_root"][~mask] = 1e6
    out = net(obs, junk, mask)
    assert torch.isfinite(out).all()
    torch.testing.assert_close(out, net(obs, ref, mask), rtol=0, atol=1e-6)


def test_whole_batch_masked_equals_no_reference_and_grads_flow():
    net = _net()
    obs, ref = _data((4,))
    out = net(obs, ref, torch.zeros(4, dtype=torch.bool))
    torch.testing.assert_close(out, net(obs), rtol=0, atol=0)
    mixed = net(obs, ref, torch.tensor([True, False, True, False]))
    mixed.sum().backward()
    assert net.ref_embedding.grad.abs().max() > 0 and net.obs_embedding.grad.abs().max() > 0


def test_self_attention_matches_torch_multihead_attention():
    """Same maths as nn.MultiheadAttention with a key padding mask, via explicit projections."""
    torch.manual_seed(0)
    d, h = 16, 4
    attn = SelfAttention(d, h)
    mha = nn.MultiheadAttention(d, h, batch_first=True)
    with torch.no_grad():
        mha.in_proj_weight.copy_(torch.cat([attn.q_proj.weight, attn.k_proj.weight, attn.v_proj.weight]))
        mha.in_proj_bias.copy_(torch.cat([attn.q_proj.bias, attn.k_proj.bias, attn.v_proj.bias]))
        mha.out_proj.weight.copy_(attn.out_proj.weight)
        mha.out_proj.bias.copy_(attn.out_proj.bias)
    x = torch.randn(3, 7, d)
    keep = torch.ones(3, 7, dtype=torch.bool)
    keep[1, 4:] = False
    keep[2, 6:] = False
    ours = attn(x, keep[:, None, None, :])
    theirs, _ = mha(x, x, x, key_padding_mask=~keep, need_weights=False)
    torch.testing.assert_close(ours, theirs, rtol=0, atol=1e-5)


def test_attention_uses_explicit_projections_and_sdpa(monkeypatch):
    net = _net(num_layers=2)
    assert not any(isinstance(m, nn.MultiheadAttention) for m in net.modules())
    for layer in net.layers:
        for name in ("q_proj", "k_proj", "v_proj", "out_proj"):
            assert type(getattr(layer.attn, name)) is nn.Linear
    calls = []
    real = F.scaled_dot_product_attention

    def spy(*args, **kwargs):
        calls.append(kwargs.get("attn_mask"))
        return real(*args, **kwargs)

    monkeypatch.setattr(F, "scaled_dot_product_attention", spy)
    obs, ref = _data((4,))
    net(obs, ref, torch.tensor([True, False, True, True]))
    assert len(calls) == 2 and calls[0].dtype == torch.bool and calls[0].shape == (4, 1, 1, 1 + 3 + 1 + 2 + 1)
    calls.clear()
    net(obs, ref)
    assert calls == [None, None]  # no mask needed when every reference is valid


def test_token_layout_groups_and_embeddings():
    torch.manual_seed(0)
    net = MMTransformer(
        OBS, 6, ref_terms=REF, obs_groups={"joint_state": ["joints_vel", "gravity"], "history": ["joints"]},
        d_model=16, num_heads=4, num_layers=1,
    )
    assert net.obs_embedding.shape == (2, 16) and net.ref_embedding.shape == (2, 16)
    assert net.sep_tokens.shape == (2, 16) and net.cls_token.shape == (1, 1, 16)
    assert net(*_data((3,))).shape == (3, 6)
    with pytest.raises(ValueError, match="different history lengths"):
        MMTransformer(OBS, 6, obs_groups={"all": list(OBS)}, d_model=16, num_heads=4)
    with pytest.raises(ValueError, match=r"missing \['gravity'\]"):
        MMTransformer(OBS, 6, obs_groups={"a": ["joints"], "b": ["joints_vel"]}, d_model=16, num_heads=4)


def test_paper_defaults():
    net = MMTransformer({"q": 4}, 2)
    assert net.d_model == 256 and len(net.layers) == 2 and net.layers[0].attn.num_heads == 8
    assert net.layers[0].fc1.out_features == 4 * 256
    assert all(m.p == 0.0 for m in net.modules() if isinstance(m, nn.Dropout))


def test_bad_inputs_raise_clear_errors():
    net = _net()
    obs, ref = _data((4,))
    with pytest.raises(KeyError, match="missing observation term 'gravity'"):
        net({k: v for k, v in obs.items() if k != "gravity"})
    with pytest.raises(ValueError, match="ref_mask must be bool of shape"):
        net(obs, ref, torch.ones(4))
    with pytest.raises(ValueError, match="batch shape"):
        net(obs, {k: v[:3] for k, v in ref.items()})
    with pytest.raises(ValueError, match="no ref_terms"):
        MMTransformer({"q": 4}, 2, d_model=8, num_heads=2)({"q": torch.randn(2, 4)}, {"r": torch.randn(2, 3)})
    with pytest.raises(ValueError, match="divisible"):
        MMTransformer({"q": 4}, 2, d_model=10, num_heads=4)


def test_terms_from_a_composite_spec():
    from torchrl.data import Composite, Unbounded

    obs = Composite(joints=Unbounded(shape=(4, 3, 10)), gravity=Unbounded(shape=(4, 3)), shape=(4,))
    net = MMTransformer(obs, 2, ref_terms=Composite(ref=Unbounded(shape=(4, 7)), shape=(4,)),
                        d_model=8, num_heads=2, num_layers=1)
    assert net.obs_shapes == {"joints": (3, 10), "gravity": (3,)} and net.ref_shapes == {"ref": (7,)}
    assert net(obs.rand(), {"ref": torch.randn(4, 7)}).shape == (4, 2)


def test_transformer_critic_runs_under_torchrl_vmapped_gae():
    """TorchRL's GAE runs the critic under vmap: the all-valid / none-valid shortcuts must not break it."""
    from tensordict import TensorDict
    from torchrl.data import Bounded, Composite, Unbounded
    from torchrl.objectives.value import GAE

    from torchrl_mmppo.modules import make_critic

    torch.manual_seed(0)
    spec = Composite(
        observation=Composite(q=Unbounded(shape=(4,))),
        ref_observation=Composite(r=Unbounded(shape=(6,))),
        ref_mask=Bounded(low=0, high=1, shape=(), dtype=torch.bool),
    )
    critic = make_critic(spec, backbone="transformer", transformer="cpu")
    n, t = 3, 5

    def obs():
        return {("observation", "q"): torch.randn(n, t, 4), ("ref_observation", "r"): torch.randn(n, t, 6),
                "ref_mask": torch.rand(n, t) > 0.5}

    td = TensorDict(obs(), [n, t])
    nxt = TensorDict(obs(), [n, t])
    nxt.update({"reward": torch.randn(n, t, 1), "done": torch.zeros(n, t, 1, dtype=torch.bool),
                "terminated": torch.zeros(n, t, 1, dtype=torch.bool)})
    td.set("next", nxt)
    with torch.no_grad():
        vmapped = GAE(gamma=0.9, lmbda=0.9, value_network=critic, vectorized=True)(td.clone())
        looped = GAE(gamma=0.9, lmbda=0.9, value_network=critic, vectorized=True, deactivate_vmap=True)(td.clone())
    torch.testing.assert_close(vmapped["advantage"], looped["advantage"], atol=1e-5, rtol=1e-5)


def test_attention_under_cpu_autocast_runs_in_fp32(monkeypatch):
    """bf16 autocast on CPU: the projections in bf16, the attention itself in fp32 (the CPU bf16 flash
    kernel is the slow part of a bf16 update at 5-19 tokens); fp32 inputs take the plain call."""
    torch.manual_seed(0)
    attn = SelfAttention(16, 4)
    x = torch.randn(3, 5, 16)
    mask = torch.tensor([True, True, True, False, False]).expand(3, 1, 1, 5)
    seen = []
    real = F.scaled_dot_product_attention

    def spy(q, *args, **kwargs):
        seen.append((q.dtype, torch.is_autocast_enabled("cpu")))
        return real(q, *args, **kwargs)

    monkeypatch.setattr(F, "scaled_dot_product_attention", spy)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        y = attn(x, mask)
        q, k, v = (attn._heads(p(x)) for p in (attn.q_proj, attn.k_proj, attn.v_proj))
    assert seen[0] == (torch.float32, False)
    expected = real(q.float(), k.float(), v.float(), attn_mask=mask).to(torch.bfloat16)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        expected = attn.out_proj(expected.transpose(1, 2).reshape(3, 5, 16))
    assert y.dtype == torch.bfloat16 and torch.equal(y, expected)
    seen.clear()
    y32 = attn(x, mask)  # no autocast: one call on the fp32 projections, as before
    assert seen == [(torch.float32, False)]
    q, k, v = (attn._heads(p(x)) for p in (attn.q_proj, attn.k_proj, attn.v_proj))
    assert torch.equal(y32, attn.out_proj(real(q, k, v, attn_mask=mask).transpose(1, 2).reshape(3, 5, 16)))
