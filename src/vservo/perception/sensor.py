"""``RenderedSensor``: the ``vservo.sensing.Sensor`` of ``perception.mode = "rendered"`` (docs/perception.md).

Each frame: render the true camera's image (true intrinsics, true lens, blur, noise), detect the
target's points in it, undistort them with the controller's own calibration
(``problem.controller_camera``: its intrinsics and ``[camera] distortion``) and hand over the
result with NaN rows for points not found. The truth rides along for the metrics: the exact pinhole
projections, the true depths, and per frame the detection error.
"""

from __future__ import annotations

import contextlib
import threading
import time
from collections.abc import Iterator

import cv2
import numpy as np
import pinocchio as pin

from ..problem import Problem
from ..sensing import Measurement
from .detectors import Detector
from .lens import lens_for
from .noise import NoiseBank
from .rendering import BACKGROUND_LEVEL, Renderer

_SEQUENTIAL_LOCK = threading.Lock()
_sequential = {"depth": 0, "threads": 0}  # sensors measuring now, and OpenCV's thread count before the first


@contextlib.contextmanager
def opencv_sequential() -> Iterator[None]:
    """OpenCV without its thread pool meanwhile (``cv2.setNumThreads(0)``), as it was after.

    A frame's regions are small: splitting them over threads gains nothing (a 250×250 blur takes
    the same 36 µs either way), while the pool's idle workers spin on ``sched_yield`` between
    calls (about 130 calls a frame, 0.15–0.2 ms of system time a frame in a closed loop on 2 cores).
    Sensors measuring at once in several threads share it: the first saves the count, the last
    restores it.
    """
    with _SEQUENTIAL_LOCK:
        if _sequential["depth"] == 0:
            _sequential["threads"] = cv2.getNumThreads()
            cv2.setNumThreads(0)
        _sequential["depth"] += 1
    try:
        yield
    finally:
        with _SEQUENTIAL_LOCK:
            _sequential["depth"] -= 1
            if _sequential["depth"] == 0:
                cv2.setNumThreads(_sequential["threads"])


