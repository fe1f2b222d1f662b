"""The torch quaternion helpers against MuJoCo's own (mju_mulQuat, mju_rotVecQuat, mju_quat2Mat)."""
import math

import mujoco
import numpy as np
import torch

from torchrl_mmppo.envs.quaternion import (
    nlerp,
    quat_conj,
    quat_mul,
    quat_normalize,
    quat_rotate,
    quat_rotate_inv,
    quat_to_matrix,
)


def _random_quats(n, seed):
    q = torch.from_numpy(np.random.default_rng(seed).standard_normal((n, 4)))
    return quat_normalize(q)


def test_products_rotations_and_matrices_match_mujoco():
    a, b = _random_quats(20, 0), _random_quats(20, 1)
    v = torch.from_numpy(np.random.default_rng(2).standard_normal((20, 3)))
    prod, rot, rot_inv, mat = quat_mul(a, b), quat_rotate(a, v), quat_rotate_inv(a, v), quat_to_matrix(a)
    for i in range(20):
        expected = np.zeros(4)
        mujoco.mju_mulQuat(expected, a[i].numpy(), b[i].numpy())
        np.testing.assert_allclose(prod[i].numpy(), expected, rtol=0, atol=1e-12)
        expected = np.zeros(3)
        mujoco.mju_rotVecQuat(expected, v[i].numpy(), a[i].numpy())
        np.testing.assert_allclose(rot[i].numpy(), expected, rtol=0, atol=1e-12)
        m = np.zeros(9)
        mujoco.mju_quat2Mat(m, a[i].numpy())
        np.testing.assert_allclose(mat[i].numpy(), m.reshape(3, 3), rtol=0, atol=1e-12)
        np.testing.assert_allclose(rot_inv[i].numpy(), m.reshape(3, 3).T @ v[i].numpy(), rtol=0, atol=1e-12)
    identity = quat_mul(quat_conj(a), a)
    torch.testing.assert_close(identity, torch.tensor([1.0, 0, 0, 0], dtype=torch.float64).expand(20, 4))


def test_nlerp_takes_the_short_arc_and_hits_the_ends():
    q0 = torch.tensor([1.0, 0.0, 0.0, 0.0])
    half = math.sqrt(0.5)
    q1 = torch.tensor([-half, 0.0, 0.0, -half])  # +90 deg about z, written with w < 0
    mid = nlerp(q0, q1, 0.5)
    expected = torch.tensor([math.cos(math.pi / 8), 0.0, 0.0, math.sin(math.pi / 8)])
    torch.testing.assert_close(mid, expected)  # 45 deg, not the long way round
    torch.testing.assert_close(nlerp(q0, q1, 0.0), q0)
    torch.testing.assert_close(nlerp(q0, q1, 1.0), -q1)
    alpha = torch.tensor([0.0, 0.5, 1.0])[:, None]
    assert nlerp(q0, q1, alpha).shape == (3, 4)
