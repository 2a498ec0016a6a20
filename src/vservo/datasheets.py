"""Published actuator limits of the arms vservo knows, per joint name, each with its source.

The URDF gives position and velocity limits; acceleration and jerk limits are not in it, so the
defaults of ``[robot] acceleration_max`` and ``jerk_max`` come from the makers' published figures.
Where a maker publishes none, the limit stays unbounded (inf) and the entry says so.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class DataSheet:
    """Per-joint limits of one arm (rad/s, rad/s^2, rad/s^3; None: not published)."""

    joints: tuple[str, ...]
    velocity: tuple[float, ...] | None
    acceleration: tuple[float, ...] | None
    jerk: tuple[float, ...] | None
    source: str
    #: hand speed limits (m/s, rad/s), None: not published
    cartesian: tuple[float, float] | None = None
    #: the rate the robot takes commands at (Hz), None: not published (the control rate is used)
    rate_hz: float | None = None


DATASHEETS: dict[str, DataSheet] = {
    "panda": DataSheet(
        joints=tuple(f"panda_joint{i}" for i in range(1, 8)),
        velocity=(2.175, 2.175, 2.175, 2.175, 2.61, 2.61, 2.61),
        acceleration=(15.0, 7.5, 10.0, 12.5, 15.0, 20.0, 20.0),
        jerk=(7500.0, 3750.0, 5000.0, 6250.0, 7500.0, 10000.0, 10000.0),
        source="Franka Control Interface documentation, 'Robot and interface specifications', joint space limits",
        cartesian=(1.7, 2.5),  # the same page's Cartesian limits: translation m/s, rotation rad/s
        rate_hz=1000.0,  # libfranka's real-time loop
    ),
    "ur5": DataSheet(
        joints=("shoulder_pan_joint", "shoulder_lift_joint", "elbow_joint", "wrist_1_joint", "wrist_2_joint",
                "wrist_3_joint"),
        velocity=(math.pi,) * 6,
        acceleration=None,
        jerk=None,
        source="Universal Robots UR5 (CB3) technical specifications: 180 deg/s on every joint; no joint "
               "acceleration or jerk limit is published (URScript's 1.4 rad/s^2 is a default, not a limit)",
    ),
    "xarm7": DataSheet(
        joints=tuple(f"joint{i}" for i in range(1, 8)),
        velocity=(math.pi,) * 7,
        acceleration=(20.0,) * 7,
        jerk=None,
        source="UFACTORY xArm 7 specifications (maximum joint speed 180 deg/s) and the xArm Python SDK "
               "(set_joint_maxacc accepts up to 20 rad/s^2); no jerk limit is published",
    ),
}


def datasheet_for(joint_names: list[str]) -> DataSheet | None:
    """The data sheet whose joints are exactly these names (the arm's velocity components), if any."""
    for sheet in DATASHEETS.values():
        if tuple(joint_names) == sheet.joints:
            return sheet
    return None
