"""The imitation task's terms: observation / reference / privileged term sizes and mirror kinds, the
reward weights, and the clips as one reference table (:class:`~torchrl_mmppo.envs.mimic_task.MimicTask`
reads them; the module docstring there describes every key).
"""
from __future__ import annotations

import dataclasses

import torch

__all__ = [
    "RewardWeights", "OBSERVATION_TERMS", "REFERENCE_TERMS", "EXTRA_PRIVILEGED_TERMS",
    "OBSERVATION_KINDS", "REFERENCE_KINDS", "BASE_TERMS", "DIAGNOSTICS", "CONTROL_TIMESTEP",
]

CONTROL_TIMESTEP = 0.03
# term -> size, for one time step
OBSERVATION_TERMS = {
    "joint_pos": 56,
    "joint_vel": 56,
    "root_height": 1,
    "gravity": 3,
    "root_lin_vel": 3,
    "root_ang_vel": 3,
    "end_effectors": 12,
    "prev_action": 56,
}
# observation terms replaced by the reference's values in fixed-base mode (state substitution)
BASE_TERMS = ("root_height", "gravity", "root_lin_vel", "root_ang_vel")
REFERENCE_TERMS = {"joints": 56, "root_pos": 3, "root_quat": 4, "appendages": 15}
EXTRA_PRIVILEGED_TERMS = {"actuator_activation": 56, "body_heights": 31, "tracking_error": 1, "clip_phase": 1}
# term -> kind of torchrl_mmppo.envs.cmu_mirror.TERM_KINDS (how the term changes under a left/right mirror)
OBSERVATION_KINDS = {
    "joint_pos": "joints",
    "joint_vel": "joint_vel",
    "root_height": "scalar",
    "gravity": "vector3",
    "root_lin_vel": "vector3",
    "root_ang_vel": "angular3",
    "end_effectors": "end_effectors",
    "prev_action": "action",
}
REFERENCE_KINDS = {"joints": "joints", "root_pos": "vector3", "root_quat": "quaternion_relative",
                   "appendages": "appendages"}
DIAGNOSTICS = ("tracking_error", "joint_error", "mpjpe", "mpjpe_local")
_REFERENCE_FIELDS = (
    "position", "quaternion", "joints", "joints_velocity", "velocity", "angular_velocity",
    "center_of_mass", "appendages", "body_positions", "body_quaternions",
)


@dataclasses.dataclass
class RewardWeights:
    """Weights of the reward terms (the reward is their weighted sum).

    Attributes:
        comic: dm_control's CoMic tracking reward (in [0, 1.45] before termination).
        alive: constant bonus per step.
        energy: penalty on ``mean(actuator_force ** 2)`` (N^2; dm_control's ``actuator_force`` uses 0.015).
        action_rate: penalty on ``mean((a_t - a_{t-1}) ** 2)``.

    Example:
        >>> RewardWeights(alive=0.1).alive
        0.1
    """

    comic: float = 1.0
    alive: float = 0.0
    energy: float = 0.0
    action_rate: float = 0.0



_FUTURE_FIELDS = ("position", "quaternion", "joints", "appendages")  # read for frames t+1 .. t+K


def _columns(widths: dict) -> dict:
    """name -> column slice of fields of these widths laid side by side."""
    out, start = {}, 0
    for name, width in widths.items():
        out[name] = slice(start, start + int(width))
        start += int(width)
    return out


class _ReferenceTable:
    """The library's clips as concatenated tensors (frame-major) of the task's dtype and device, for gathers."""

    def __init__(self, library, dtype: torch.dtype, device: torch.device):
        if abs(float(library.dt) - CONTROL_TIMESTEP) > 1e-6:
            raise ValueError(
                f"clips must be sampled every {CONTROL_TIMESTEP} s (the control timestep), got dt {library.dt}"
            )
        self.clip_ids = tuple(library.clip_ids)
        self.length = library.lengths.to(device=device, dtype=torch.long)
        self.start = library.starts.to(device=device, dtype=torch.long)
        # one row per frame holding every field, so that a lookup is one gather; fields are column views
        self.table = torch.cat([library.fields[name] for name in _REFERENCE_FIELDS], 1).to(device=device, dtype=dtype)
        self.columns = _columns({name: library.fields[name].shape[1] for name in _REFERENCE_FIELDS})
        self.fields = {name: self.table[:, cols] for name, cols in self.columns.items()}
        self.future_table = torch.cat([self.fields[name] for name in _FUTURE_FIELDS], 1)
        self.future_columns = _columns({name: self.fields[name].shape[1] for name in _FUTURE_FIELDS})
