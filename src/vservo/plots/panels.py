"""The report's panels, each drawn into a Figure or SubFigure (never through pyplot).

Axis limits are robust: they come from the runs that stayed bounded (a run whose status is
``diverged`` or whose peak is far beyond the others' does not set the scale); such a run is drawn
clipped, labelled "off scale", with a triangle where it leaves the axes.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import numpy as np
from matplotlib.patches import Polygon, Rectangle
from matplotlib.ticker import MaxNLocator

from .common import RETREAT_SHOWN_M, RunCurves, style

if TYPE_CHECKING:
    from ..problem import Problem

OUTLIER_FACTOR = 30.0  # a run peaking this many times above the bounded runs' median peak is off scale
TWIST_NAMES = ("v_x (m/s)", "v_y (m/s)", "v_z (m/s)", "ω_x (rad/s)", "ω_y (rad/s)", "ω_z (rad/s)")


def _runs(runs: list[RunCurves]) -> list[RunCurves]:
    return [r for r in runs if r.data is not None]


def _label(run: RunCurves, off: bool = False) -> str:
    return f"{run.controller} ({run.status}{', off scale' if off else ''})"


def robust_range(series: dict[str, np.ndarray], statuses: dict[str, str], log: bool = False,
                 floor: float = 0.0) -> tuple[float, float, set[str]]:
    """(low, high, names off scale) of the values of several runs.

    The range covers the runs that stayed bounded: a diverged run, a run with non-finite values, or
    one peaking more than OUTLIER_FACTOR times the median peak of the others is left out. ``floor``:
    the smallest half-span of a linear range (numerical noise is not blown up to fill the axes)."""
    peaks = {}
    for name, v in series.items():
        v = np.asarray(v, dtype=float)
        fin = v[np.isfinite(v)]
        if log:
            fin = fin[fin > 0]
        peaks[name] = float(np.max(np.abs(fin))) if fin.size else np.nan
    calm = [n for n in series if statuses.get(n) != "diverged" and np.isfinite(peaks[n])]
    if len(calm) >= 2:
        ref = float(np.median([peaks[n] for n in calm]))
        if ref > 0:
            calm = [n for n in calm if peaks[n] <= OUTLIER_FACTOR * ref]
    if not calm:  # every run diverged: show them as they are
        calm = [n for n in series if np.isfinite(peaks[n])]
    vals = [np.asarray(series[n], dtype=float) for n in calm]
    vals = [v[np.isfinite(v) & ((v > 0) if log else True)] for v in vals]
    vals = [v for v in vals if v.size]
    if not vals:
        return (1e-3, 1.0, set()) if log else (-1.0, 1.0, set())
    lo, hi = float(min(v.min() for v in vals)), float(max(v.max() for v in vals))
    if log:
        lo, hi = max(lo, hi * 1e-8) / 1.6, hi * 1.6
        return lo, hi, _outside(series, set(series) - set(calm), lo, hi)
    pad = 0.08 * (hi - lo) if hi > lo else max(abs(hi) * 0.1, 1e-3)
    lo, hi = lo - pad, hi + pad
    if hi - lo < 2 * floor:
        mid = (hi + lo) / 2
        lo, hi = mid - floor, mid + floor
    return lo, hi, _outside(series, set(series) - set(calm), lo, hi)


def _outside(series: dict[str, np.ndarray], names: set[str], lo: float, hi: float) -> set[str]:
    """The runs among ``names`` that actually leave [lo, hi] (only those are drawn as off scale)."""
    out = set()
    for n in names:
        v = np.asarray(series[n], dtype=float)
        if (~np.isfinite(v)).any() or (v[np.isfinite(v)] < lo).any() or (v[np.isfinite(v)] > hi).any():
            out.add(n)
    return out


def _mark_exit(ax: Any, t: np.ndarray, y: np.ndarray, lo: float, hi: float, color: str) -> None:
    """A triangle where an off-scale curve first leaves [lo, hi]."""
    out = np.flatnonzero((y > hi) | (y < lo) | ~np.isfinite(y))
    if out.size:
        i = int(out[0])
        up = not (np.isfinite(y[i]) and y[i] < lo)
        ax.plot([t[i]], [hi if up else lo], marker="^" if up else "v", color=color, ms=8, clip_on=False, zorder=5)


def _legend(container: Any, ax: Any, **kw: Any) -> None:
    h, labels = ax.get_legend_handles_labels()
    if h:
        ax.legend(h, labels, fontsize=7, **kw)


def _no_data(ax: Any, runs: list[RunCurves]) -> None:
    if not _runs(runs):
        ax.text(0.5, 0.5, "no trajectory (every run failed to start)", ha="center", va="center",
                transform=ax.transAxes)


# --- image plane ---------------------------------------------------------------------------------
def draw_image(fig: Any, problem: Problem, runs: list[RunCurves]) -> None:
    """Feature paths in the image plane with start, goal, the image border and the margin band."""
    ax = fig.add_subplot(1, 1, 1)
    cam, margin = problem.camera, problem.limits.image_margin_px
    w, h = cam.width, cam.height
    if margin > 0:
        band = Polygon([(0, 0), (w, 0), (w, h), (0, h), (0, 0), (margin, margin), (margin, h - margin),
                        (w - margin, h - margin), (w - margin, margin), (margin, margin)], closed=True,
                       facecolor="0.88", edgecolor="none", label=f"margin band ({margin:g} px)")
        ax.add_patch(band)
    ax.add_patch(Rectangle((0, 0), w, h, fill=False, color="k", lw=1.2))
    for run in runs:
        st = style(run.controller)
        if run.data is None:
            ax.plot([], [], **st.line(), label=_label(run) + ": no data")
            continue
        px = run.data["pixels"]
        for j in range(px.shape[1]):
            ax.plot(px[:, j, 0], px[:, j, 1], **st.line(), label=_label(run) if j == 0 else None)
        ax.plot(px[-1, :, 0], px[-1, :, 1], st.marker, color=st.color, ms=5)
    start = cam.to_pixels(cam.project(problem.start_pose, problem.target_points).xy)
    ax.plot(start[:, 0], start[:, 1], "o", mfc="none", mec="k", ms=8, label="start")
    ax.plot(problem.goal_pixels[:, 0], problem.goal_pixels[:, 1], "x", color="k", ms=9, mew=2, label="goal")
    ax.set_xlim(-0.08 * w, 1.08 * w)
    ax.set_ylim(1.08 * h, -0.08 * h)  # image v axis points down
    ax.set_aspect("equal")
    ax.set_xlabel("u (px)")
    ax.set_ylabel("v (px)")
    ax.set_title(f"{problem.name}: feature paths (marker: where each run ended)", fontsize=9)
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    fig.subplots_adjust(left=0.09, right=0.7, bottom=0.1, top=0.93)


# --- error ---------------------------------------------------------------------------------------
def _max_error(run: RunCurves) -> np.ndarray:
    e = np.asarray(run.data["error_px"], dtype=float)  # type: ignore[index]
    # a state with every feature behind the camera (the last of a lost run) has no error to plot
    err = np.max(np.where(np.isnan(e), -np.inf, e), axis=1)
    err[~np.isfinite(err)] = np.nan
    return np.maximum(err, 1e-3)


def draw_error(fig: Any, problem: Problem, runs: list[RunCurves]) -> None:
    """Largest feature error (px, log scale) against time, with the convergence tolerance."""
    ax = fig.add_subplot(1, 1, 1)
    good = _runs(runs)
    series = {r.controller: _max_error(r) for r in good}
    lo, hi, off = robust_range(series, {r.controller: r.status for r in good}, log=True)
    lo = min(lo, problem.sim.tol_px / 2)
    for run in good:
        st = style(run.controller)
        y = series[run.controller]
        ax.plot(run.data["t"], y, **st.line(), label=_label(run, run.controller in off))  # type: ignore[index]
        if run.controller in off:
            _mark_exit(ax, run.data["t"], y, lo, hi, st.color)  # type: ignore[index]
    ax.axhline(problem.sim.tol_px, color="k", ls=":", lw=1, label=f"tolerance {problem.sim.tol_px:g} px")
    ax.set_yscale("log")
    ax.set_ylim(lo, hi)
    ax.set_xlabel("t (s)")
    ax.set_ylabel("max feature error (px)")
    ax.set_title(f"{problem.name}: feature error", fontsize=9)
    _no_data(ax, runs)
    _legend(fig, ax)
    fig.subplots_adjust(left=0.13, right=0.97, bottom=0.14, top=0.9)


# --- camera path and retreat ---------------------------------------------------------------------
def shows_retreat(runs: list[RunCurves]) -> bool:
    """Whether any run retreated (the retreat panel is left out otherwise)."""
    for r in _runs(runs):
        v = np.asarray(r.data["retreat_m"], dtype=float) if r.data is not None else np.zeros(0)
        if v.size and np.nanmax(v, initial=0.0) > RETREAT_SHOWN_M:
            return True
    return False


def frustum_lines(problem: Problem, oMc: np.ndarray, depth: float) -> np.ndarray:
    """(8, 2, 3) segments of the camera's viewing pyramid (apex to corners, then the image rectangle)."""
    cam = problem.camera
    corners = np.array([[0, 0], [cam.width, 0], [cam.width, cam.height], [0, cam.height]], dtype=float)
    xy = np.column_stack([(corners[:, 0] - cam.cx) / cam.fx, (corners[:, 1] - cam.cy) / cam.fy])
    pts_c = np.column_stack([xy * depth, np.full(4, depth)])
    pts = pts_c @ oMc[:3, :3].T + oMc[:3, 3]
    apex = oMc[:3, 3]
    segs = [(apex, p) for p in pts] + [(pts[i], pts[(i + 1) % 4]) for i in range(4)]
    return np.array(segs)


