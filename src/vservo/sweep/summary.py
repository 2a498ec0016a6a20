"""``vservo sweep summary``: a table per controller and the plots a tuning study needs.

For every varied key: success rate, max retreat, final error and step time against the key, one line
per controller (a key with many distinct values, e.g. a random draw, is binned into quantiles). For
each pair of varied keys: a success-rate heatmap per controller. PNG files and a small HTML page.
"""

from __future__ import annotations

import html
import itertools
import math
from pathlib import Path

import numpy as np
import pandas as pd

from ..metrics import JOINT_TOL_RAD, MARGIN_TOL_PX, RETREAT_TOL_M
from ..trajectory import STATUSES
from .paths import slug
from .store import ERROR_STATUS, FAILED_STATUS

PENALTY_FACTOR = 2.0  # a run that did not succeed counts as PENALTY_FACTOR * t_max in time to converge
TIME_SHIFT_S = 1.0  # shift of the geometric mean of times to converge
STEP_SHIFT_US = 10.0  # shift of the geometric mean of step times
NO_METRICS = (ERROR_STATUS, FAILED_STATUS)  # statuses of runs that produced no metrics
ALL_STATUSES = (*STATUSES, *NO_METRICS)
# Plant and perception metrics (DESIGN §4) summarised per controller: (column, aggregation).
PLANT_SUMMARY = (("peak_velocity_ratio", "max"), ("peak_acceleration_ratio", "max"), ("peak_speed_m_s", "max"),
                 ("peak_angular_speed_rad_s", "max"), ("saturated_fraction", "mean"),
                 ("detection_error_px_p99", "max"), ("frames_missing", "sum"))
MAX_LEVELS = 12  # a key with more distinct values than this is binned
N_BINS = 8
MAX_HEATMAPS = 6
# (column, y label, aggregation) of the per-parameter plots.
PLOTS = (("success", "success rate", "mean"), ("max_retreat_m", "max retreat (m), median", "median"),
         ("final_error_px", "final error (px), median", "median"),
         ("step_time_us_median", "step time (us), median", "median"))


def _success(df: pd.DataFrame) -> pd.Series:
    return df["converged"].astype("boolean").fillna(False).astype(bool)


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


def _levels(values: pd.Series) -> tuple[pd.Series, list, bool]:
    """Map a parameter column to plot levels: (level per row, ordered levels, numeric axis?)."""
    present = values.dropna()
    numeric = bool(len(present)) and all(isinstance(v, int | float) and not isinstance(v, bool) for v in present)
    distinct = sorted(set(present), key=lambda v: (str(type(v)), v)) if len(present) else []
    if numeric and len(distinct) > MAX_LEVELS:
        num = pd.to_numeric(values, errors="coerce")
        bins = pd.qcut(num, q=N_BINS, duplicates="drop")
        centres = bins.map(lambda iv: float(num[(num > iv.left) & (num <= iv.right)].median())
                           if isinstance(iv, pd.Interval) else None)
        lev = sorted(set(centres.dropna()))
        return centres, lev, True
    if numeric:
        return values, distinct, True
    as_text = values.map(lambda v: None if v is None or (isinstance(v, float) and math.isnan(v)) else str(v))
    return as_text, sorted(set(as_text.dropna())), False


def param_table(df: pd.DataFrame, key: str) -> pd.DataFrame:
    """Per controller and value of ``key``: runs, success rate and the medians the plots show."""
    lev, _, _ = _levels(df[key])
    d = df.assign(_level=lev, success=_success(df)).dropna(subset=["_level"])
    agg = d.groupby(["controller", "_level"], sort=True).agg(
        runs=("run_key", "size"), success_rate=("success", "mean"), max_retreat_m=("max_retreat_m", "median"),
        final_error_px=("final_error_px", "median"), step_time_us=("step_time_us_median", "median"))
    return agg.rename_axis(["controller", key])


