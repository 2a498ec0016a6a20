"""``TwinSensor``: the ``vservo.sensing.Sensor`` that renders the twin's camera and detects the target in it.

Each period it renders the MuJoCo scene as the body left it (so the arm, or anything else in the
scene, can hide the target); the perception stream's ``RenderedSensor`` then applies the true lens
(``[perception] distortion``), defocus blur and sensor noise to that pinhole image, runs the
problem's detector (``vservo.perception.Detector.from_problem``) and undistorts what it found with
the controller's calibration (``problem.controller_camera``, ``[camera] distortion``). Motion blur
(``exposure_s > 0``) is not modelled and is refused. A feature not found is a NaN row.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import pinocchio as pin

from ..errors import ProblemError
from ..sensing import Measurement
from .scene import TwinRenderer


class TwinSensor:
    """Renders ``body``'s camera and detects the target: ``reset()``, ``measure(oMc, twist)``.

    The image path after MuJoCo's pinhole render is the perception stream's ``RenderedSensor``
    (``renderer.apply_camera``: true lens, blur, noise; ``measure_image``: detect, undistort, keep the
    statistics), so the twin and the rendered perception measure alike. ``detector`` replaces the
    problem's detector (anything with ``detect(image, predicted) -> (n, 2)``, NaN = not found).
    ``last_image`` keeps the last frame; ``frames_missing`` and ``detection_error_px()`` the metrics of docs/metrics.md.

    ``keep_frames = True`` is the hook reports record camera frames through: every image this sensor
    measures is then kept in ``frames`` (one per ``measure`` since ``reset``, so ``frames[k]`` is
    step k of a ``vservo.simulate`` run); ``first_middle_last()`` picks three of them.
    """

    def __init__(self, body: Any, detector: Any = None) -> None:
        from ..perception import RenderedSensor

        problem = body.problem
        if problem.perception.exposure_s > 0:
            raise ProblemError(problem.source, "perception.exposure_s", "the MuJoCo twin renders the camera at "
                                                                        "one instant (no motion blur); expected 0")
        self.body = body
        self.problem = problem
        self.perception = RenderedSensor(problem)
        if detector is not None:
            self.perception.detector = detector
        self.renderer = TwinRenderer(body.model, problem)
        self.keep_frames = False
        self.frames: list[np.ndarray] = []

    @property
    def detector(self) -> Any:
        return self.perception.detector

    @property
    def last_image(self) -> np.ndarray | None:
        return self.perception.last_image

    @property
    def frames_missing(self) -> int:
        """Frames so far in which at least one feature was not found."""
        return int(self.perception.frames_missing)

    def detection_error_px(self) -> dict[str, float] | None:
        """{"median", "p99", "max"} distance of the features found to their true projections (None if none)."""
        return self.perception.detection_error_px()

    def reset(self) -> None:
        """A new run: the detector forgets its history, the noise stream restarts (``sim.seed``)."""
        self.perception.reset()
        self.frames = []

    def image(self) -> np.ndarray:
        """The camera's current frame: grey uint8 (height, width), through the true lens, blur and noise."""
        return self.perception.renderer.apply_camera(self.renderer.render(self.body.data), self.perception.rng)

    def measure(self, oMc: pin.SE3, twist: np.ndarray | None = None) -> Measurement:
        """Render, detect, undistort; ``oMc`` (the true pose) gives the true pixels and depths."""
        t0 = time.perf_counter_ns()
        image = self.image()
        m = self.perception.measure_image(image, oMc)
        m.time_us = (time.perf_counter_ns() - t0) / 1e3  # render + detect
        if self.keep_frames:
            self.frames.append(image.copy())  # the renderer may reuse its buffer
        return m

    def first_middle_last(self) -> dict[int, np.ndarray]:
        """The kept frames of the first, middle and last measured step, by step index (empty if none kept)."""
        n = len(self.frames)
        return {k: self.frames[k] for k in sorted({0, n // 2, n - 1})} if n else {}

    def close(self) -> None:
        """Free the renderer's OpenGL context."""
        self.renderer.close()
