"""Batched quaternion and rotation helpers in torch (unit quaternions ``(w, x, y, z)``, MuJoCo's order).

Every function works on any leading batch shape, in the inputs' dtype and on their device, so the
task code (:mod:`torchrl_mmppo.envs.mimic_task`), the motion library and the mirror operators share
one implementation on CPU or GPU. ``R(q)`` is the rotation matrix of ``q`` (local -> world), as
MuJoCo's ``mju_quat2Mat``; ``tests/envs/test_quaternion.py`` checks them against MuJoCo.
"""
from __future__ import annotations

import torch

__all__ = ["quat_mul", "quat_conj", "quat_normalize", "quat_rotate", "quat_rotate_inv", "quat_to_matrix", "nlerp"]


def quat_mul(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Hamilton product ``a * b`` of quaternions ``[..., 4]`` (the rotation ``b`` then ``a``).

    Example:
        >>> import torch
        >>> q = torch.tensor([0.0, 0.0, 0.0, 1.0])  # half turn about z
        >>> quat_mul(q, q).tolist()
        [-1.0, 0.0, 0.0, 0.0]
    """
    aw, ax, ay, az = a.unbind(-1)
    bw, bx, by, bz = b.unbind(-1)
    return torch.stack(
        [aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
         aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw], dim=-1)


def quat_conj(q: torch.Tensor) -> torch.Tensor:
    """Conjugate ``(w, -x, -y, -z)``: the inverse rotation of a unit quaternion.

    Example:
        >>> import torch
        >>> quat_conj(torch.tensor([1.0, 2.0, 3.0, 4.0])).tolist()
        [1.0, -2.0, -3.0, -4.0]
    """
    return torch.cat([q[..., :1], -q[..., 1:]], dim=-1)


def quat_normalize(q: torch.Tensor) -> torch.Tensor:
    """``q / |q|`` over the last axis.

    Example:
        >>> import torch
        >>> quat_normalize(torch.tensor([2.0, 0.0, 0.0, 0.0])).tolist()
        [1.0, 0.0, 0.0, 0.0]
    """
    return q / torch.linalg.vector_norm(q, dim=-1, keepdim=True)


def _rotate(w: torch.Tensor, u: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    t = 2.0 * torch.linalg.cross(u, v, dim=-1)
    return v + w * t + torch.linalg.cross(u, t, dim=-1)


def quat_rotate(q: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """``R(q) v``: vectors ``v [..., 3]`` in the frame of unit quaternion ``q`` expressed in the world frame.

    Example:
        >>> import math, torch
        >>> q = torch.tensor([math.cos(math.pi / 4), 0.0, 0.0, math.sin(math.pi / 4)])  # +90 deg about z
        >>> [round(x, 6) for x in quat_rotate(q, torch.tensor([1.0, 0.0, 0.0])).tolist()]
        [0.0, 1.0, 0.0]
    """
    q, v = torch.broadcast_tensors(q, torch.cat([v[..., :1], v], dim=-1))
    return _rotate(q[..., :1], q[..., 1:], v[..., 1:])


def quat_rotate_inv(q: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """``R(q)^T v``: world vectors ``v [..., 3]`` expressed in the frame of unit quaternion ``q``.

    Example:
        >>> import math, torch
        >>> q = torch.tensor([math.cos(math.pi / 4), 0.0, 0.0, math.sin(math.pi / 4)])  # +90 deg about z
        >>> [round(x, 6) for x in quat_rotate_inv(q, torch.tensor([0.0, 1.0, 0.0])).tolist()]
        [1.0, 0.0, 0.0]
    """
    q, v = torch.broadcast_tensors(q, torch.cat([v[..., :1], v], dim=-1))
    return _rotate(q[..., :1], -q[..., 1:], v[..., 1:])


def quat_to_matrix(q: torch.Tensor) -> torch.Tensor:
    """Rotation matrices ``R(q)`` ``[..., 3, 3]`` of quaternions ``[..., 4]`` (normalised here).

    Example:
        >>> import torch
        >>> quat_to_matrix(torch.tensor([0.0, 0.0, 0.0, 1.0])).tolist()  # half turn about z
        [[-1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, 1.0]]
    """
    q = quat_normalize(q)
    w, x, y, z = q.unbind(-1)
    return torch.stack(
        [
            1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
            2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
            2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
        ],
        dim=-1,
    ).reshape(q.shape[:-1] + (3, 3))


def nlerp(q0: torch.Tensor, q1: torch.Tensor, alpha) -> torch.Tensor:
    """Normalised linear interpolation from ``q0`` (``alpha`` 0) to ``q1`` (``alpha`` 1) on the short arc.

    ``q`` and ``-q`` are the same rotation: ``q1`` is flipped where ``q0 . q1 < 0``.

    Example:
        >>> import torch
        >>> q0, q1 = torch.tensor([1.0, 0.0, 0.0, 0.0]), torch.tensor([0.0, 0.0, 0.0, -1.0])
        >>> [round(x, 4) for x in nlerp(q0, q1, 0.5).tolist()]
        [0.7071, 0.0, 0.0, -0.7071]
    """
    q1 = torch.where((q0 * q1).sum(-1, keepdim=True) < 0, -q1, q1)
    return quat_normalize((1 - alpha) * q0 + alpha * q1)