def _plot_param(df: pd.DataFrame, key: str, out: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    lev, levels, numeric = _levels(df[key])
    d = df.assign(_level=lev, success=_success(df)).dropna(subset=["_level"])
    fig, axes = plt.subplots(1, len(PLOTS), figsize=(4.2 * len(PLOTS), 3.4), constrained_layout=True)
    for ax, (col, label, how) in zip(axes, PLOTS, strict=True):
        for name, g in d.groupby("controller", sort=False):
            series = g.groupby("_level")[col].agg(how)
            x = series.index.to_numpy(dtype=float) if numeric else [levels.index(v) for v in series.index]
            ax.plot(x, series.to_numpy(dtype=float), marker="o", label=str(name))
        if not numeric:
            ax.set_xticks(range(len(levels)), levels, rotation=30)
        elif levels and min(levels) > 0 and max(levels) / min(levels) > 50:
            ax.set_xscale("log")
        if col == "success":
            ax.set_ylim(-0.05, 1.05)
        ax.set_xlabel(key)
        ax.set_ylabel(label)
        ax.grid(True, alpha=0.3)
    axes[0].legend(fontsize="small")
    path = out / f"param-{slug(key)}.png"
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def _plot_heatmap(df: pd.DataFrame, kx: str, ky: str, out: Path) -> Path | None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    lx, levels_x, _ = _levels(df[kx])
    ly, levels_y, _ = _levels(df[ky])
    d = df.assign(_x=lx, _y=ly, success=_success(df)).dropna(subset=["_x", "_y"])
    controllers = list(dict.fromkeys(d["controller"]))
    if not controllers or len(levels_x) < 2 or len(levels_y) < 2:
        return None
    fig, axes = plt.subplots(1, len(controllers), figsize=(4.0 * len(controllers) + 1.0, 3.6),
                             constrained_layout=True, squeeze=False)
    im = None
    for ax, name in zip(axes[0], controllers, strict=True):
        g = d[d["controller"] == name]
        grid = np.full((len(levels_y), len(levels_x)), np.nan)
        for (vx, vy), s in g.groupby(["_x", "_y"])["success"]:
            grid[levels_y.index(vy), levels_x.index(vx)] = s.mean()
        im = ax.imshow(grid, origin="lower", vmin=0.0, vmax=1.0, cmap="viridis", aspect="auto")
        ax.set_xticks(range(len(levels_x)), [_fmt(v) for v in levels_x], rotation=30)
        ax.set_yticks(range(len(levels_y)), [_fmt(v) for v in levels_y])
        for (iy, ix), v in np.ndenumerate(grid):
            if np.isfinite(v):
                ax.text(ix, iy, f"{v:.2f}", ha="center", va="center", fontsize=7,
                        color="black" if v > 0.6 else "white")
        ax.set_xlabel(kx)
        ax.set_ylabel(ky)
        ax.set_title(f"{name}: success rate")
    fig.colorbar(im, ax=axes[0].tolist(), shrink=0.8)
    path = out / f"heatmap-{slug(kx)}--{slug(ky)}.png"
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def _fmt(v: object) -> str:
    return f"{v:.3g}" if isinstance(v, float) else str(v)


def write_summary(df: pd.DataFrame, out: str | Path, title: str = "sweep") -> Path:
    """Write the tables (CSV), plots (PNG) and ``index.html`` to ``out``; return the page's path."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    keys = [k for k in df.attrs.get("varied_keys", []) if k in df.columns and df[k].nunique(dropna=True) > 1]
    table = controller_table(df)
    table.to_csv(out / "controllers.csv")
    param_plots, param_tables = [], []
    for k in keys:
        param_plots.append((k, _plot_param(df, k, out)))
        pt = param_table(df, k)
        pt.to_csv(out / f"param-{slug(k)}.csv")
        param_tables.append((k, pt))
    heatmaps = []
    for kx, ky in itertools.islice(itertools.combinations(keys, 2), MAX_HEATMAPS):
        p = _plot_heatmap(df, kx, ky, out)
        if p is not None:
            heatmaps.append(((kx, ky), p))

    versions = ", ".join(sorted(set(df["vservo_version"].dropna()))) if "vservo_version" in df else ""
    parts = [f"<!doctype html><html><head><meta charset='utf-8'><title>{html.escape(title)}</title>",
             "<style>body{font-family:sans-serif;margin:1.5em;max-width:110em}table{border-collapse:collapse;"
             "font-size:0.85em}td,th{border:1px solid #ccc;padding:2px 6px;text-align:right}"
             "img{max-width:100%;margin:0.5em 0}</style></head><body>",
             f"<h1>Sweep summary: {html.escape(title)}</h1>",
             f"<p>{len(df)} runs; problems: {html.escape(', '.join(sorted(set(df['problem']))))}; "
             f"varied: {html.escape(', '.join(keys) or 'nothing')}; vservo {html.escape(versions)}</p>",
             "<h2>Per controller</h2>", table.to_html(float_format=lambda v: f"{v:.4g}")]
    errors = df[df["status"].isin(["error", "failed"])]
    if len(errors):
        parts.append(f"<h2>Runs without metrics ({len(errors)})</h2>")
        parts.append(errors[["problem", "controller", "status", "varied", "error"]].head(50)
                     .to_html(index=False))
    for (k, p), (_, pt) in zip(param_plots, param_tables, strict=True):
        parts.append(f"<h2>Against {html.escape(k)}</h2><img src='{p.name}' alt='metrics against {html.escape(k)}'>")
        parts.append(pt.to_html(float_format=lambda v: f"{v:.4g}"))
    for (kx, ky), p in heatmaps:
        parts.append(f"<h2>Success rate: {html.escape(kx)} x {html.escape(ky)}</h2>"
                     f"<img src='{p.name}' alt='success heatmap {html.escape(kx)} x {html.escape(ky)}'>")
    parts.append("</body></html>")
    index = out / "index.html"
    index.write_text("\n".join(parts))
    return index
