"""dm_control's mocap tracking reward (``comic``) and termination error, vectorised over a batch.

These are batched numpy transcriptions of ``dm_control.locomotion.tasks.reference_pose.rewards``
(``comic_reward_fn`` = 0.5 * ``termination_reward_fn`` + 0.5 * ``multi_term_pose_reward_fn``) and of
``ReferencePosesTask._compute_termination_error`` in ``tracking.py``. Every function takes arrays with a
leading batch dimension ``N`` and returns ``[N]`` arrays; ``tests/envs/test_comic_reward.py`` checks them
against dm_control's own functions on the same walker and reference features.

Feature names and shapes follow dm_control's ``utils.get_features`` (``J`` joints, ``B`` tracking bodies):

* ``center_of_mass`` [N, 3]: world-frame centre of mass of the walker;
* ``joints_velocity`` [N, J]: joint velocities (mocap order);
* ``appendages`` [N, 15] (or [N, 5, 3]): end effectors and head relative to the root, in the root frame;
* ``body_quaternions`` [N, B, 4]: world-frame body orientations (w, x, y, z);
* for the termination error: ``joints`` [N, J] and ``body_positions`` [N, B, 3] (world frame).
"""
from __future__ import annotations

import numpy as np

__all__ = ["bounded_quat_dist", "tracking_error", "comic_reward", "COMIC_TERMS"]

COMIC_TERMS = ("appendages", "body_quaternions", "center_of_mass", "joints_velocity", "termination")


def bounded_quat_dist(source: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Half the rotation angle between two orientations, in [0, pi/2], over the last axis: ``[..., 4] -> [...]``.

    Same as dm_control's ``rewards.bounded_quat_dist`` (without its trailing singleton axis, and without
    normalising the inputs in place).

    Example:
        >>> import numpy as np
        >>> q = np.array([[1.0, 0, 0, 0]])
        >>> r = np.array([[np.cos(0.25), np.sin(0.25), 0, 0]])  # 0.5 rad about x
        >>> np.round(bounded_quat_dist(q, r), 6)
        array([0.25])
    """
    source = source / np.linalg.norm(source, axis=-1, keepdims=True)
    target = target / np.linalg.norm(target, axis=-1, keepdims=True)
    dist = 2.0 * np.einsum("...i,...i->...", source, target) ** 2 - 1.0
    return 0.5 * np.arccos(np.minimum(1.0, dist))


def _sum_sq(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    diff = (a - b).reshape(a.shape[0], -1)
    return np.einsum("ni,ni->n", diff, diff)


def tracking_error(
    joints: np.ndarray,
    ref_joints: np.ndarray,
    body_positions: np.ndarray,
    ref_body_positions: np.ndarray,
    body_error_multiplier: float = 1.0,
) -> np.ndarray:
    """dm_control's termination error: ``0.5 * m * mean|d body_pos| + 0.5 * mean|d joints|``, ``[N]``.

    The means run over every joint and over every coordinate of every tracking body (metres and
    radians mixed, as dm_control does). Episodes terminate where this exceeds the threshold (0.3).

    Example:
        >>> import numpy as np
        >>> j, b = np.zeros((1, 56)), np.zeros((1, 31, 3))
        >>> round(float(tracking_error(j, j + 0.2, b, b + 0.1)[0]), 6)
        0.15
    """
    n = joints.shape[0]
    error_joints = np.abs(joints - ref_joints).reshape(n, -1).mean(axis=1)
    error_bodies = np.abs(body_positions - ref_body_positions).reshape(n, -1).mean(axis=1)
    return 0.5 * body_error_multiplier * error_bodies + 0.5 * error_joints


def comic_reward(
    walker: dict,
    reference: dict,
    termination_error: np.ndarray,
    termination_error_threshold: float = 0.3,
) -> tuple[np.ndarray, dict[str, np.ndarray]]:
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
        >>> import numpy as np
        >>> f = {"center_of_mass": np.zeros((2, 3)), "joints_velocity": np.zeros((2, 56)),
        ...      "appendages": np.zeros((2, 15)), "body_quaternions": np.tile([1.0, 0, 0, 0], (2, 31, 1))}
        >>> reward, terms = comic_reward(f, f, termination_error=np.zeros(2))
        >>> reward  # perfect tracking: 0.5 * 1 + 0.5 * (0.1 + 1.0 + 0.15 + 0.65)
        array([1.45, 1.45])
    """
    com = _sum_sq(walker["center_of_mass"], reference["center_of_mass"])
    joints_velocity = _sum_sq(walker["joints_velocity"], reference["joints_velocity"])
    appendages = _sum_sq(walker["appendages"], reference["appendages"])
    n = len(com)
    quat_dist = bounded_quat_dist(
        np.reshape(walker["body_quaternions"], (n, -1, 4)), np.reshape(reference["body_quaternions"], (n, -1, 4))
    )
    body_quaternions = np.einsum("ni,ni->n", quat_dist, quat_dist)
    terms = {
        "appendages": 0.5 * 0.15 * np.exp(-40.0 * appendages),
        "body_quaternions": 0.5 * 0.65 * np.exp(-2.0 * body_quaternions),
        "center_of_mass": 0.5 * 0.1 * np.exp(-10.0 * com),
        "joints_velocity": 0.5 * 1.0 * np.exp(-0.1 * joints_velocity),
        "termination": 0.5 * (1.0 - np.asarray(termination_error) / termination_error_threshold),
    }
    reward = terms["termination"] + (
        terms["center_of_mass"] + terms["joints_velocity"] + terms["appendages"] + terms["body_quaternions"]
    )
    return reward, terms
