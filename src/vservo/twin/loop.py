"""``run_twin``: ``vservo.simulate`` on the twin, with its camera frames and wall-clock time kept.

There is one closed loop, ``vservo.simulate`` (sensor -> controller -> actuator -> body). A problem
with ``[plant] model = "mujoco"`` and ``[perception] mode = "rendered"`` runs on the twin there by
itself (``simulate.make_body`` builds the ``MujocoBody``, whose ``sensor()`` renders and detects), and
gives the same Trajectory and metrics as the kinematic plant. ``run_twin`` is a convenience over
that call for reports and the benchmark: it builds the body, switches on the sensor's frame hook
(``TwinSensor.keep_frames``), calls ``simulate(problem, controller, sensor=..., body=...)`` and
returns the Trajectory with the first, middle and last camera frames and the time the run took.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..problem import Problem
from ..trajectory import Trajectory
from .body import MujocoBody


@dataclass
class TwinRun:
    """A ``vservo.simulate`` Trajectory on the twin, its kept camera frames and its wall-clock cost."""

    trajectory: Trajectory
    frames: dict[int, np.ndarray] = field(default_factory=dict)  # step -> grey image (first, middle, last)
    wall_s: float = 0.0  # wall-clock time of the whole simulate call

    @property
    def status(self) -> str:
        return str(self.trajectory.status)

    @property
    def simulated_s(self) -> float:
        t = self.trajectory.t
        return float(t[-1]) if len(t) else 0.0

    @property
    def real_time_factor(self) -> float:
        """Simulated seconds per wall-clock second."""
        return self.simulated_s / self.wall_s if self.wall_s > 0 else float("nan")

    @property
    def sensor_s(self) -> float:
        """Of ``wall_s``: rendering and detection (the Trajectory's ``perception_time_us``)."""
        return float(np.sum(self.trajectory.perception_time_us)) / 1e6

    @property
    def controller_s(self) -> float:
        """Of ``wall_s``: ``controller.step`` (the Trajectory's ``step_time_us``)."""
        return float(np.sum(self.trajectory.step_time_us)) / 1e6

    def frame_strip(self) -> np.ndarray:
        """The kept frames side by side with a 4 px white gap, one grey uint8 image (empty if none)."""
        if not self.frames:
            return np.zeros((0, 0), dtype=np.uint8)
        images = [self.frames[k] for k in sorted(self.frames)]
        gap = np.full((images[0].shape[0], 4), 255, dtype=np.uint8)
        return np.hstack([part for img in images for part in (img, gap)][:-1])


def run_twin(problem: Problem, controller: Any, *, t_max: float | None = None, body: MujocoBody | None = None,
             detector: Any = None, keep_frames: bool = True) -> TwinRun:
    """``vservo.simulate`` of ``controller`` on the MuJoCo twin of ``problem``, frames kept.

    ``body`` (a ``MujocoBody`` of ``problem``, built when None) and its ``sensor(detector)`` are passed
    to ``simulate``, so the run is the problem's own twin run whatever its ``[plant]`` and
    ``[perception]`` say. ``keep_frames=False`` keeps no images (the benchmark). A body built here has
    its renderer closed at the end; a given one is left open (its sensor can render again).
    """
    from ..simulate import simulate

    own = body is None
    body = MujocoBody(problem) if body is None else body
    sensor = body.sensor(detector)
    sensor.keep_frames = keep_frames
    t0 = time.perf_counter()
    try:
        traj = simulate(problem, controller, t_max=t_max, sensor=sensor, body=body)
    finally:
        wall = time.perf_counter() - t0
        sensor.keep_frames = False
        frames = sensor.first_middle_last()
        sensor.frames = []
        if own:
            sensor.close()  # a body built here: free its renderer's GL context now
    return TwinRun(trajectory=traj, frames=frames, wall_s=wall)
