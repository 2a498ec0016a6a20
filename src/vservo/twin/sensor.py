"""``TwinSensor``: the ``vservo.sensing.Sensor`` that renders the twin's camera and detects the target in it.

Each period it renders the MuJoCo scene as the body left it (so the arm, or anything else in the
scene, can hide the target), applies the true lens (``[perception] distortion``) to the pinhole
render, then defocus blur and sensor noise (``blur_px``, ``image_noise``; motion blur,
``exposure_s > 0``, is not modelled and is refused), runs the perception stream's detector
(``vservo.perception.Detector.from_problem``) and undistorts what it found with the controller's
calibration (``problem.controller_camera``, ``[camera] distortion``). A feature the detector did not
find is a NaN row.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import pinocchio as pin

from ..errors import ProblemError
from ..sensing import Measurement
from .scene import TwinRenderer


def default_detector(problem: Any) -> Any:
    """The perception stream's detector for this problem (§3c)."""
    from ..perception import Detector

    return Detector.from_problem(problem)


class _Lens:
    """Remaps a pinhole image to what a lens with OpenCV distortion (k1 k2 p1 p2 k3) records."""

    def __init__(self, K: np.ndarray, dist: np.ndarray, width: int, height: int) -> None:
        import cv2

        u, v = np.meshgrid(np.arange(width, dtype=np.float32), np.arange(height, dtype=np.float32))
        distorted = np.stack([u.ravel(), v.ravel()], axis=1).reshape(-1, 1, 2)
        # where each recorded (distorted) pixel's ray lands in the pinhole image
        ideal = cv2.undistortPoints(distorted, K, dist, R=None, P=K,
                                    criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 40, 1e-6))
        ideal = ideal.reshape(height, width, 2)
        self.map_x, self.map_y = ideal[..., 0].astype(np.float32), ideal[..., 1].astype(np.float32)

    def apply(self, image: np.ndarray) -> np.ndarray:
        import cv2

        return cv2.remap(image, self.map_x, self.map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


class TwinSensor:
    """Renders ``body``'s camera and detects the target: ``reset()``, ``measure(oMc, twist)``.

    ``detector``: anything with ``detect(image, predicted) -> (n, 2)`` pixels (NaN = not found);
    default the perception stream's detector for the problem. ``last_image`` keeps the last frame.
    """

    def __init__(self, body: Any, detector: Any = None) -> None:
        problem = body.problem
        if problem.perception.exposure_s > 0:
            raise ProblemError(problem.source, "perception.exposure_s", "the MuJoCo twin renders the camera at "
                                                                        "one instant (no motion blur); expected 0")
        self.body = body
        self.problem = problem
        self.detector = default_detector(problem) if detector is None else detector
        self.renderer = TwinRenderer(body.model, problem)
        cam = problem.camera
        true_dist = np.asarray(problem.perception.distortion, dtype=float)
        self._lens = _Lens(cam.K, true_dist, cam.width, cam.height) if np.any(true_dist != 0) else None
        ctrl = problem.controller_camera
        self._ctrl_K = ctrl.K
        self._ctrl_dist = np.asarray(ctrl.distortion, dtype=float)
        self.last_image: np.ndarray | None = None
        self._previous: np.ndarray | None = None
        self._rng = np.random.default_rng(problem.sim.seed)

    def reset(self) -> None:
        """Forget the tracked features (a tracking detector starts from the first frame again)."""
        self._previous = None
        self.last_image = None
        self._rng = np.random.default_rng(self.problem.sim.seed)
        if hasattr(self.detector, "reset"):
            self.detector.reset()

    def image(self) -> np.ndarray:
        """The camera's current frame: grey uint8 (height, width), through the true lens."""
        img = self.renderer.render(self.body.data)
        if self._lens is not None:
            img = self._lens.apply(img)
        p = self.problem.perception
        if p.blur_px > 0 or p.image_noise > 0:
            import cv2

            f = img.astype(np.float32)
            if p.blur_px > 0:
                f = cv2.GaussianBlur(f, (0, 0), p.blur_px)
            if p.image_noise > 0:
                f += self._rng.normal(0.0, p.image_noise, f.shape).astype(np.float32)
            img = np.clip(f + 0.5, 0, 255).astype(np.uint8)
        return img

    def measure(self, oMc: pin.SE3, twist: np.ndarray) -> Measurement:
        """Render, detect, undistort; ``oMc`` (the true pose) gives the true pixels and depths."""
        t0 = time.perf_counter_ns()
        img = self.image()
        found = np.asarray(self.detector.detect(img, self._previous), dtype=float).reshape(-1, 2)
        self._previous = found.copy()
        pixels = self._undistort(found)
        elapsed = (time.perf_counter_ns() - t0) / 1e3
        self.last_image = img
        cam = self.problem.camera
        proj = cam.project(oMc, self.problem.target_points)
        return Measurement(pixels=pixels, true_pixels=cam.to_pixels(proj.xy), depth=proj.depth, time_us=elapsed)

    def _undistort(self, uv: np.ndarray) -> np.ndarray:
        if not np.any(self._ctrl_dist != 0):
            return uv
        import cv2

        out = np.full_like(uv, np.nan)
        ok = np.all(np.isfinite(uv), axis=1)
        if ok.any():
            pts = cv2.undistortPoints(uv[ok].reshape(-1, 1, 2), self._ctrl_K, self._ctrl_dist, P=self._ctrl_K)
            out[ok] = pts.reshape(-1, 2)
        return out

    def close(self) -> None:
        """Free the renderer's OpenGL context."""
        self.renderer.close()
