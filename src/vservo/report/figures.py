"""Per-problem figures of a comparison, each overlaying the controllers compared (seed Figs. 11.7-11.10).

- ``image``: feature paths in the image plane, start (o) and goal (x), the image border and the margin band;
- ``error``: the largest feature error against time, with the convergence tolerance;
- ``camera``: the camera's 3D path around the target, and its retreat against time with the bound;
- ``velocity``: the camera twist's six components against time;
- ``joints`` (arms only): each bounded joint against its limits and the limits less the margin.

Colours follow the controllers' order in the comparison, the same in every figure.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from ..problem import Problem  # noqa: E402

FIGURE_KINDS = ("image", "error", "camera", "velocity", "joints")
FIGURE_TITLES = {
    "image": "Feature paths in the image",
    "error": "Feature error against time",
    "camera": "Camera path and retreat",
    "velocity": "Camera velocity",
    "joints": "Joint positions and limits",
}
DPI = 80
FIGURES_VERSION = 3  # part of a figure folder's stamp: bump when a figure's drawing changes
# Without a date or version in the PNG metadata the same data gives the same file.
_PNG_META = {"Software": None}


@dataclass
class RunCurves:
    """One controller's run of a problem, as the figures need it (``data`` is None for a run that raised)."""

    controller: str
    color: str
    status: str
    data: dict[str, np.ndarray] | None


def figure_kinds(problem: Problem) -> list[str]:
    """Figures drawn for a problem (joints only for an arm with bounded joints)."""
    iq, _ = problem.robot.bounded_joints
    return [k for k in FIGURE_KINDS if k != "joints" or iq.size > 0]


def _label(run: RunCurves) -> str:
    return f"{run.controller} ({run.status})"


def _no_data(ax, runs: list[RunCurves]) -> None:
    if not any(r.data is not None for r in runs):
        ax.text(0.5, 0.5, "no trajectory (every run failed to start)", ha="center", va="center",
                transform=ax.transAxes)


def _save(fig, path: Path) -> Path:
    fig.savefig(path, dpi=DPI, metadata=_PNG_META)
    plt.close(fig)
    return path


def plot_image(problem: Problem, runs: list[RunCurves], path: Path) -> Path:
    """Feature paths in the image plane with start, goal, the image border and the margin band."""
    cam, margin = problem.camera, problem.limits.image_margin_px
    fig, ax = plt.subplots(figsize=(7.6, 4.8))
    w, h = cam.width, cam.height
    if margin > 0:
        # The band between the border and the margin: features should stay out of it.
        band = plt.Polygon([(0, 0), (w, 0), (w, h), (0, h), (0, 0), (margin, margin), (margin, h - margin),
                            (w - margin, h - margin), (w - margin, margin), (margin, margin)],
                           closed=True, facecolor="0.85", edgecolor="none", label=f"margin band ({margin:g} px)")
        ax.add_patch(band)
    ax.add_patch(plt.Rectangle((0, 0), w, h, fill=False, color="k", lw=1.2))
    for run in runs:
        if run.data is None:
            ax.plot([], [], color=run.color, label=_label(run) + ": no data")
            continue
        px = run.data["pixels"]
        for j in range(px.shape[1]):
            ax.plot(px[:, j, 0], px[:, j, 1], color=run.color, lw=1.3, label=_label(run) if j == 0 else None)
        ax.plot(px[-1, :, 0], px[-1, :, 1], ".", color=run.color, ms=6)
    start = cam.to_pixels(cam.project(problem.start_pose, problem.target_points).xy)
    ax.plot(start[:, 0], start[:, 1], "o", mfc="none", mec="k", ms=8, label="start")
    ax.plot(problem.goal_pixels[:, 0], problem.goal_pixels[:, 1], "x", color="k", ms=9, mew=2, label="goal")
    ax.set_xlim(-0.08 * w, 1.08 * w)
    ax.set_ylim(1.08 * h, -0.08 * h)  # image v axis points down
    ax.set_aspect("equal")
    ax.set_xlabel("u (px)")
    ax.set_ylabel("v (px)")
    ax.set_title(f"{problem.name}: feature paths", fontsize=10)
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    fig.subplots_adjust(left=0.08, right=0.72, bottom=0.1, top=0.93)
    return _save(fig, path)


