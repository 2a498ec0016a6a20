"""Trajectory -> Metrics: the run-metrics contract (docs/metrics.md), exactly its keys."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from .features import interaction_matrix, perceptibility
from .safety import json_safe
from .sensing import TargetPlane

if TYPE_CHECKING:  # annotations only: trajectory imports this module, never the other way round
    from .trajectory import Trajectory

#: how a run can end (docs/metrics.md ``status``)
STATUSES = ("converged", "timeout", "feature_lost", "joint_limit", "diverged", "solver_failed", "actuator_fault",
            "interrupted")

# A bound counts as violated only beyond these (docs/metrics.md).
RETREAT_TOL_M = 1e-3
MARGIN_TOL_PX = 0.5
JOINT_TOL_RAD = 1e-3


@dataclass
class Metrics:
    """One run's metrics; ``to_dict()`` gives the JSON object of ``vservo run --json``."""

    problem: str
    controller: str
    params: dict[str, Any]
    status: str
    converged: bool
    time_to_converge_s: float | None
    final_error_px: float | None  # None when no feature is measurable at the end: see final_error_reason
    max_retreat_m: float
    min_image_margin_px: float
    visibility_violation_px: float
    joint_limit_violation_rad: float
    retreat_violation_m: float
    camera_path_m: float
    image_path_px: float
    steps: int
    step_time_us: dict[str, float]
    min_perceptibility: float
    peak_velocity_ratio: float
    peak_acceleration_ratio: float
    peak_speed_m_s: float
    peak_angular_speed_rad_s: float
    saturated_fraction: float
    detection_error_px: dict[str, float]
    frames_missing: int
    peak_jerk_ratio: float
    peak_cartesian_ratio: float
    clipped_fraction: float
    max_clip_excess: float
    max_view_angle_deg: float = 0.0  # largest view angle of the true camera over the run (vservo.sensing)
    lookahead_s: float | None = None  # the MPC's prediction span (s); None for the other controllers
    final_error_reason: str | None = None  # why final_error_px is None
    path_efficiency: float | None = None  # straight start-to-end distance over the camera path; None: it did not move

    def to_dict(self) -> dict[str, Any]:
        """The JSON object of ``vservo run --json``: strict JSON (non-finite values become None)."""
        return json_safe(asdict(self))

    @classmethod
    def keys(cls) -> list[str]:
        return list(cls.__dataclass_fields__)


#: below this camera path (m) the camera did not move and path_efficiency is None
STILL_PATH_M = 1e-6


def path_efficiency(positions: np.ndarray) -> float | None:
    """Straight-line distance from the first to the last camera position over the length of the path
    travelled between them: 1 on a straight path, towards 0 the more it detours; None when the camera did
    not move (a path shorter than STILL_PATH_M, e.g. a turn in place) or the path is not finite."""
    pos = np.asarray(positions, dtype=float)
    if len(pos) < 2 or not np.all(np.isfinite(pos)):
        return None
    travelled = float(np.sum(np.linalg.norm(np.diff(pos, axis=0), axis=1)))
    if travelled < STILL_PATH_M:
        return None
    return min(1.0, float(np.linalg.norm(pos[-1] - pos[0])) / travelled)  # min: rounding of a straight path


def _finite_or(x: float, default: float) -> float:
    return float(x) if math.isfinite(x) else default


def joint_limit_violation(traj: Trajectory) -> float:
    """How far any bounded joint went beyond its limit less ``joint_margin_rad`` (0 if never)."""
    robot = traj.problem.robot
    iq, _ = robot.bounded_joints
    if iq.size == 0:
        return 0.0
    m = traj.problem.limits.joint_margin_rad
    lo, hi = robot.position_lower[iq] + m, robot.position_upper[iq] - m
    q = traj.q[:, iq]
    return float(max(0.0, np.max(q - hi), np.max(lo - q)))


def _peak_ratio(values: np.ndarray, limit: np.ndarray) -> float:
    """max |values_ki| / limit_i over the components with a finite limit (0 when none, or no steps)."""
    limit = np.asarray(limit, dtype=float)
    finite = np.isfinite(limit)
    if values.size == 0 or not finite.any():
        return 0.0
    return float(np.max(np.abs(values[:, finite]) / limit[finite]))


def plant_metrics(traj: Trajectory) -> dict[str, Any]:
    """The commanded-against-limits and executed-motion keys of docs/metrics.md.

    Ratios compare the controller's commands with ``problem.actuator_limits``: velocity per
    component, acceleration as the change of the command per period (from rest before the first
    step), jerk as the change of that acceleration within one robot period (the plant ramps each
    command over the period at the robot's rate), the Cartesian ratio as the commanded camera
    twist's translation and rotation norms over ``cartesian`` (the larger). Speeds are norms of the
    camera twist the plant executed. ``clipped_fraction``: the share of robot periods in which the
    clip actuator changed the command; ``max_clip_excess``: the largest such change of a component,
    relative to its velocity limit.
    """
    lim = traj.problem.actuator_limits
    u = np.asarray(traj.qdot, dtype=float)
    rate = np.diff(np.vstack([np.zeros((1, u.shape[1])), u]), axis=0) / traj.problem.sim.dt if len(u) else u
    tw = np.asarray(traj.twist_executed, dtype=float)
    sat = np.asarray(traj.saturated, dtype=bool)
    # jerk as the plant checks it: the change of the ramp's acceleration within one robot period
    h = traj.problem.sim.dt / lim.robot_periods(traj.problem.sim.dt)
    jerk = np.diff(np.vstack([np.zeros((1, rate.shape[1])), rate]), axis=0) / h if len(u) else u
    twc = np.asarray(traj.twist, dtype=float)
    cart = np.asarray(lim.cartesian, dtype=float)
    speeds = (np.column_stack([np.linalg.norm(twc[:, :3], axis=1), np.linalg.norm(twc[:, 3:], axis=1)])
              if len(twc) else np.zeros((0, 2)))
    clipped = np.asarray(traj.clipped, dtype=float)
    excess = np.asarray(traj.clip_excess, dtype=float)
    return {
        "peak_jerk_ratio": _finite_or(_peak_ratio(jerk, lim.jerk), 1e9),
        "peak_cartesian_ratio": _finite_or(_peak_ratio(speeds, cart), 1e9),
        "clipped_fraction": float(clipped.mean()) if clipped.size else 0.0,
        "max_clip_excess": _finite_or(float(excess.max()) if excess.size else 0.0, 1e9),
        "peak_velocity_ratio": _finite_or(_peak_ratio(u, lim.velocity), 1e9),
        "peak_acceleration_ratio": _finite_or(_peak_ratio(rate, lim.acceleration), 1e9),
        "peak_speed_m_s": _finite_or(float(np.max(np.linalg.norm(tw[:, :3], axis=1))) if len(tw) else 0.0, 1e9),
        "peak_angular_speed_rad_s": _finite_or(float(np.max(np.linalg.norm(tw[:, 3:], axis=1))) if len(tw) else 0.0,
                                               1e9),
        "saturated_fraction": float(sat.mean()) if sat.size else 0.0,
    }