def draw_path3d(ax: Any, problem: Problem, runs: list[RunCurves]) -> None:
    """The camera's 3D path, zoomed to the paths (equal axis scales), with the start and goal cameras
    (viewing pyramids) and the target, or an arrow towards the target when it lies far outside."""
    pts = problem.target_points
    s, g = problem.start_pose.homogeneous, problem.goal_pose.homogeneous
    centre = pts.mean(axis=0)
    scale = max(float(np.linalg.norm(s[:3, 3] - centre)), float(np.linalg.norm(g[:3, 3] - centre)), 1e-3)
    radius = 2.5 * scale  # a camera that runs away (the classic law at 180 deg) would squash the view
    paths = []
    for run in _runs(runs):
        c = np.asarray(run.data["camera_position"], dtype=float).copy()  # type: ignore[index]
        away = np.linalg.norm(c - centre, axis=1) > radius
        c[away] = np.nan
        paths.append((run, c, bool(away.any())))
    focus = np.vstack([s[None, :3, 3], g[None, :3, 3]] + [c[np.isfinite(c).all(axis=1)] for _, c, _ in paths])
    mid = (focus.max(axis=0) + focus.min(axis=0)) / 2
    half = max(float((focus.max(axis=0) - focus.min(axis=0)).max()) / 2 * 1.15, 0.08 * scale)
    lo_t, hi_t = pts.min(axis=0), pts.max(axis=0)
    with_target = bool(np.all(lo_t >= mid - 2.0 * half) and np.all(hi_t <= mid + 2.0 * half))
    if with_target:  # near enough: widen the view to hold it
        allp = np.vstack([focus, pts])
        mid = (allp.max(axis=0) + allp.min(axis=0)) / 2
        half = max(half, float((allp.max(axis=0) - allp.min(axis=0)).max()) / 2 * 1.1)
        ax.plot(*np.vstack([pts, pts[:1]]).T, color="k", lw=1.5, label="target")
    else:
        d = centre - mid
        dist = float(np.linalg.norm(d))
        arrow = d / dist * 0.8 * half
        ax.quiver(*mid, *arrow, color="k", lw=1.2, arrow_length_ratio=0.2)
        ax.text(*(mid + arrow * 1.1), f"target ({dist:.2g} m)", fontsize=7)
        ax.plot([], [], color="k", lw=1.2, label="towards the target")
    for m, color, label in ((s, "0.55", "start camera"), (g, "k", "goal camera")):
        for k, seg in enumerate(frustum_lines(problem, m, 0.35 * half)):
            ax.plot(*seg.T, color=color, lw=0.8, label=label if k == 0 else None)
    for run, c, away in paths:
        st = style(run.controller)
        ax.plot(c[:, 0], c[:, 1], c[:, 2], **st.line(1.5), label=run.controller + (" (leaves view)" if away else ""))
        fin = c[np.isfinite(c).all(axis=1)]
        if len(fin):
            ax.plot(*fin[-1], st.marker, color=st.color, ms=5)
    ax.set_xlim(mid[0] - half, mid[0] + half)
    ax.set_ylim(mid[1] - half, mid[1] + half)
    ax.set_zlim(mid[2] - half, mid[2] + half)
    ax.set_box_aspect((1, 1, 1))
    for axis, name in ((ax.xaxis, "x"), (ax.yaxis, "y"), (ax.zaxis, "z")):
        axis.set_major_locator(MaxNLocator(4))
        axis.set_label_text(f"{name} (m)", fontsize=8)
    ax.tick_params(labelsize=7, pad=1)
    ax.set_title("camera path (world frame, equal scales)", fontsize=9)
    ax.legend(fontsize=6, loc="upper left", bbox_to_anchor=(0.0, 1.0))


