"""The real-robot loop on the twin: image -> detect -> ``controller.step`` -> joint velocities -> the arm.

``run_twin(problem, controller)`` is what a program on a real arm does each period (the README's
loop): the twin's camera is rendered and the target detected in it, the controller gets the
measured pixels and the measured joint configuration, and its command passes the robot's actuator
(the plant's ``Actuator``: ideal, clip or fault; velocity scaling where it does not exist) and is
held for one period by the MuJoCo arm. A frame with too few features stops the robot (zero command)
for that period; ``sim.max_missing_frames`` such frames in a row end the run as ``feature_lost``.

It is the twin's own small driver (tests, benchmark, rendered frames for reports); ``vservo.simulate``
with the twin's body and sensor (``simulate(problem, c, body=b, sensor=b.sensor())``) is the full
loop with latency, the Trajectory and the metrics.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .. import plant as _plant
from ..controllers.base import StepInfo
from ..problem import Problem
from .body import MujocoBody

# Controllers report a frame with too few features as StepInfo.unusable (and command zero) once the
# servo context accepts NaN rows; before that, this loop stops the arm on any incomplete frame itself.
_PARTIAL_FRAMES = "unusable" in StepInfo.__dataclass_fields__


@dataclass
class TwinRun:
    """What a twin run recorded, one row per control period (``q``, ``pixels``: one row more)."""

    status: str  # "converged" | "timeout" | "feature_lost" | "actuator_fault"
    goal_pixels: np.ndarray  # (n, 2)
    t: np.ndarray  # (k+1,) s
    q: np.ndarray  # (k+1, nq) measured configurations
    pixels: np.ndarray  # (k+1, n, 2) measured (NaN = not found)
    true_pixels: np.ndarray  # (k+1, n, 2)
    command: np.ndarray  # (k, nv) what the controller asked
    velocity: np.ndarray  # (k, nv) what the arm did over each period
    frames: dict[int, np.ndarray] = field(default_factory=dict)  # step -> image (first, middle, last)
    wall_s: float = 0.0  # wall-clock time of the whole loop
    sensor_s: float = 0.0  # of which rendering and detection
    physics_s: float = 0.0  # the arm's dynamics (body.advance)
    controller_s: float = 0.0  # controller.step
    frames_missing: int = 0

    @property
    def simulated_s(self) -> float:
        return float(self.t[-1]) if len(self.t) else 0.0

    @property
    def real_time_factor(self) -> float:
        """Simulated seconds per wall-clock second."""
        return self.simulated_s / self.wall_s if self.wall_s > 0 else float("nan")

    def frame_strip(self) -> np.ndarray:
        """The kept frames (first, middle, last) side by side, one grey uint8 image (for reports)."""
        if not self.frames:
            return np.zeros((0, 0), dtype=np.uint8)
        images = [self.frames[k] for k in sorted(self.frames)]
        gap = np.full((images[0].shape[0], 4), 255, dtype=np.uint8)
        return np.hstack([part for img in images for part in (img, gap)][:-1])

    @property
    def final_error_px(self) -> float:
        """Largest distance of a feature's true projection to its goal at the end, px."""
        return float(np.max(np.linalg.norm(self.true_pixels[-1] - self.goal_pixels, axis=1)))


class _VelocityScaling:
    """Stand-in for the plant's ``Actuator`` where it does not exist yet: velocity scaling only."""

    def __init__(self, problem: Problem) -> None:
        self.mode, self.v_max = problem.plant.actuator, problem.actuator_limits.velocity
        self.fault = None

    def reset(self) -> None:
        """Nothing to forget."""

    def apply(self, u: np.ndarray) -> np.ndarray:
        """The command scaled down as a whole (direction kept) to the velocity limits, unless ideal."""
        ratio = 0.0 if self.mode == "ideal" else float(np.max(np.abs(u) / self.v_max, initial=0.0))
        return u / ratio if ratio > 1.0 else u


def _actuator(problem: Problem) -> Any:
    cls = getattr(_plant, "Actuator", None)  # the plant's ideal / clip / fault (DESIGN §3b)
    return cls.from_problem(problem) if cls is not None else _VelocityScaling(problem)


def run_twin(problem: Problem, controller: Any, *, t_max: float | None = None, body: MujocoBody | None = None,
             detector: Any = None, keep_frames: bool = True) -> TwinRun:
    """Drive the twin with ``controller`` (reset here) until convergence (true pixels within tol), t_max or loss."""
    body = MujocoBody(problem) if body is None else body
    sensor = body.sensor(detector)
    body.reset(problem.q0)
    sensor.reset()
    controller.reset(problem)
    actuator = _actuator(problem)
    actuator.reset()
    sim = problem.sim
    n_steps = int(round((sim.t_max if t_max is None else t_max) / sim.dt))
    nv = problem.robot.nv
    qs, meas, true, cmds, vels = [], [], [], [], []
    images: list[np.ndarray] = []
    status, missing, missing_run = "timeout", 0, 0
    sensor_s = physics_s = controller_s = 0.0
    twist = np.zeros(6)
    t0 = time.perf_counter()
    for k in range(n_steps + 1):
        q = body.q
        oMc = problem.robot.camera_pose(q)
        ts = time.perf_counter()
        m = sensor.measure(oMc, twist)
        sensor_s += time.perf_counter() - ts
        qs.append(q)
        meas.append(m.pixels)
        true.append(m.true_pixels)
        if keep_frames and sensor.last_image is not None:
            images.append(sensor.last_image.copy())
        if np.max(np.linalg.norm(m.true_pixels - problem.goal_pixels, axis=1)) <= sim.tol_px:
            status = "converged"
            break
        if k == n_steps:
            break
        complete = bool(np.all(np.isfinite(m.pixels)))
        missing += not complete
        if complete or _PARTIAL_FRAMES:  # controllers that work on the features they have get every frame
            tc = time.perf_counter()
            u = np.asarray(controller.step(m.pixels, q, m.depth), dtype=float)
            controller_s += time.perf_counter() - tc
            unusable = bool(getattr(controller.last_info, "unusable", False)) or not np.all(np.isfinite(u))
            if unusable:
                u = np.zeros(nv)  # no usable command from this frame: the robot stops
        else:
            u, unusable = np.zeros(nv), True
        missing_run = missing_run + 1 if unusable else 0
        if missing_run >= sim.max_missing_frames:
            status = "feature_lost"
            break
        executed = actuator.apply(u)
        if actuator.fault is not None:
            status = "actuator_fault"
            break
        tp = time.perf_counter()
        body.advance(executed, sim.dt)
        physics_s += time.perf_counter() - tp
        cmds.append(u)
        vels.append(body.velocity.copy())
        twist = problem.robot.camera_jacobian(body.q) @ body.velocity
    frames = {i: images[i] for i in sorted({0, len(images) // 2, len(images) - 1})} if images else {}
    wall = time.perf_counter() - t0
    return TwinRun(status=status, goal_pixels=problem.goal_pixels.copy(), t=np.arange(len(qs)) * sim.dt,
                   q=np.array(qs), pixels=np.array(meas), true_pixels=np.array(true),
                   command=np.array(cmds).reshape(-1, nv), velocity=np.array(vels).reshape(-1, nv), frames=frames,
                   wall_s=wall, sensor_s=sensor_s, physics_s=physics_s, controller_s=controller_s,
                   frames_missing=missing)
