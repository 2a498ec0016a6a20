"""The twin beside the kinematic plant: the differences a report shows for one problem and controller.

``compare_plants(problem, "ibvs", gain=2.0)`` runs the controller twice through ``vservo.simulate``:
on the kinematic plant with ideal perception, and on the twin (``run_twin``: MuJoCo arm, rendered and
detected features). It returns, per plant, the status, the time to converge, the peak joint speed
executed and the velocity tracking error (executed minus commanded joint velocity: on the kinematic
plant only the actuator's clipping, on the twin also its velocity loop's lag), and the twin's first,
middle and last camera frames. ``write_twin_report`` (``vservo.twin.page``) lays them out as a page.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from ..controllers import make_controller
from ..problem import Problem
from ..trajectory import Trajectory
from .loop import TwinRun, run_twin

KINEMATIC = {"plant.model": "kinematic", "perception.mode": "ideal"}
TWIN = {"plant.model": "mujoco", "perception.mode": "rendered"}


def _tracking(traj: Trajectory) -> tuple[float, float]:
    """Largest and RMS |executed - commanded| joint velocity over the run's periods (rad/s)."""
    gap = np.asarray(traj.qdot_executed, dtype=float) - np.asarray(traj.qdot, dtype=float)
    if gap.size == 0:
        return 0.0, 0.0
    return float(np.max(np.abs(gap))), float(np.sqrt(np.mean(gap ** 2)))


def _peak(traj: Trajectory) -> float:
    return float(np.max(np.abs(np.asarray(traj.qdot_executed, dtype=float)), initial=0.0))


@dataclass
class PlantComparison:
    """Kinematic plant vs MuJoCo twin for one problem and controller; pairs are (kinematic, twin)."""

    problem: str
    controller: str
    status: tuple[str, str]
    time_to_converge_s: tuple[float | None, float | None]
    peak_joint_speed: tuple[float, float]  # largest |q_dot_i| executed, rad/s (m/s, rad/s: free camera)
    tracking_error_max: tuple[float, float]  # largest |executed - commanded| over a period, per component
    tracking_error_rms: tuple[float, float]
    final_error_px: tuple[float | None, float | None]
    kinematic: Trajectory
    twin: TwinRun

    @property
    def frames(self) -> dict[int, np.ndarray]:
        """The twin's kept camera frames: step -> grey uint8 image (first, middle, last)."""
        return self.twin.frames

    def as_dict(self) -> dict[str, Any]:
        """The numbers (no images), JSON-ready."""
        out: dict[str, Any] = {"problem": self.problem, "controller": self.controller}
        for key in ("status", "time_to_converge_s", "peak_joint_speed", "tracking_error_max", "tracking_error_rms",
                    "final_error_px"):
            kin, twin = getattr(self, key)
            out[f"{key}_kinematic"], out[f"{key}_twin"] = kin, twin
        m = self.twin.trajectory.metrics
        out.update(frames_missing_twin=m.frames_missing, detection_error_px_twin=m.detection_error_px,
                   simulated_s_twin=self.twin.simulated_s, wall_s_twin=self.twin.wall_s,
                   real_time_factor_twin=self.twin.real_time_factor, frame_steps=sorted(self.twin.frames))
        return out


def compare_plants(problem: Problem, controller: str, **params: Any) -> PlantComparison:
    """Run ``controller`` (with ``params``) through ``vservo.simulate`` on the kinematic plant and on the twin."""
    from ..simulate import simulate

    kin = simulate(problem.with_overrides(KINEMATIC), make_controller(controller, **params))
    twin_problem = problem if all(_get(problem, k) == v for k, v in TWIN.items()) else problem.with_overrides(TWIN)
    twin = run_twin(twin_problem, make_controller(controller, **params))
    tw = twin.trajectory
    km, tm = kin.metrics, tw.metrics
    kt, tt = _tracking(kin), _tracking(tw)
    return PlantComparison(
        problem=problem.name, controller=controller, status=(km.status, tm.status),
        time_to_converge_s=(km.time_to_converge_s, tm.time_to_converge_s),
        peak_joint_speed=(_peak(kin), _peak(tw)), tracking_error_max=(kt[0], tt[0]),
        tracking_error_rms=(kt[1], tt[1]), final_error_px=(km.final_error_px, tm.final_error_px),
        kinematic=kin, twin=twin)


def _get(problem: Problem, dotted: str) -> Any:
    section, key = dotted.split(".")
    return getattr(getattr(problem, section), key)
