"""Trajectory: everything a closed-loop run recorded, and its metrics."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from .metrics import STATUSES, Metrics, compute_metrics

if TYPE_CHECKING:
    from .problem import Problem

__all__ = ["STATUSES", "Trajectory"]


@dataclass
class Trajectory:
    """Samples k = 0..N of the state, and the N commands between them.

    State arrays have N+1 rows (the last is the state the run ended in); command arrays (``qdot``,
    ``twist``, ``step_time_us``, ``step_info``) have N rows, one per control step.
    """

    problem: Problem
    controller: str
    params: dict[str, Any]
    t: np.ndarray  # (N+1,)
    q: np.ndarray  # (N+1, nq)
    oMc: np.ndarray  # (N+1, 4, 4)
    pixels: np.ndarray  # (N+1, n, 2) true feature positions (NaN behind the camera)
    measured_pixels: np.ndarray  # (N, n, 2) what the controller was given
    depth: np.ndarray  # (N+1, n) true depths
    depth_used: np.ndarray  # (N, n) depths the controller used in L
    qdot: np.ndarray  # (N, nv) commanded by the controller
    twist: np.ndarray  # (N, 6) camera twist commanded (J(q_k) qdot), camera frame
    step_time_us: np.ndarray  # (N,)
    step_info: list[dict[str, Any]]  # (N,) active / relaxed constraints, failures
    status: str
    message: str = ""
    # What the plant did with the commands (DESIGN §3b); default: executed as commanded.
    qdot_executed: np.ndarray = None  # type: ignore[assignment]  # filled by __post_init__  # (N, nv) mean velocity the robot executed over each period
    twist_executed: np.ndarray = None  # type: ignore[assignment]  # filled by __post_init__  # (N, 6) the camera twist it realised (J(q_k) qdot_executed)
    saturated: np.ndarray = None  # type: ignore[assignment]  # filled by __post_init__  # (N,) bool: the actuator scaled the command down
    perception_time_us: np.ndarray = None  # type: ignore[assignment]  # filled by __post_init__
    # (N, n, 2) the sensor's pixels of each step's own frame (before the latency buffer; NaN: not found)
    detected_pixels: np.ndarray = None  # type: ignore[assignment]  # filled by __post_init__  # (N,) the sensor's compute time of each step's frame
    # (N,) per step: the share of its robot periods in which the clip actuator changed the command, and the
    # largest change it made to a component relative to its velocity limit (DESIGN §4)
    clipped: np.ndarray = None  # type: ignore[assignment]  # filled by __post_init__
    clip_excess: np.ndarray = None  # type: ignore[assignment]  # filled by __post_init__
    #: the controller's prediction span in seconds (the MPC's; None for the other controllers)
    lookahead_s: float | None = None
    _metrics: Metrics | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        n = len(self.qdot)
        if self.qdot_executed is None:
            self.qdot_executed = np.array(self.qdot, dtype=float)
        if self.twist_executed is None:
            self.twist_executed = np.array(self.twist, dtype=float)
        if self.saturated is None:
            self.saturated = np.zeros(n, dtype=bool)
        if self.perception_time_us is None:
            self.perception_time_us = np.zeros(n)
        if self.clipped is None:
            self.clipped = np.zeros(n)
        if self.clip_excess is None:
            self.clip_excess = np.zeros(n)
        if self.detected_pixels is None:
            self.detected_pixels = np.array(self.measured_pixels, dtype=float)

    @property
    def steps(self) -> int:
        return len(self.qdot)

    @property
    def camera_position(self) -> np.ndarray:
        return self.oMc[:, :3, 3]

    @property
    def error_px(self) -> np.ndarray:
        """(N+1, n) pixel distance of each feature to its goal."""
        return np.linalg.norm(self.pixels - self.problem.goal_pixels[None], axis=-1)

    @property
    def margins_px(self) -> np.ndarray:
        """(N+1, n) image margin of each feature (NaN behind the camera)."""
        return self.problem.camera.margins_px(self.pixels)

    @property
    def mean_depth(self) -> np.ndarray:
        return self.depth.mean(axis=1)

    @property
    def retreat_m(self) -> np.ndarray:
        """(N+1,) camera retreat (DESIGN §2)."""
        return np.maximum(0.0, self.mean_depth - self.problem.retreat_reference_m)

    @property
    def metrics(self) -> Metrics:
        """The run-metrics contract (DESIGN §4)."""
        if self._metrics is None:
            self._metrics = compute_metrics(self)
        return self._metrics

    def __repr__(self) -> str:
        from .notebook import trajectory_repr

        return trajectory_repr(self)

    def _repr_html_(self) -> str:
        from .notebook import trajectory_html

        return trajectory_html(self)

    def to_dataframe(self):  # -> pandas.DataFrame
        """One row per recorded state (k = 0..N), the command issued at step k beside it."""
        from .notebook import trajectory_dataframe

        return trajectory_dataframe(self)

    def plot(self):  # -> matplotlib.figure.Figure
        """Every panel the report draws for this run, in one Figure (the backend is never touched)."""
        from .plots import overview_figure, run_curves

        return overview_figure(self.problem, [run_curves(self)], title=f"{self.problem.name} / {self.controller}")

    def save(self, path: str | Path) -> None:
        """Write the arrays (and metrics as JSON) to an .npz file."""
        np.savez_compressed(
            path, t=self.t, q=self.q, oMc=self.oMc, pixels=self.pixels, measured_pixels=self.measured_pixels,
            depth=self.depth, depth_used=self.depth_used, qdot=self.qdot, twist=self.twist,
            step_time_us=self.step_time_us, qdot_executed=self.qdot_executed, twist_executed=self.twist_executed,
            saturated=self.saturated, clipped=self.clipped, clip_excess=self.clip_excess,
            perception_time_us=self.perception_time_us,
            detected_pixels=self.detected_pixels, goal_pixels=self.problem.goal_pixels,
            error_px=self.error_px, margins_px=self.margins_px, retreat_m=self.retreat_m,
            status=np.array(self.status), metrics=np.array(json.dumps(self.metrics.to_dict())),
            step_info=np.array(json.dumps(self.step_info, default=_json_default)), **self._replay_fields())

    def _replay_fields(self) -> dict[str, Any]:
        """What ``vservo replay`` needs to rebuild the problem (and so the robot) from the .npz alone."""
        return {"controller": np.array(self.controller), "params": np.array(json.dumps(self.params, default=str)),
                "problem_name": np.array(self.problem.name),
                "problem_path": np.array(str(self.problem.path.resolve()) if self.problem.path else ""),
                "problem_data": np.array(json.dumps(self.problem.data, default=str))}


def _json_default(o: Any) -> Any:
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    return str(o)