class RenderedSensor:
    """Renders, detects and undistorts; implements ``vservo.sensing.Sensor`` (``reset``, ``measure``).

    ``seed`` seeds the sensor noise (default ``sim.seed``). With ``noise_bank`` (the default) each
    run draws one bank of Gaussian noise, at its first ``measure`` after ``reset``, and each frame
    takes a window of it at a random offset (``noise.NoiseBank``: exactly Gaussian per pixel, frames
    not independent); without, every frame's noise is drawn fresh (independent frames, about 0.7 ms
    more per 640×480 frame). Either way a run's images depend only on the seed. ``measure_image``
    takes an image rendered elsewhere (the MuJoCo twin's; ``renderer.apply_camera`` adds this
    problem's lens, blur and noise to an ideal pinhole image first). After a run,
    ``detection_error_px()`` and ``frames_missing`` give the metrics of docs/metrics.md and ``errors`` the
    per-frame distances.
    """

    def __init__(self, problem: Problem, seed: int | None = None, noise_bank: bool = True) -> None:
        self.problem = problem
        self.renderer = Renderer(problem)
        self.detector = Detector.from_problem(problem)
        self.calibration = problem.controller_camera
        self.lens = lens_for(self.calibration)
        self.camera = problem.camera
        self.seed = problem.sim.seed if seed is None else int(seed)
        self.noise_bank = bool(noise_bank)
        self.noise: NoiseBank | None = None
        self.reset()

    def reset(self) -> None:
        """Start a new run: fresh noise stream, detector history and statistics."""
        self.rng = np.random.default_rng(self.seed)
        self.noise = None  # the run's bank, drawn from the run's generator at its first rendered frame
        self.detector.reset()
        self.frames = 0
        self.frames_missing = 0
        # per frame (n, 2): the pixels handed over, the true projections and what was detected (the
        # errors are computed from them when asked for, not in the loop)
        self._pixels: list[np.ndarray] = []
        self._true: list[np.ndarray] = []
        self._detected: list[np.ndarray] = []
        self.times_us: list[float] = []  # per frame: render (measure only) + detect + undistort
        self.render_us: list[float] = []
        self.detect_us: list[float] = []  # detect + undistort
        self.last_image: np.ndarray | None = None
        self.last_detected: np.ndarray | None = None

    def measure(self, oMc: pin.SE3, twist: np.ndarray | None = None) -> Measurement:
        """Render the frame the true camera takes at ``oMc`` (moving with ``twist``) and measure it."""
        with opencv_sequential():
            t0 = time.perf_counter_ns()
            sigma = self.problem.perception.image_noise
            if self.noise is None and self.noise_bank and sigma > 0.0:
                self.noise = NoiseBank((self.renderer.height, self.renderer.width), sigma, self.rng,
                                       BACKGROUND_LEVEL)
            image = self.renderer.render(oMc, twist, self.rng, self.noise)
            self.render_us.append((time.perf_counter_ns() - t0) / 1e3)
            return self._measure(image, oMc, t0)

    def measure_image(self, image: np.ndarray, oMc: pin.SE3) -> Measurement:
        """Measure an image taken at ``oMc`` (for the truth and the metrics); ``time_us`` is detection only."""
        with opencv_sequential():
            return self._measure(image, oMc, time.perf_counter_ns())

    def _measure(self, image: np.ndarray, oMc: pin.SE3, t0: int) -> Measurement:
        t1 = time.perf_counter_ns()
        detected = self.detector.detect(image)
        pixels = self._undistort(detected)
        t2 = time.perf_counter_ns()
        self.detect_us.append((t2 - t1) / 1e3)
        time_us = (t2 - t0) / 1e3
        proj = self.camera.project(oMc, self.problem.target_points)
        true = self.camera.to_pixels(proj.xy)
        self.frames += 1
        found = np.all(np.isfinite(pixels), axis=1)
        if not found.all():
            self.frames_missing += 1
        self._pixels.append(pixels)
        self._true.append(true)
        self._detected.append(detected)
        self.times_us.append(time_us)
        self.last_image, self.last_detected = image, detected
        return Measurement(pixels=pixels, true_pixels=true, depth=proj.depth.copy(), time_us=time_us)

    def _undistort(self, detected: np.ndarray) -> np.ndarray:
        """Detected pixels (NaN rows kept) -> the calibration's ideal pixels. Detections lie in the image,
        where ``Lens.undistort_inside`` is within 1e-9 px of the converged undistortion."""
        found = np.all(np.isfinite(detected), axis=1)
        if found.all():
            return self.lens.undistort_inside(detected)
        pixels = np.full(detected.shape, np.nan)
        if found.any():
            pixels[found] = self.lens.undistort_inside(detected[found])
        return pixels

    @property
    def errors(self) -> list[np.ndarray]:
        """Per frame (n,): the distance of the pixels handed over to the true projections (NaN: not found)."""
        if not self._pixels:
            return []
        return list(np.linalg.norm(np.array(self._pixels) - np.array(self._true), axis=2))

    @property
    def image_errors(self) -> list[np.ndarray]:
        """Per frame (n,): the distance of the detected pixels to the true ones in the lens-distorted image."""
        if not self._detected:
            return []
        true = self.renderer.distort_pixels(np.concatenate(self._true)).reshape(len(self._true), -1, 2)
        return list(np.linalg.norm(np.array(self._detected) - true, axis=2))

    def detection_error_px(self) -> dict[str, float] | None:
        """{"median", "p99", "max"} distance of the features found to their true projections; None if none."""
        if not self.errors:
            return None
        e = np.concatenate(self.errors)
        e = e[np.isfinite(e)]
        if e.size == 0:
            return None
        return {"median": float(np.median(e)), "p99": float(np.percentile(e, 99)), "max": float(np.max(e))}
