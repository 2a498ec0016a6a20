"""What a run and a problem look like in a notebook: a short repr, an HTML card, a DataFrame.

``Trajectory.__repr__`` / ``_repr_html_`` / ``to_dataframe`` and ``Problem._repr_html_`` call these.
"""

from __future__ import annotations

from html import escape
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    import pandas as pd

    from .problem import Problem
    from .trajectory import Trajectory


def trajectory_repr(traj: Trajectory) -> str:
    """One line: problem, controller, status, steps and duration, final error."""
    t_end = float(traj.t[-1]) if len(traj.t) else 0.0
    err = traj.error_px[-1] if len(traj.pixels) else np.array([np.nan])
    final = float(np.nanmax(err)) if np.isfinite(err).any() else float("nan")
    return (f"Trajectory(problem={traj.problem.name!r}, controller={traj.controller!r}, status={traj.status!r}, "
            f"steps={traj.steps}, t={t_end:.3g} s, final_error={final:.3g} px)")


def _rows_html(rows: list[tuple[str, str]]) -> str:
    body = "".join(f"<tr><th style='text-align:left;padding-right:1em'>{escape(k)}</th>"
                   f"<td style='text-align:left'>{escape(v)}</td></tr>" for k, v in rows)
    return f"<table>{body}</table>"


def _fmt(v: Any) -> str:
    if v is None:
        return "—"
    if isinstance(v, float):
        return f"{v:.4g}"
    if isinstance(v, dict):
        return ", ".join(f"{k} {_fmt(x)}" for k, x in v.items())
    return str(v)


def trajectory_html(traj: Trajectory) -> str:
    """A card: the run's identity and the metrics of the contract (docs/metrics.md)."""
    m = traj.metrics.to_dict()
    keys = ("status", "converged", "time_to_converge_s", "final_error_px", "max_retreat_m", "min_image_margin_px",
            "visibility_violation_px", "joint_limit_violation_rad", "retreat_violation_m", "camera_path_m",
            "steps", "step_time_us")
    rows = [(k, _fmt(m.get(k))) for k in keys if k in m]
    head = (f"<b>Trajectory</b> {escape(traj.problem.name)} / {escape(traj.controller)} "
            f"<code>{escape(str(traj.params))}</code>")
    msg = f"<br><small>{escape(traj.message)}</small>" if traj.message else ""
    return f"<div>{head}{msg}{_rows_html(rows)}</div>"


def trajectory_dataframe(traj: Trajectory) -> pd.DataFrame:
    """One row per recorded state k = 0..N: time, joints, camera position, each feature's pixels and error,
    retreat, smallest margin, then the command issued at step k (twist, joint velocities, step time;
    empty on the last row, after which no command was issued)."""
    import pandas as pd

    n_rows = len(traj.t)
    cols: dict[str, np.ndarray] = {"step": np.arange(n_rows), "t": traj.t}
    names = traj.problem.robot.joint_names()
    for i in range(traj.q.shape[1]):
        cols[f"q_{names[i]}" if len(names) == traj.q.shape[1] else f"q{i}"] = traj.q[:, i]
    for i, a in enumerate("xyz"):
        cols[f"camera_{a}"] = traj.camera_position[:, i]
    err = traj.error_px
    for j in range(traj.pixels.shape[1]):
        cols[f"u{j}"], cols[f"v{j}"] = traj.pixels[:, j, 0], traj.pixels[:, j, 1]
        cols[f"error{j}_px"] = err[:, j]
    with np.errstate(all="ignore"):
        cols["max_error_px"] = np.where(np.isfinite(err).any(axis=1), np.nanmax(np.where(np.isnan(err), -np.inf, err),
                                                                               axis=1), np.nan)
        margins = traj.margins_px
        cols["min_margin_px"] = np.where(np.isfinite(margins).any(axis=1),
                                         np.nanmin(np.where(np.isnan(margins), np.inf, margins), axis=1), np.nan)
    cols["retreat_m"] = traj.retreat_m

    def pad(a: np.ndarray) -> np.ndarray:
        out = np.full((n_rows, *a.shape[1:]), np.nan)
        out[: len(a)] = a
        return out

    for i, name in enumerate(("vx", "vy", "vz", "wx", "wy", "wz")):
        cols[f"twist_{name}"] = pad(traj.twist[:, i]) if traj.steps else np.full(n_rows, np.nan)
    for i in range(traj.qdot.shape[1] if traj.qdot.ndim == 2 else 0):
        cols[f"qdot{i}"] = pad(traj.qdot[:, i])
    cols["step_time_us"] = pad(np.asarray(traj.step_time_us, dtype=float))
    return pd.DataFrame(cols).set_index("step")


def problem_html(problem: Problem) -> str:
    """A card: name, description, robot, camera, target, limits and simulation settings."""
    robot = problem.robot
    kind = "free camera (6 DOF)" if getattr(robot, "is_free", False) else getattr(robot, "source", type(robot).__name__)
    cam, lim, sim = problem.camera, problem.limits, problem.sim
    rows = [("file", str(problem.path or "")), ("robot", kind),
            ("camera", f"{cam.width}x{cam.height} px, f = {cam.fx:g}, {cam.fy:g} px"),
            ("target", f"{problem.n_points} points"),
            ("limits", f"image margin {lim.image_margin_px:g} px, retreat {lim.retreat_max_m:g} m, "
                       f"joint margin {lim.joint_margin_rad:g} rad"),
            ("sim", f"dt {sim.dt:g} s, t_max {sim.t_max:g} s, tol {sim.tol_px:g} px, noise {sim.noise_px:g} px, "
                    f"depth {sim.depth}")]
    return (f"<div><b>Problem</b> {escape(problem.name)}<br><small>{escape(problem.description)}</small>"
            f"{_rows_html(rows)}</div>")
