import pytest
import torch

from torchrl_mmppo.modules import Discriminator

torch.set_num_threads(1)


def test_output_is_one_logit_per_pair():
    disc = Discriminator(5, hidden=(16, 8))
    assert disc(torch.randn(7, 5), torch.randn(7, 5)).shape == (7, 1)
    assert disc(torch.randn(2, 3, 5), torch.randn(2, 3, 5)).shape == (2, 3, 1)
    assert disc.mlp[0].in_features == 10


def test_normaliser_is_shared_by_all_feature_batches():
    torch.manual_seed(0)
    disc = Discriminator(3, hidden=(8,))
    policy = torch.randn(50, 3) * 2.0 + 1.0
    expert = torch.randn(30, 3) * 0.5 - 4.0
    disc.update_normalizer(policy, expert)
    everything = torch.cat([policy, expert])
    rms = disc.normalizer
    torch.testing.assert_close(rms.mean, everything.mean(0), atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(rms.var, everything.var(0, unbiased=False), atol=1e-3, rtol=1e-3)
    x = torch.randn(4, 3)
    torch.testing.assert_close(disc.normalize(x), (x - rms.mean) / rms.var.sqrt())
    pair = disc.normalize_pair(policy[:4], expert[:4])
    torch.testing.assert_close(pair, torch.cat([disc.normalize(policy[:4]), disc.normalize(expert[:4])], -1))


def test_forward_is_mlp_of_normalised_pair():
    disc = Discriminator(2, hidden=(4,))
    disc.update_normalizer(torch.randn(20, 2) * 3)
    a, b = torch.randn(5, 2), torch.randn(5, 2)
    torch.testing.assert_close(disc(a, b), disc.mlp(disc.normalize_pair(a, b)))


def test_normalize_false_feeds_raw_features():
    disc = Discriminator(2, hidden=(4,), normalize=False)
    assert disc.normalizer is None
    disc.update_normalizer(torch.randn(3, 2) * 10)
    a, b = torch.randn(5, 2), torch.randn(5, 2)
    torch.testing.assert_close(disc(a, b), disc.mlp(torch.cat([a, b], -1)))


def test_clip_bounds_normalised_features():
    disc = Discriminator(2, hidden=(4,), clip=1.0)
    assert disc.normalize(torch.full((3, 2), 10.0)).max() == 1.0


def test_state_dict_round_trip_keeps_running_stats():
    torch.manual_seed(1)
    disc = Discriminator(4, hidden=(8,))
    disc.update_normalizer(torch.randn(40, 4) * 3 + 2)
    other = Discriminator(4, hidden=(8,))
    other.load_state_dict(disc.state_dict())
    assert {"normalizer.mean", "normalizer.var", "normalizer.count"} <= set(disc.state_dict())
    a, b = torch.randn(6, 4), torch.randn(6, 4)
    torch.testing.assert_close(other(a, b), disc(a, b), rtol=0, atol=0)


def test_bad_shapes_raise_clear_errors():
    disc = Discriminator(3, hidden=(4,))
    with pytest.raises(ValueError, match="last dim 3"):
        disc(torch.randn(2, 4), torch.randn(2, 4))
    with pytest.raises(ValueError, match="last dim 6"):
        disc.logits(torch.randn(2, 5))
    with pytest.raises(ValueError, match="features\\[1\\]"):
        disc.update_normalizer(torch.randn(2, 3), torch.randn(2, 2))
    with pytest.raises(ValueError, match="feature_dim"):
        Discriminator(0)
