"""What rendered perception costs: per frame (render, detect + undistort) and per closed-loop step.

``time_perception`` times one sensor; ``time_sensors`` times several on the same frames, interleaved
frame by frame (so a comparison sees the same machine load); ``closed_loop_cost`` times whole
simulated runs of one controller with ideal and rendered perception, alternating, and gives the
ratio of their wall time per step.
"""

from __future__ import annotations

import gc
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import pinocchio as pin

from .perception.sensor import RenderedSensor
from .problem import Problem, load_problem
from .resources import bundled_problem

DEFAULT_PROBLEM = bundled_problem("perception/rotz-90-rendered.toml")


class TimedSensor(Protocol):
    """What ``time_sensors`` needs of a sensor: ``RenderedSensor``'s measure, reset and timings."""

    render_us: list[float]
    detect_us: list[float]
    frames_missing: int

    def reset(self) -> None: ...

    def measure(self, oMc: pin.SE3, twist: np.ndarray | None = None) -> Any: ...

    def detection_error_px(self) -> dict[str, float] | None: ...


def _summary(a: list[float]) -> dict[str, float]:
    x = np.asarray(a, dtype=float)
    return {"median_us": float(np.median(x)), "p99_us": float(np.percentile(x, 99)), "min_us": float(np.min(x)),
            "p10_us": float(np.percentile(x, 10))}


def _poses(problem: Problem, frames: int, rate_rad_s: float) -> tuple[np.ndarray, list[pin.SE3]]:
    twist = np.array([0.02, -0.01, 0.0, 0.0, 0.0, rate_rad_s])
    dt = problem.sim.dt
    return twist, [problem.start_pose * pin.exp6(pin.Motion(twist * dt * k)) for k in range(frames + 5)]


def time_sensors(problem: Problem, sensors: Mapping[str, TimedSensor], frames: int = 300,
                 rate_rad_s: float = 0.5) -> dict[str, dict[str, Any]]:
    """One row per sensor (as ``time_perception``'s), all measuring the same frames, interleaved.

    Frame by frame every sensor measures the same pose, in an order that alternates between frames,
    so that the machine's load falls on all of them alike. Each sensor starts a fresh run (``reset``)
    after 5 warm-up frames.
    """
    twist, poses = _poses(problem, frames, rate_rad_s)
    names = list(sensors)
    for s in sensors.values():
        for oMc in poses[:5]:  # warm up: textures, lens maps
            s.measure(oMc, twist)
        s.reset()
    gc.collect()
    gc.disable()
    try:
        for k, oMc in enumerate(poses[5:]):
            for name in names if k % 2 == 0 else names[::-1]:
                sensors[name].measure(oMc, twist)
    finally:
        gc.enable()
    rows = {}
    for name, s in sensors.items():
        total = [r + d for r, d in zip(s.render_us, s.detect_us, strict=True)]
        rows[name] = {"problem": problem.name, "detector": problem.perception.detector,
                      "image": f"{problem.camera.width}x{problem.camera.height}", "frames": frames,
                      "render": _summary(s.render_us), "detect": _summary(s.detect_us), "total": _summary(total),
                      "frames_missing": s.frames_missing, "detection_error_px": s.detection_error_px()}
    return rows


def time_perception(problem: Problem, frames: int = 300, rate_rad_s: float = 0.5) -> dict[str, Any]:
    """Median and p99 (us) of render, detect and their sum over ``frames`` frames of a moving camera.

    The camera turns about its optical axis at ``rate_rad_s`` and drifts sideways from the problem's
    start pose, one frame per ``sim.dt``; the sensor's own detector tracks the target frame to frame.
    """
    return time_sensors(problem, {"sensor": RenderedSensor(problem)}, frames, rate_rad_s)["sensor"]


DETECTOR_PATTERNS = {"aruco": "aruco", "corners": "aruco", "dots": "dots"}  # each detector's pattern


def detector_overrides(detector: str) -> dict[str, Any]:
    """The overrides that render a problem for ``detector`` (aruco and corners on the marker, dots on dots)."""
    if detector not in DETECTOR_PATTERNS:
        raise ValueError(f"detector: expected one of {', '.join(DETECTOR_PATTERNS)}, got {detector!r}")
    return {"perception.mode": "rendered", "perception.detector": detector,
            "perception.pattern": DETECTOR_PATTERNS[detector]}


def detector_problems(path: str | Path = DEFAULT_PROBLEM) -> list[Problem]:
    """The problem file rendered with each detector: aruco and corners on the marker, dots on a dot pattern."""
    return [load_problem(path, detector_overrides(detector)) for detector in DETECTOR_PATTERNS]


def perception_rows(path: str | Path = DEFAULT_PROBLEM, frames: int = 300) -> list[dict[str, Any]]:
    """One timing row per detector (aruco, corners on the marker; dots on a dot pattern) for a problem file."""
    return [time_perception(problem, frames) for problem in detector_problems(path)]


def closed_loop_cost(path: str | Path = DEFAULT_PROBLEM, controller: str = "qp", repeat: int = 2,
                     sensors: Mapping[str, Callable[[Problem], Any] | None] | None = None,
                     overrides: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """Wall time per step of whole ``vservo.simulate`` runs of ``controller`` with ideal and rendered perception.

    ``sensors`` names the rendered runs' sensors by what builds them from the problem (None: the
    problem's own, ``RenderedSensor``; default ``{"rendered": None}``). The problem runs once with
    ``perception.mode = "ideal"`` to warm up; then, ``repeat`` times, once ideal and once with each
    sensor, in an order that alternates between repetitions, so that the machine's load falls on all
    of them alike. Returns per kind the median ms per step, and per sensor the median over the
    repetitions of its time per step over the ideal run's of the same repetition (``ratio``), with
    each run's status and step count. ``overrides`` apply to the problem file first (e.g.
    ``detector_overrides("dots")``).
    """
    from .controllers import make_controller
    from .simulate import simulate

    makers = dict(sensors) if sensors is not None else {"rendered": None}
    rendered = load_problem(path, {**dict(overrides or {}), "perception.mode": "rendered"})
    ideal = rendered.with_overrides({"perception.mode": "ideal"})
    simulate(ideal, make_controller(controller))
    kinds = ["ideal", *makers]
    runs: dict[str, list[dict[str, Any]]] = {kind: [] for kind in kinds}
    for k in range(max(1, repeat)):
        for kind in kinds if k % 2 == 0 else kinds[::-1]:
            make = makers.get(kind)
            problem = ideal if kind == "ideal" else rendered
            sensor = make(problem) if make is not None else None
            t0 = time.perf_counter()
            traj = simulate(problem, make_controller(controller), sensor=sensor)
            wall = time.perf_counter() - t0
            steps = max(1, len(traj.step_time_us))
            runs[kind].append({"status": traj.metrics.status, "steps": steps, "ms_per_step": 1e3 * wall / steps})
    per_step = {kind: float(np.median([r["ms_per_step"] for r in rs])) for kind, rs in runs.items()}
    ratio = {kind: float(np.median([r["ms_per_step"] / i["ms_per_step"] for r, i in zip(runs[kind], runs["ideal"],
                                                                                        strict=True)]))
             for kind in makers}
    return {"problem": rendered.name, "controller": controller, "detector": rendered.perception.detector,
            "repeat": repeat, "ms_per_step": per_step,
            "ratio": ratio, "runs": runs}