def draw_retreat(ax: Any, problem: Problem, runs: list[RunCurves]) -> None:
    """Camera retreat against time with its bound."""
    good = _runs(runs)
    series = {r.controller: np.asarray(r.data["retreat_m"], dtype=float) for r in good}  # type: ignore[index]
    _, hi, off = robust_range(series, {r.controller: r.status for r in good})
    bound = problem.limits.retreat_max_m
    if np.isfinite(bound):
        ax.axhline(bound, color="k", ls="--", lw=1, label=f"bound {bound:g} m")
        hi = max(hi, 1.25 * bound)
    for run in good:
        st = style(run.controller)
        y = series[run.controller]
        ax.plot(run.data["t"], y, **st.line(), label=_label(run, run.controller in off))  # type: ignore[index]
        if run.controller in off:
            _mark_exit(ax, run.data["t"], y, -np.inf, hi, st.color)  # type: ignore[index]
    ax.set_ylim(0.0, hi)
    ax.set_xlabel("t (s)")
    ax.set_ylabel("retreat (m)")
    ax.set_title("camera retreat along the optical axis", fontsize=9)
    _legend(None, ax)


def draw_camera(fig: Any, problem: Problem, runs: list[RunCurves]) -> None:
    """The camera's 3D path and, when some run retreats, its retreat against time."""
    import mpl_toolkits.mplot3d  # noqa: F401 (registers the 3d projection)

    retreat = shows_retreat(runs)
    ax3 = fig.add_subplot(1, 2 if retreat else 1, 1, projection="3d")
    draw_path3d(ax3, problem, runs)
    if retreat:
        draw_retreat(fig.add_subplot(1, 2, 2), problem, runs)
        fig.subplots_adjust(left=0.0, right=0.97, bottom=0.12, top=0.88, wspace=0.12)
    else:
        fig.subplots_adjust(left=0.0, right=1.0, bottom=0.03, top=0.9)
        ax3.set_title("camera path (world frame, equal scales); no run retreated", fontsize=9)
    fig.suptitle(problem.name, fontsize=10)


