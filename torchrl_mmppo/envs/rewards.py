"""dm_control's mocap tracking reward (``comic``) and termination error, batched torch.

These are batched transcriptions of ``dm_control.locomotion.tasks.reference_pose.rewards``
(``comic_reward_fn`` = 0.5 * ``termination_reward_fn`` + 0.5 * ``multi_term_pose_reward_fn``) and of
``ReferencePosesTask._compute_termination_error`` in ``tracking.py``. Every function takes tensors with
a leading batch dimension ``N`` (any float dtype, any device) and returns ``[N]`` tensors;
``tests/envs/test_comic_reward.py`` checks them against dm_control's own functions on the same walker
and reference features.

Feature names and shapes follow dm_control's ``utils.get_features`` (``J`` joints, ``B`` tracking bodies):

* ``center_of_mass`` [N, 3]: world-frame centre of mass of the walker;
* ``joints_velocity`` [N, J]: joint velocities (mocap order);
* ``appendages`` [N, 15] (or [N, 5, 3]): end effectors and head relative to the root, in the root frame;
* ``body_quaternions`` [N, B, 4]: world-frame body orientations (w, x, y, z);
* for the termination error: ``joints`` [N, J] and ``body_positions`` [N, B, 3] (world frame).
"""
from __future__ import annotations

import torch

from torchrl_mmppo.envs.quaternion import quat_normalize

__all__ = ["bounded_quat_dist", "tracking_error", "comic_reward", "COMIC_TERMS"]

COMIC_TERMS = ("appendages", "body_quaternions", "center_of_mass", "joints_velocity", "termination")


def bounded_quat_dist(source: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Half the rotation angle between two orientations, in [0, pi/2], over the last axis: ``[..., 4] -> [...]``.

    Same as dm_control's ``rewards.bounded_quat_dist`` (without its trailing singleton axis, and without
    normalising the inputs in place).

    Example:
        >>> import math, torch
        >>> q = torch.tensor([[1.0, 0, 0, 0]], dtype=torch.float64)
        >>> r = torch.tensor([[math.cos(0.25), math.sin(0.25), 0, 0]], dtype=torch.float64)  # 0.5 rad about x
        >>> round(float(bounded_quat_dist(q, r)[0]), 6)
        0.25
    """
    dist = 2.0 * (quat_normalize(source) * quat_normalize(target)).sum(-1) ** 2 - 1.0
    return 0.5 * torch.arccos(dist.clamp(max=1.0))


def _sum_sq(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return (a - b).reshape(a.shape[0], -1).square().sum(1)


def tracking_error(
    joints: torch.Tensor,
    ref_joints: torch.Tensor,
    body_positions: torch.Tensor,
    ref_body_positions: torch.Tensor,
    body_error_multiplier: float = 1.0,
) -> torch.Tensor:
    """dm_control's termination error: ``0.5 * m * mean|d body_pos| + 0.5 * mean|d joints|``, ``[N]``.

    The means run over every joint and over every coordinate of every tracking body (metres and
    radians mixed, as dm_control does). Episodes terminate where this exceeds the threshold (0.3).

    Example:
        >>> import torch
        >>> j, b = torch.zeros(1, 56, dtype=torch.float64), torch.zeros(1, 31, 3, dtype=torch.float64)
        >>> round(float(tracking_error(j, j + 0.2, b, b + 0.1)[0]), 6)
        0.15
    """
    n = joints.shape[0]
    error_joints = (joints - ref_joints).abs().reshape(n, -1).mean(1)
    error_bodies = (body_positions - ref_body_positions).abs().reshape(n, -1).mean(1)
    return 0.5 * body_error_multiplier * error_bodies + 0.5 * error_joints


def comic_reward(
    walker: dict,
    reference: dict,
    termination_error: torch.Tensor,
    termination_error_threshold: float = 0.3,
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """The CoMic tracking reward (Hasenclever et al. 2020), as dm_control's ``comic_reward_fn``.

    Args:
        walker: the walker's features (keys in the module docstring), each with batch dim ``N``.
        reference: the reference features at the same time step, same keys and shapes.
        termination_error: ``[N]`` output of :func:`tracking_error`.
        termination_error_threshold: the termination threshold (the termination term is
            ``1 - error / threshold``).

    Returns:
        ``(reward [N], terms)`` where ``terms`` maps each name of :data:`COMIC_TERMS` to its weighted
        ``[N]`` contribution (dm_control's reward channels); ``reward == sum(terms.values())``.

    Example:
        >>> import torch
        >>> f = {"center_of_mass": torch.zeros(2, 3), "joints_velocity": torch.zeros(2, 56),
        ...      "appendages": torch.zeros(2, 15), "body_quaternions": torch.tensor([1.0, 0, 0, 0]).repeat(2, 31, 1)}
        >>> reward, terms = comic_reward(f, f, termination_error=torch.zeros(2))
        >>> reward  # perfect tracking: 0.5 * 1 + 0.5 * (0.1 + 1.0 + 0.15 + 0.65)
        tensor([1.4500, 1.4500])
    """
    com = _sum_sq(walker["center_of_mass"], reference["center_of_mass"])
    joints_velocity = _sum_sq(walker["joints_velocity"], reference["joints_velocity"])
    appendages = _sum_sq(walker["appendages"], reference["appendages"])
    n = com.shape[0]
    quat_dist = bounded_quat_dist(walker["body_quaternions"].reshape(n, -1, 4),
                                  reference["body_quaternions"].reshape(n, -1, 4))
    body_quaternions = quat_dist.square().sum(1)
    terms = {
        "appendages": 0.5 * 0.15 * torch.exp(-40.0 * appendages),
        "body_quaternions": 0.5 * 0.65 * torch.exp(-2.0 * body_quaternions),
        "center_of_mass": 0.5 * 0.1 * torch.exp(-10.0 * com),
        "joints_velocity": 0.5 * 1.0 * torch.exp(-0.1 * joints_velocity),
        "termination": 0.5 * (1.0 - termination_error / termination_error_threshold),
    }
    reward = terms["termination"] + (
        terms["center_of_mass"] + terms["joints_velocity"] + terms["appendages"] + terms["body_quaternions"]
    )
    return reward, terms
