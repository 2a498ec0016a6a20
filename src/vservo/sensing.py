"""What the controller is given each period: a Sensor turns the true camera pose into measured pixels.

``IdealSensor`` projects the target exactly (plus the problem's pixel noise); the rendered sensor of
``vservo.perception`` draws the camera image and detects the features in it; the MuJoCo twin renders
its own scene. A feature that was not found is NaN in ``Measurement.pixels`` (DESIGN §3c).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np
import pinocchio as pin


@dataclass
class Measurement:
    """One frame: the measured pixels (n, 2; NaN rows = not found) and what the truth was."""

    pixels: np.ndarray  # (n, 2) what the controller is given (undistorted with its own calibration)
    true_pixels: np.ndarray  # (n, 2) exact projections (NaN behind the camera)
    depth: np.ndarray  # (n,) true depths, m (the 'current' depth policy reads them)
    time_us: float = 0.0  # perception's own compute time (render + detect), 0 for the ideal sensor


class Sensor(Protocol):
    """Measures the target from the true camera pose; ``twist`` is the camera's velocity over the exposure."""

    def reset(self) -> None: ...

    def measure(self, oMc: pin.SE3, twist: np.ndarray) -> Measurement: ...