# --- velocity ------------------------------------------------------------------------------------
def draw_velocity(fig: Any, problem: Problem, runs: list[RunCurves]) -> None:
    """The six components of the camera twist (camera frame) against time."""
    axes = fig.subplots(2, 3, sharex=True)
    good = [r for r in _runs(runs) if len(r.data["twist"])]  # type: ignore[index]
    statuses = {r.controller: r.status for r in good}
    offs: set[str] = set()
    every = {r.controller: np.asarray(r.data["twist"], dtype=float) for r in good}  # type: ignore[index]
    _, top, _ = robust_range({n: np.abs(v).max(axis=1) for n, v in every.items()}, statuses)
    for i, ax in enumerate(axes.flat):
        series = {n: v[:, i] for n, v in every.items()}
        lo, hi, off = robust_range(series, statuses, floor=0.05 * top if good else 0.0)
        offs |= off
        for run in good:
            st = style(run.controller)
            t = run.data["t"][: len(series[run.controller])]  # type: ignore[index]
            ax.plot(t, series[run.controller], **st.line(1.1))
            if run.controller in off:
                _mark_exit(ax, t, series[run.controller], lo, hi, st.color)
        ax.set_ylim(lo, hi)
        ax.set_title(TWIST_NAMES[i], fontsize=9)
        ax.tick_params(labelsize=7)
        ax.axhline(0.0, color="0.7", lw=0.6)
    for ax in axes[1]:
        ax.set_xlabel("t (s)", fontsize=8)
    _no_data(axes[0, 0], runs)
    handles = [axes[0, 0].plot([], [], **style(r.controller).line())[0] for r in good]
    if handles:
        fig.legend(handles, [_label(r, r.controller in offs) for r in good], fontsize=7, loc="upper right",
                   ncol=min(3, len(handles)))
    fig.suptitle(f"{problem.name}: camera twist (camera frame)", fontsize=10, x=0.02, ha="left")
    fig.subplots_adjust(left=0.07, right=0.98, bottom=0.1, top=0.82, wspace=0.3, hspace=0.35)


# --- joints --------------------------------------------------------------------------------------
def _joint_grid(problem: Problem) -> tuple[int, int, int]:
    n = len(problem.robot.bounded_joints[0])
    cols = min(4, max(n, 1))
    return n, cols, int(np.ceil(n / cols))


def joint_view(used_lo: float, used_hi: float, limits: list[float]) -> tuple[float, float]:
    """Axis range of one joint: the range used, padded, stretched to a limit line that lies close by."""
    span = max(used_hi - used_lo, 0.05)
    pad = 0.15 * span
    lo, hi = used_lo - pad, used_hi + pad
    for v in limits:
        if used_lo - span <= v <= used_hi + span:  # near enough to read against the curve
            lo, hi = min(lo, v - 0.3 * pad), max(hi, v + 0.3 * pad)
    return lo, hi


