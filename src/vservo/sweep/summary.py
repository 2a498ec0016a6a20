"""``vservo sweep summary``: a table per controller and the plots a tuning study needs.

For every varied key: success rate, max retreat, final error and step time against the key, one line
per controller (a key with many distinct values, e.g. a random draw, is binned into quantiles), and the
same per problem (never pooled away). For each pair of varied keys: a success-rate heatmap per
controller. PNG files (drawn by :mod:`vservo.plots.sweep`, the report's controller styles) and a small
HTML page titled with the sweep's name.
"""

from __future__ import annotations

import itertools
import math
from pathlib import Path

import numpy as np
import pandas as pd

from ..metrics import JOINT_TOL_RAD, MARGIN_TOL_PX, RETREAT_TOL_M
from ..outputs import slug
from ..plots.levels import _levels, _success
from ..safety import atomic_path, atomic_write_text
from ..trajectory import STATUSES
from .store import ERROR_STATUS, FAILED_STATUS

PENALTY_FACTOR = 2.0  # a run that did not succeed counts as PENALTY_FACTOR * t_max in time to converge
TIME_SHIFT_S = 1.0  # shift of the geometric mean of times to converge
STEP_SHIFT_US = 10.0  # shift of the geometric mean of step times
NO_METRICS = (ERROR_STATUS, FAILED_STATUS)  # statuses of runs that produced no metrics
ALL_STATUSES = (*STATUSES, *NO_METRICS)
# Plant and perception metrics (docs/metrics.md) summarised per controller: (column, aggregation).
PLANT_SUMMARY = (("peak_velocity_ratio", "max"), ("peak_acceleration_ratio", "max"), ("peak_speed_m_s", "max"),
                 ("peak_angular_speed_rad_s", "max"), ("saturated_fraction", "mean"),
                 ("detection_error_px_p99", "max"), ("frames_missing", "sum"), ("peak_jerk_ratio", "max"),
                 ("peak_cartesian_ratio", "max"), ("clipped_fraction", "mean"), ("max_clip_excess", "max"))
#: a commanded ratio above 1 by more than this counts as asking beyond the limit (the projection's margin is 1e-6)
RATIO_TOL = 1e-6
MAX_HEATMAPS = 6


def shifted_geometric_mean(values: list[float] | np.ndarray, shift: float) -> float:
    """exp(mean(log(x + shift))) - shift: a mean of ratios that small values cannot dominate."""
    x = np.asarray(values, dtype=float)
    if x.size == 0:
        return math.nan
    return float(np.exp(np.mean(np.log(x + shift))) - shift)


def penalised_times(df: pd.DataFrame) -> pd.Series:
    """Time to converge of each successful run, else ``PENALTY_FACTOR`` x its problem's t_max."""
    t = _col(df, "time_to_converge_s")
    return t.where(_success(df) & t.notna(), PENALTY_FACTOR * _col(df, "t_max")).astype(float)


def violation_flags(df: pd.DataFrame) -> pd.DataFrame:
    """Per run: which [limits] bounds it violated beyond the metrics contract's numerical tolerances."""
    def over(col: str, tol: float) -> pd.Series:
        return _col(df, col).fillna(0.0) > tol

    return pd.DataFrame({"visibility": over("visibility_violation_px", MARGIN_TOL_PX),
                         "retreat": over("retreat_violation_m", RETREAT_TOL_M),
                         "joints": over("joint_limit_violation_rad", JOINT_TOL_RAD)}, index=df.index)


# What "kept by the controller" asks of a run (kept_by_controller, hard_limits_kept).
KEPT_BAD_STATUSES = ("actuator_fault", "joint_limit", *NO_METRICS)
KEPT_RATIOS = ("peak_velocity_ratio", "peak_acceleration_ratio", "peak_jerk_ratio", "peak_cartesian_ratio")
KEPT_ZERO = ("clipped_fraction", "saturated_fraction")