def plot_error(problem: Problem, runs: list[RunCurves], path: Path) -> Path:
    """Largest feature error (px, log scale) against time."""
    fig, ax = plt.subplots(figsize=(6.4, 3.6))
    for run in runs:
        if run.data is None:
            continue
        e = run.data["error_px"]
        # a state with every feature behind the camera (the last of a lost run) has no error to plot
        err = np.max(np.where(np.isnan(e), -np.inf, e), axis=1)
        err[~np.isfinite(err)] = np.nan
        ax.plot(run.data["t"], np.maximum(err, 1e-3), color=run.color, label=_label(run))
    ax.axhline(problem.sim.tol_px, color="k", ls=":", lw=1, label=f"tolerance {problem.sim.tol_px:g} px")
    ax.set_yscale("log")
    ax.set_xlabel("t (s)")
    ax.set_ylabel("max feature error (px)")
    ax.set_title(f"{problem.name}: feature error", fontsize=10)
    _no_data(ax, runs)
    ax.legend(fontsize=7)
    fig.subplots_adjust(left=0.11, right=0.97, bottom=0.14, top=0.9)
    return _save(fig, path)


def plot_camera(problem: Problem, runs: list[RunCurves], path: Path) -> Path:
    """The camera's 3D path (with the target) and its retreat against time."""
    fig = plt.figure(figsize=(9.6, 4.0))
    ax3 = fig.add_subplot(1, 2, 1, projection="3d")
    ax = fig.add_subplot(1, 2, 2)
    pts = problem.target_points
    ax3.plot(*np.vstack([pts, pts[:1]]).T, color="k", lw=1.5, label="target")
    s, g = problem.start_pose.translation, problem.goal_pose.translation
    ax3.scatter(*s, marker="o", color="k", s=25, label="start")
    ax3.scatter(*g, marker="x", color="k", s=40, label="goal")
    # A camera that runs away (the classic law at 180 deg) would squash the view: show the paths up to
    # a few times the start/goal distance from the target.
    centre = pts.mean(axis=0)
    radius = 2.5 * max(np.linalg.norm(s - centre), np.linalg.norm(g - centre), 1e-3)
    for run in runs:
        if run.data is None:
            continue
        c = run.data["camera_position"].astype(float).copy()
        c[np.linalg.norm(c - centre, axis=1) > radius] = np.nan
        ax3.plot(c[:, 0], c[:, 1], c[:, 2], color=run.color, lw=1.3, label=run.controller)
        ax.plot(run.data["t"], run.data["retreat_m"], color=run.color, label=_label(run))
    bound = problem.limits.retreat_max_m
    if np.isfinite(bound):
        ax.axhline(bound, color="k", ls="--", lw=1, label=f"bound {bound:g} m")
    ref = bound if np.isfinite(bound) and bound > 0 else 0.1
    peak = max((float(np.nanmax(r.data["retreat_m"])) for r in runs if r.data is not None
                and len(r.data["retreat_m"])), default=0.0)
    if peak > 20 * ref:  # a runaway camera: keep the bounded runs readable
        ax.set_yscale("symlog", linthresh=ref)
        ax.set_ylim(bottom=0.0)
    ax3.set_xlabel("x (m)", fontsize=8)
    ax3.set_ylabel("y (m)", fontsize=8)
    ax3.set_zlabel("z (m)", fontsize=8)
    ax3.tick_params(labelsize=7)
    ax3.set_title("camera path (world frame)", fontsize=9)
    ax3.legend(fontsize=6, loc="upper left")
    ax.set_xlabel("t (s)")
    ax.set_ylabel("retreat (m)")
    ax.set_title("camera retreat along the optical axis", fontsize=9)
    _no_data(ax, runs)
    ax.legend(fontsize=7)
    fig.suptitle(problem.name, fontsize=10)
    fig.subplots_adjust(left=0.02, right=0.97, bottom=0.13, top=0.86, wspace=0.25)
    return _save(fig, path)


