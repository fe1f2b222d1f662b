"""The one record every motion reader produces: :class:`MotionClip`, and the fields it holds (:data:`FIELD_DIMS`)."""
from __future__ import annotations

import dataclasses

__all__ = ["FIELD_DIMS", "MotionClip", "CONTROL_DT"]

#: The env's control step (s): every clip of a library the env tracks has this ``dt``.
CONTROL_DT = 0.03

FIELD_DIMS = {
    "position": 3,
    "quaternion": 4,
    "joints": 56,
    "joints_velocity": 56,
    "velocity": 3,
    "angular_velocity": 3,
    "center_of_mass": 3,
    "end_effectors": 12,
    "appendages": 15,
    "body_positions": 93,
    "body_quaternions": 124,
}


@dataclasses.dataclass(frozen=True)
class MotionClip:
    """One clip as read from an EPMOCAP1 file: ``fields[name]`` is float32 ``[num_frames, FIELD_DIMS[name]]``."""

    name: str
    dt: float
    fields: dict
    walker_version: str | None = None

    @property
    def num_frames(self) -> int:
        return int(self.fields["position"].shape[0])
