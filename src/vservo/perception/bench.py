"""What rendered perception costs per frame: render, detect (+ undistort), at the problem's image size."""

from __future__ import annotations

import gc
from pathlib import Path
from typing import Any

import numpy as np
import pinocchio as pin

from ..problem import Problem, load_problem
from .sensor import RenderedSensor

DEFAULT_PROBLEM = Path(__file__).resolve().parents[3] / "problems" / "perception" / "rotz-90-rendered.toml"


def _summary(a: list[float]) -> dict[str, float]:
    x = np.asarray(a, dtype=float)
    return {"median_us": float(np.median(x)), "p99_us": float(np.percentile(x, 99)), "min_us": float(np.min(x)),
            "p10_us": float(np.percentile(x, 10))}


def time_perception(problem: Problem, frames: int = 300, rate_rad_s: float = 0.5) -> dict[str, Any]:
    """Median and p99 (us) of render, detect and their sum over ``frames`` frames of a moving camera.

    The camera turns about its optical axis at ``rate_rad_s`` and drifts sideways from the problem's
    start pose, one frame per ``sim.dt``; the sensor's own detector tracks the target frame to frame.
    """
    sensor = RenderedSensor(problem)
    dt = problem.sim.dt
    twist = np.array([0.02, -0.01, 0.0, 0.0, 0.0, rate_rad_s])
    poses = [problem.start_pose * pin.exp6(pin.Motion(twist * dt * k)) for k in range(frames + 5)]
    for oMc in poses[:5]:  # warm up: textures, lens maps
        sensor.measure(oMc, twist)
    sensor.reset()
    gc.collect()
    gc.disable()
    try:
        for oMc in poses[5:]:
            sensor.measure(oMc, twist)
    finally:
        gc.enable()
    total = [r + d for r, d in zip(sensor.render_us, sensor.detect_us, strict=True)]
    return {"problem": problem.name, "detector": problem.perception.detector,
            "image": f"{problem.camera.width}x{problem.camera.height}", "frames": frames,
            "render": _summary(sensor.render_us), "detect": _summary(sensor.detect_us), "total": _summary(total),
            "frames_missing": sensor.frames_missing, "detection_error_px": sensor.detection_error_px()}


def perception_rows(path: str | Path = DEFAULT_PROBLEM, frames: int = 300) -> list[dict[str, Any]]:
    """One timing row per detector (aruco, corners on the marker; dots on a dot pattern) for a problem file."""
    rows = []
    for detector, pattern in (("aruco", "aruco"), ("corners", "aruco"), ("dots", "dots")):
        problem = load_problem(path, {"perception.mode": "rendered", "perception.detector": detector,
                                      "perception.pattern": pattern})
        rows.append(time_perception(problem, frames))
    return rows