def draw_joints(fig: Any, problem: Problem, runs: list[RunCurves]) -> None:
    """Each bounded joint zoomed to the range used, with its limits (solid, shaded beyond), the limits
    less the margin (dashed) and the goal (dotted); a limit out of view is named at the axis edge."""
    robot = problem.robot
    iq, _ = robot.bounded_joints
    names = robot.joint_names()
    n, cols, rows = _joint_grid(problem)
    axes = np.atleast_1d(fig.subplots(rows, cols, sharex=True, squeeze=False)).reshape(rows, cols)
    lower, upper = robot.position_lower, robot.position_upper
    m = problem.limits.joint_margin_rad
    good = _runs(runs)
    for k, ax in enumerate(axes.flat):
        if k >= n:
            ax.axis("off")
            continue
        j = int(iq[k])
        qs = [np.asarray(r.data["q"], dtype=float)[:, k] for r in good]  # type: ignore[index]
        qs_fin = np.concatenate([q[np.isfinite(q)] for q in qs] + [np.array([problem.q0[j]])])
        if problem.goal_q is not None:
            qs_fin = np.append(qs_fin, problem.goal_q[j])
        lims = [lower[j], upper[j]] + ([lower[j] + m, upper[j] - m] if m > 0 else [])
        lo, hi = joint_view(float(qs_fin.min()), float(qs_fin.max()), lims)
        for run, q in zip(good, qs, strict=True):
            ax.plot(run.data["t"], q, **style(run.controller).line(1.3), zorder=3)  # type: ignore[index]
        ax.axhspan(upper[j], max(hi, upper[j]), color="#f4c7c3", lw=0)
        ax.axhspan(min(lo, lower[j]), lower[j], color="#f4c7c3", lw=0)
        for v, ls in ((lower[j], "-"), (upper[j], "-")) + (((lower[j] + m, "--"), (upper[j] - m, "--")) if m > 0
                                                            else ()):
            ax.axhline(v, color="k", lw=1 if ls == "-" else 0.8, ls=ls, zorder=1)
        if problem.goal_q is not None:
            ax.axhline(problem.goal_q[j], color="0.45", ls=":", lw=0.9)
        if upper[j] > hi:
            ax.text(0.99, 0.97, f"limit {upper[j]:.2f} ↑", transform=ax.transAxes, ha="right", va="top", fontsize=6,
                    color="0.3")
        if lower[j] < lo:
            ax.text(0.99, 0.03, f"limit {lower[j]:.2f} ↓", transform=ax.transAxes, ha="right", va="bottom",
                    fontsize=6, color="0.3")
        ax.set_ylim(lo, hi)
        ax.set_title(names[j] if j < len(names) else f"q[{j}]", fontsize=8)
        ax.tick_params(labelsize=7)
    for ax in axes[-1]:
        ax.set_xlabel("t (s)", fontsize=8)
    _no_data(axes[0, 0], runs)
    handles = [axes[0, 0].plot([], [], **style(r.controller).line())[0] for r in good]
    if handles:
        fig.legend(handles, [_label(r) for r in good], fontsize=7, loc="lower center", ncol=min(5, len(handles)),
                   frameon=False)
    fig.suptitle(f"{problem.name}: joints (rad), zoomed to the range used: limits (solid, red beyond), "
                 f"limits less {m:g} rad (dashed), goal (dotted)", fontsize=8, x=0.01, ha="left", y=0.995)
    top = 1 - 0.75 / (2.2 * rows + 1.3)
    fig.subplots_adjust(left=0.07, right=0.98, bottom=0.9 / (2.2 * rows + 1.3), top=top, wspace=0.3,
                        hspace=0.45)


def _size_joints(problem: Problem, runs: Any) -> tuple[float, float]:
    _, cols, rows = _joint_grid(problem)
    return (2.6 * cols + 0.4, 2.2 * rows + 1.3)


DRAW: dict[str, Callable[[Any, Problem, list[RunCurves]], None]] = {
    "image": draw_image, "error": draw_error, "camera": draw_camera, "velocity": draw_velocity,
    "joints": draw_joints}
FIGSIZE: dict[str, Callable[[Problem, Any], tuple[float, float]]] = {
    "image": lambda p, r: (7.6, 4.8), "error": lambda p, r: (6.4, 4.0),
    "camera": lambda p, r: (9.6, 4.4) if shows_retreat(list(r)) else (5.6, 4.8),
    "velocity": lambda p, r: (9.6, 5.0), "joints": _size_joints}