def kept_by_controller(df: pd.DataFrame) -> pd.Series:
    """Per run: the controller itself kept every hard limit of the robot: no command beyond a velocity,
    acceleration, jerk or Cartesian limit, none the plant had to repair (clipped or scaled), no actuator fault
    and no joint past its position limit. Where the plant repaired a command, the bound held only thanks to it."""
    ok = ~df["status"].isin(KEPT_BAD_STATUSES)
    for col in KEPT_RATIOS:
        ok &= _col(df, col).fillna(0.0) <= 1.0 + RATIO_TOL
    for col in KEPT_ZERO:
        ok &= _col(df, col).fillna(0.0) == 0.0
    return ok


def hard_limits_kept(rec: dict) -> bool:
    """:func:`kept_by_controller` for one run's record (a missing metric counts as kept, as there)."""
    def num(key: str) -> float:
        v = rec.get(key)
        return 0.0 if v is None or (isinstance(v, float) and math.isnan(v)) else float(v)

    return (rec.get("status") not in KEPT_BAD_STATUSES and all(num(k) <= 1.0 + RATIO_TOL for k in KEPT_RATIOS)
            and all(num(k) == 0.0 for k in KEPT_ZERO))


def _col(g: pd.DataFrame, name: str) -> pd.Series:
    return pd.to_numeric(g[name], errors="coerce") if name in g else pd.Series(math.nan, index=g.index)


def controller_table(df: pd.DataFrame, controllers: list[str] | None = None,
                     step_column: str = "step_time_us_median") -> pd.DataFrame:
    """One row per controller (in ``controllers`` order, else sorted by name), from the results table.

    Runs, successes (converged with every [limits] bound respected) and the success rate, status
    counts (``n_<status>``), runs violating each bound, medians and extremes of the main metrics, and
    qpbenchmark's statistics: the shifted geometric mean of the time to converge over all runs (a run
    that did not succeed counts as ``PENALTY_FACTOR`` x its t_max) and of the per-run median step time
    (``step_column``), each also divided by the best controller's (``*_norm``, 1.00 = best).
    """
    names = list(controllers) if controllers is not None else sorted(set(df["controller"]))
    rows = []
    for name in names:
        g = df[df["controller"] == name]
        ok = _success(g)
        v = violation_flags(g)
        counts = g["status"].value_counts()
        times = penalised_times(g).dropna()
        ran = g[~g["status"].isin(NO_METRICS) & (_col(g, "steps").fillna(0) > 0)]
        steps = _col(ran, step_column).dropna()
        row = {
            "controller": name, "runs": len(g), "success": int(ok.sum()),
            "success_rate": float(ok.mean()) if len(g) else math.nan,
            "statuses": ", ".join(f"{s} {n}" for s, n in counts.items()),
            **{f"n_{s}": int(counts.get(s, 0)) for s in dict.fromkeys([*ALL_STATUSES, *counts.index])},
            "visibility_violations": int(v["visibility"].sum()), "retreat_violations": int(v["retreat"].sum()),
            "joint_violations": int(v["joints"].sum()),
            "final_error_px_median": _col(g, "final_error_px").median(),
            "max_retreat_m_median": _col(g, "max_retreat_m").median(),
            "max_retreat_m_max": _col(g, "max_retreat_m").max(),
            "min_image_margin_px_min": _col(g, "min_image_margin_px").min(),
            "time_to_converge_s_median": _col(g, "time_to_converge_s").median(),
            "step_time_us_median": steps.median() if len(steps) else math.nan,
            "step_time_us_p99_max": _col(g, "step_time_us_p99").max(),
            "wall_time_s_median": _col(g, "wall_time_s").median(),
            "sgm_time_s": shifted_geometric_mean(times.to_numpy(), TIME_SHIFT_S) if len(times) else math.nan,
            "sgm_step_us": shifted_geometric_mean(steps.to_numpy(), STEP_SHIFT_US) if len(steps) else math.nan,
        }
        row["kept_by_controller"] = int(kept_by_controller(g).sum())
        for col, how in PLANT_SUMMARY:
            series = _col(g, col).dropna()
            row[f"{col}_{how}"] = getattr(series, how)() if len(series) else math.nan
        rows.append(row)
    table = pd.DataFrame(rows)
    if table.empty:
        return table
    for key in ("sgm_time_s", "sgm_step_us"):
        finite = table[key][np.isfinite(table[key].astype(float))]
        best = finite.min() if len(finite) else math.nan
        table[key + "_norm"] = table[key] / best if best > 0 else math.nan
    return table.set_index("controller")


