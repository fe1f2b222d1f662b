"""The loss helpers of objectives/utils.py."""
import math

import pytest
import torch

from torchrl_mmppo.objectives.utils import gaussian_kl, masked_mean


def test_gaussian_kl_by_hand():
    old_loc, old_scale = torch.tensor([[0.0, 1.0], [0.5, -0.5]]), torch.tensor([[1.0, 0.5], [2.0, 1.0]])
    new_loc = torch.tensor([[0.2, 0.8], [0.0, 0.0]], requires_grad=True)
    new_scale = torch.tensor([[1.5, 0.5], [1.0, 3.0]])
    per = [
        sum(
            math.log(s1 / s0) + (s0**2 + (m0 - m1) ** 2) / (2 * s1**2) - 0.5
            for m0, s0, m1, s1 in zip(old_loc[i].tolist(), old_scale[i].tolist(), new_loc[i].tolist(), new_scale[i].tolist())
        )
        for i in range(2)
    ]
    kl = gaussian_kl(old_loc, old_scale, new_loc, new_scale)
    assert kl.shape == (2,) and kl.requires_grad  # per sample, differentiable (the original_kl mode)
    assert kl.tolist() == pytest.approx(per, rel=1e-6)
    assert float(masked_mean(kl, torch.tensor([False, True]))) == pytest.approx(per[1], rel=1e-6)
    assert float(masked_mean(kl, torch.tensor([False, False]))) == 0.0
