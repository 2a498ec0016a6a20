"""What the controller is given each period: a Sensor turns the true camera pose into measured pixels.

``IdealSensor`` projects the target exactly (plus the problem's pixel noise); the rendered sensor of
``vservo.perception`` draws the camera image and detects the features in it; the MuJoCo twin renders
its own scene. A feature that was not found is NaN in ``Measurement.pixels`` (docs/perception.md).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol

import numpy as np
import pinocchio as pin  # type: ignore[import-untyped,unused-ignore]

if TYPE_CHECKING:
    from .problem import Problem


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


class IdealSensor:
    """Exact projection of the target points plus Gaussian pixel noise of ``sim.noise_px`` (seed ``sim.seed``).

    The noise generator is re-seeded by ``reset()``, and one draw of shape (n, 2) is made per measured
    frame, so a run's noise sequence depends only on the seed and the frame index.
    """

    def __init__(self, problem: Problem) -> None:
        self.camera = problem.camera
        self.points = problem.target_points
        self.noise_px = float(problem.sim.noise_px)
        self.seed = problem.sim.seed
        self.reset()

    def reset(self) -> None:
        self.rng = np.random.default_rng(self.seed)

    def measure(self, oMc: pin.SE3, twist: np.ndarray) -> Measurement:
        proj = self.camera.project(oMc, self.points)
        uv = self.camera.to_pixels(proj.xy)
        pixels = uv + self.rng.normal(0.0, self.noise_px, uv.shape) if self.noise_px > 0 else uv
        return Measurement(pixels=pixels, true_pixels=uv, depth=proj.depth, time_us=0.0)