def param_table(df: pd.DataFrame, key: str) -> pd.DataFrame:
    """Per controller and value of ``key``: runs, success rate and the medians the plots show."""
    lev, _, _ = _levels(df[key])
    d = df.assign(_level=lev, success=_success(df)).dropna(subset=["_level"])
    agg = d.groupby(["controller", "_level"], sort=True).agg(
        runs=("run_key", "size"), success_rate=("success", "mean"), max_retreat_m=("max_retreat_m", "median"),
        final_error_px=("final_error_px", "median"), step_time_us=("step_time_us_median", "median"))
    return agg.rename_axis(["controller", key])


def _shown_index(frame: pd.DataFrame) -> pd.DataFrame:
    """The table with its index levels printed as given in the spec (fmt_value), for the page."""
    from ..plots.sweep import fmt_value

    if isinstance(frame.index, pd.MultiIndex):
        return frame.set_axis(pd.MultiIndex.from_tuples([tuple(fmt_value(v) for v in t) for t in frame.index],
                                                        names=frame.index.names))
    return frame.set_axis(pd.Index([fmt_value(v) for v in frame.index], name=frame.index.name))


def _write_csv(frame: pd.DataFrame, path: Path) -> None:
    with atomic_path(path) as tmp:  # a reader never sees half a table
        frame.to_csv(tmp)


def write_summary(df: pd.DataFrame, out: str | Path, title: str = "sweep") -> Path:
    """Write the tables (CSV), plots (PNG) and ``index.html`` to ``out``; return the page's path.

    The page is titled with the sweep's name (from the results); ``title`` (e.g. the results file's
    name) is used only when the results carry none."""
    from ..plots.sweep import per_problem_table, plot_heatmap, plot_param, plot_per_problem
    from .page import render_page

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    keys = [k for k in df.attrs.get("varied_keys", []) if k in df.columns and df[k].nunique(dropna=True) > 1]
    table = controller_table(df)
    _write_csv(table, out / "controllers.csv")
    param_plots, param_tables = [], []
    for k in keys:
        param_plots.append((k, plot_param(df, k, out)))
        pt = param_table(df, k)
        _write_csv(pt, out / f"param-{slug(k)}.csv")
        param_tables.append((k, pt))
    heatmaps = []
    for kx, ky in itertools.islice(itertools.combinations(keys, 2), MAX_HEATMAPS):
        p = plot_heatmap(df, kx, ky, out)
        if p is not None:
            heatmaps.append(((kx, ky), p))

    per_problem = []
    for k in keys:
        p = plot_per_problem(df, k, out)
        if p is not None:
            pp = per_problem_table(df, k)
            _write_csv(pp, out / f"problems-{slug(k)}.csv")
            per_problem.append((k, p, pp))
    names = sorted(set(df["sweep"].dropna().astype(str))) if "sweep" in df else []
    page_title = ", ".join(names) if names else title
    text = render_page(page_title, df, keys, table,
                       [(k, p, _shown_index(pt), f"param-{slug(k)}.csv")
                        for (k, p), (_, pt) in zip(param_plots, param_tables, strict=True)],
                       heatmaps, [(k, p, _shown_index(pp), f"problems-{slug(k)}.csv") for k, p, pp in per_problem])
    index = out / "index.html"
    atomic_write_text(index, text)
    return index
