"""What the controller is given each period: a Sensor turns the true camera pose into measured pixels.

``IdealSensor`` projects the target exactly (plus the problem's pixel noise); the rendered sensor of
``vservo.perception`` draws the camera image and detects the features in it; the MuJoCo twin renders
its own scene. A feature that was not found is NaN in ``Measurement.pixels`` (docs/perception.md).

The **view angle** (:class:`TargetPlane`) is the angle between the target plane's normal, on the side the
camera sees at the goal, and the line of sight from the target's centroid to the camera's optical
centre: 0 deg head-on, 90 deg edge-on. A planar target at 90 deg or more is seen from behind (or edge-on)
and is not visible, to the ideal sensor as to the renderer.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol

import numpy as np
import pinocchio as pin  # type: ignore[import-untyped,unused-ignore]

if TYPE_CHECKING:
    from .problem import Problem


#: a target is planar when its points' smallest spread (singular value of the centred points) is below this
#: fraction of the largest. Problem files round coordinates (5 decimals, 10 µm: a 10 cm square turned in space
#: ends 1e-5 off its plane), so 1e-6 took such targets for solid ones, seen from behind without being lost;
#: 1e-3 is 0.1 mm on 10 cm, far below any relief a real target has.
PLANAR_TOL = 1e-3


@dataclass(frozen=True)
class TargetPlane:
    """The target's (best-fit) plane in the world: centroid, unit normal, and whether the points are coplanar.

    ``normal`` points to the side of the plane the camera is on at the goal (the target's visible side).
    """

    centroid: np.ndarray  # (3,) world frame, m
    normal: np.ndarray  # (3,) unit
    planar: bool

    @classmethod
    def of(cls, points: np.ndarray, toward: np.ndarray) -> TargetPlane:
        """The plane of ``points`` (n, 3) with its normal toward the point ``toward`` (the goal camera's centre)."""
        pts = np.asarray(points, dtype=float)
        centroid = pts.mean(axis=0)
        _, sv, vt = np.linalg.svd(pts - centroid)
        normal = vt[2] if vt.shape[0] > 2 else np.cross(vt[0], vt[1])
        if float(normal @ (np.asarray(toward, dtype=float) - centroid)) < 0:
            normal = -normal
        planar = bool(sv.size < 3 or sv[2] <= PLANAR_TOL * max(float(sv[0]), 1e-300))
        return cls(centroid=centroid, normal=normal / np.linalg.norm(normal), planar=planar)

    @classmethod
    def from_problem(cls, problem: Problem) -> TargetPlane:
        """The plane of ``problem.target_points``, its normal toward the goal camera."""
        return cls.of(problem.target_points, problem.goal_pose.translation)

    def cos_view_angle(self, position: np.ndarray) -> np.ndarray:
        """cos of the view angle from camera centre(s) ``position`` (3,) or (N, 3), world frame."""
        d = np.asarray(position, dtype=float) - self.centroid
        r = np.linalg.norm(d, axis=-1)
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.clip((d @ self.normal) / r, -1.0, 1.0)

    def view_angle_deg(self, position: np.ndarray) -> np.ndarray:
        """The view angle (deg) from camera centre(s) ``position`` (3,) or (N, 3) (module docstring)."""
        return np.degrees(np.arccos(self.cos_view_angle(position)))

    def visible_from(self, position: np.ndarray) -> bool:
        """False when the target is planar and seen at 90 deg or more (from behind, or edge-on)."""
        return not self.planar or bool(self.cos_view_angle(position) > 0.0)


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

    A planar target seen from behind (view angle >= 90 deg, :class:`TargetPlane`) gives every feature NaN.

    The noise generator is re-seeded by ``reset()``, and one draw of shape (n, 2) is made per measured
    frame, so a run's noise sequence depends only on the seed and the frame index.
    """

    def __init__(self, problem: Problem) -> None:
        self.camera = problem.camera
        self.points = problem.target_points
        self.noise_px = float(problem.sim.noise_px)
        self.seed = problem.sim.seed
        self.plane = TargetPlane.from_problem(problem)
        self.reset()

    def reset(self) -> None:
        self.rng = np.random.default_rng(self.seed)

    def measure(self, oMc: pin.SE3, twist: np.ndarray) -> Measurement:
        proj = self.camera.project(oMc, self.points)
        uv = self.camera.to_pixels(proj.xy)
        pixels = uv + self.rng.normal(0.0, self.noise_px, uv.shape) if self.noise_px > 0 else uv
        if not self.plane.visible_from(oMc.translation):
            pixels = np.full_like(uv, np.nan)  # the back of a planar target shows none of its features
        return Measurement(pixels=pixels, true_pixels=uv, depth=proj.depth, time_us=0.0)