def _distribution(x: np.ndarray) -> dict[str, float]:
    if x.size == 0:
        return {"median": 0.0, "p99": 0.0, "max": 0.0}
    return {"median": float(np.median(x)), "p99": float(np.percentile(x, 99)), "max": float(x.max())}


def perception_metrics(traj: Trajectory) -> dict[str, Any]:
    """``detection_error_px`` (distance of the features found in each step's frame to their true
    projections; pixel noise for the ideal sensor) and ``frames_missing`` (frames with a feature not found)."""
    det = np.asarray(traj.detected_pixels, dtype=float)
    true = np.asarray(traj.pixels, dtype=float)[: len(det)]
    if det.size == 0:
        return {"detection_error_px": _distribution(np.zeros(0)), "frames_missing": 0}
    err = np.linalg.norm(det - true, axis=-1)
    found = np.isfinite(det).all(axis=-1)
    return {"detection_error_px": _distribution(err[found & np.isfinite(err)]),
            "frames_missing": int(np.sum(~found.all(axis=1)))}


def compute_metrics(traj: Trajectory) -> Metrics:
    """Metrics of a finished run."""
    p = traj.problem
    err = traj.error_px
    final_err = float(np.nanmax(err[-1])) if np.any(np.isfinite(err[-1])) else math.inf
    margins = traj.margins_px
    finite_margins = margins[np.isfinite(margins)]
    min_margin = float(finite_margins.min()) if finite_margins.size else -math.inf
    retreat = traj.retreat_m
    max_retreat = float(np.nanmax(retreat)) if retreat.size else 0.0
    vis_violation = max(0.0, p.limits.image_margin_px - min_margin)
    retreat_violation = max(0.0, max_retreat - p.limits.retreat_max_m)
    joint_violation = joint_limit_violation(traj)
    bounds_ok = (vis_violation <= MARGIN_TOL_PX and retreat_violation <= RETREAT_TOL_M
                 and joint_violation <= JOINT_TOL_RAD)
    converged = traj.status == "converged" and bounds_ok
    pos = traj.camera_position
    camera_path = float(np.sum(np.linalg.norm(np.diff(pos, axis=0), axis=1))) if len(pos) > 1 else 0.0
    px = traj.pixels
    if len(px) > 1:
        seg = np.linalg.norm(np.diff(px, axis=0), axis=-1)
        image_path = float(np.max(np.nansum(seg, axis=0)))
    else:
        image_path = 0.0
    st = traj.step_time_us
    step_time = ({"median": float(np.median(st)), "p99": float(np.percentile(st, 99)), "max": float(st.max())}
                 if st.size else {"median": 0.0, "p99": 0.0, "max": 0.0})
    xy = p.camera.to_normalised(px)
    rho = []
    for k in range(len(xy)):
        if np.all(np.isfinite(xy[k])) and np.all(traj.depth[k] > 0):
            rho.append(perceptibility(interaction_matrix(xy[k], traj.depth[k])))
    angles = TargetPlane.from_problem(p).view_angle_deg(pos) if len(pos) else np.zeros(0)
    max_view = float(np.nanmax(angles)) if np.any(np.isfinite(angles)) else 0.0
    return Metrics(
        problem=p.name, controller=traj.controller, params=dict(traj.params), status=traj.status,
        converged=bool(converged),
        time_to_converge_s=float(traj.t[-1]) if traj.status == "converged" else None,
        final_error_px=final_err if math.isfinite(final_err) else None,
        final_error_reason=None if math.isfinite(final_err) else "no feature measurable in the last frame "
                                                                  "(behind the camera or not found)",
        max_retreat_m=_finite_or(max_retreat, 1e9),
        min_image_margin_px=_finite_or(min_margin, -1e9), visibility_violation_px=_finite_or(vis_violation, 1e9),
        joint_limit_violation_rad=joint_violation, retreat_violation_m=_finite_or(retreat_violation, 1e9),
        camera_path_m=_finite_or(camera_path, 1e9), path_efficiency=path_efficiency(pos),
        image_path_px=_finite_or(image_path, 1e9),
        steps=traj.steps, step_time_us=step_time, min_perceptibility=float(min(rho)) if rho else 0.0,
        **plant_metrics(traj), **perception_metrics(traj), max_view_angle_deg=max_view,
        lookahead_s=None if traj.lookahead_s is None else float(traj.lookahead_s),
    )
