"""The twin beside the kinematic plant: the differences a report shows for one problem and controller.

``compare_plants(problem, "ibvs", gain=2.0)`` runs the controller on the kinematic plant with ideal
perception (``vservo.simulate``) and on the twin (``run_twin``: MuJoCo arm, rendered and detected
features), and returns the time each took to converge, the peak joint speed each executed, how far
the twin's executed joint velocities strayed from the commands (its velocity loop's tracking error)
and the twin's first, middle and last camera frames.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from ..controllers import make_controller
from ..problem import Problem
from .loop import TwinRun, run_twin


@dataclass
class PlantComparison:
    """Kinematic plant vs MuJoCo twin for one problem and controller."""

    problem: str
    controller: str
    status: tuple[str, str]  # (kinematic, twin)
    time_to_converge_s: tuple[float | None, float | None]
    peak_joint_speed: tuple[float, float]  # largest |q_dot_i| executed, rad/s (m/s, rad/s: free camera)
    tracking_error_max: float  # twin: largest |executed - commanded| over a period, per component
    tracking_error_rms: float
    frames: np.ndarray  # the twin's first | middle | last frames side by side (grey uint8)
    twin: TwinRun

    def as_dict(self) -> dict[str, Any]:
        """The numbers (no images), JSON-ready."""
        return {"problem": self.problem, "controller": self.controller,
                "status_kinematic": self.status[0], "status_twin": self.status[1],
                "time_to_converge_s_kinematic": self.time_to_converge_s[0],
                "time_to_converge_s_twin": self.time_to_converge_s[1],
                "peak_joint_speed_kinematic": self.peak_joint_speed[0],
                "peak_joint_speed_twin": self.peak_joint_speed[1],
                "tracking_error_max": self.tracking_error_max, "tracking_error_rms": self.tracking_error_rms}


def compare_plants(problem: Problem, controller: str, **params: Any) -> PlantComparison:
    """Run ``controller`` (with ``params``) on the kinematic plant and on the twin; the differences."""
    from ..simulate import simulate

    kinematic = problem.with_overrides({"plant.model": "kinematic", "perception.mode": "ideal"})
    kin = simulate(kinematic, make_controller(controller, **params))
    twin = run_twin(problem, make_controller(controller, **params))
    executed = getattr(kin, "qdot_executed", None)  # the plant's Trajectory keeps what the robot did
    kin_qdot = np.asarray(kin.qdot if executed is None else executed)
    gap = twin.velocity - twin.command
    return PlantComparison(
        problem=problem.name, controller=controller, status=(kin.metrics.status, twin.status),
        time_to_converge_s=(kin.metrics.time_to_converge_s,
                            twin.simulated_s if twin.status == "converged" else None),
        peak_joint_speed=(float(np.max(np.abs(kin_qdot), initial=0.0)),
                          float(np.max(np.abs(twin.velocity), initial=0.0))),
        tracking_error_max=float(np.max(np.abs(gap), initial=0.0)),
        tracking_error_rms=float(np.sqrt(np.mean(gap ** 2))) if gap.size else 0.0,
        frames=twin.frame_strip(), twin=twin)