def plot_velocity(problem: Problem, runs: list[RunCurves], path: Path) -> Path:
    """The six components of the camera twist (camera frame) against time."""
    fig, axes = plt.subplots(2, 3, figsize=(9.6, 4.8), sharex=True)
    names = ("v_x (m/s)", "v_y (m/s)", "v_z (m/s)", "ω_x (rad/s)", "ω_y (rad/s)", "ω_z (rad/s)")
    for i, ax in enumerate(axes.flat):
        for run in runs:
            if run.data is None or len(run.data["twist"]) == 0:
                continue
            tw = run.data["twist"]
            ax.plot(run.data["t"][: len(tw)], tw[:, i], color=run.color, lw=1.1,
                    label=run.controller if i == 0 else None)
        ax.set_title(names[i], fontsize=9)
        ax.tick_params(labelsize=7)
        ax.axhline(0.0, color="0.7", lw=0.6)
    for ax in axes[1]:
        ax.set_xlabel("t (s)", fontsize=8)
    _no_data(axes[0, 0], runs)
    axes[0, 0].legend(fontsize=7)
    fig.suptitle(f"{problem.name}: camera twist (camera frame)", fontsize=10)
    fig.subplots_adjust(left=0.07, right=0.98, bottom=0.1, top=0.88, wspace=0.3, hspace=0.3)
    return _save(fig, path)


def plot_joints(problem: Problem, runs: list[RunCurves], path: Path) -> Path:
    """Each bounded joint against time with its limits (solid) and the limits less the margin (dashed)."""
    robot = problem.robot
    iq, _ = robot.bounded_joints
    names = robot.joint_names()
    n = len(iq)
    cols = min(4, n)
    rows = int(np.ceil(n / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(2.6 * cols, 2.2 * rows + 0.6), squeeze=False, sharex=True)
    lo, hi = robot.position_lower, robot.position_upper
    m = problem.limits.joint_margin_rad
    for k, ax in enumerate(axes.flat):
        if k >= n:
            ax.axis("off")
            continue
        j = int(iq[k])
        for run in runs:
            if run.data is None:
                continue
            ax.plot(run.data["t"], run.data["q"][:, k], color=run.color, lw=1.1,
                    label=run.controller if k == 0 else None)
        ax.axhline(lo[j], color="k", lw=1)
        ax.axhline(hi[j], color="k", lw=1)
        if m > 0:
            ax.axhline(lo[j] + m, color="k", ls="--", lw=0.8)
            ax.axhline(hi[j] - m, color="k", ls="--", lw=0.8)
        if problem.goal_q is not None:
            ax.axhline(problem.goal_q[j], color="0.5", ls=":", lw=0.8)
        ax.set_title(names[j] if j < len(names) else f"q[{j}]", fontsize=8)
        ax.tick_params(labelsize=7)
    for ax in axes[-1]:
        ax.set_xlabel("t (s)", fontsize=8)
    _no_data(axes[0, 0], runs)
    axes[0, 0].legend(fontsize=6)
    fig.suptitle(f"{problem.name}: joints (rad) against limits (solid), limits less {m:g} rad (dashed), "
                 "goal (dotted)", fontsize=9)
    fig.subplots_adjust(left=0.06, right=0.98, bottom=0.12 if rows == 1 else 0.08, top=0.82 if rows == 1 else 0.88,
                        wspace=0.3, hspace=0.35)
    return _save(fig, path)


_PLOTTERS = {"image": plot_image, "error": plot_error, "camera": plot_camera, "velocity": plot_velocity,
             "joints": plot_joints}


def draw_problem(problem: Problem, runs: list[RunCurves], folder: str | Path) -> dict[str, Path]:
    """Every figure of one problem into ``folder`` (``<kind>.png``); returns kind -> path."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    return {kind: _PLOTTERS[kind](problem, runs, folder / f"{kind}.png") for kind in figure_kinds(problem)}
