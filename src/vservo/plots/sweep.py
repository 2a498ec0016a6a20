"""Sweep figures: metrics against a varied key, success heatmaps for two keys, the per-problem breakdown.

The same controller styles as the comparison report (:func:`vservo.plots.style`); a numeric key whose
values span more than a decade is drawn on a log axis; tick labels print values as given (12
significant digits at most, so 2.0 never shows as 1.9999999999999998).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from matplotlib.figure import Figure

from . import save, style
from .levels import _levels, _success

# (column, y label, aggregation) of the per-parameter plots.
PLOTS = (("success", "success rate", "mean"), ("max_retreat_m", "max retreat (m), median", "median"),
         ("final_error_px", "final error (px), median", "median"),
         ("step_time_us_median", "step time (us), median", "median"))
SWEEP_DPI = 120


def fmt_value(v: Any) -> str:
    """A level as written in the spec: 2.0 -> "2", 0.1 + 0.2 -> "0.3", strings unchanged."""
    if isinstance(v, bool) or v is None:
        return str(v)
    if isinstance(v, float | np.floating):
        x = float(v)
        if not math.isfinite(x):
            return str(x)
        return f"{float(f'{x:.12g}'):g}" if abs(x) < 1e6 else f"{x:.6g}"
    return str(v)


def relative_luminance(rgb: Any) -> float:
    """WCAG 2 relative luminance of an sRGB colour (components in 0..1; alpha ignored)."""
    lin = [c / 12.92 if c <= 0.04045 else ((c + 0.055) / 1.055) ** 2.4 for c in (float(x) for x in tuple(rgb)[:3])]
    return 0.2126 * lin[0] + 0.7152 * lin[1] + 0.0722 * lin[2]


def label_color(cell_rgb: Any) -> str:
    """Black or white, whichever contrasts more with a cell of colour ``cell_rgb`` (WCAG contrast ratio)."""
    lum = relative_luminance(cell_rgb)
    return "black" if (lum + 0.05) / 0.05 >= 1.05 / (lum + 0.05) else "white"


def is_log(levels: list, numeric: bool) -> bool:
    """Log axis for positive values spanning more than a decade (a logspace in the spec)."""
    return bool(numeric and levels and min(levels) > 0 and max(levels) / min(levels) >= 10)


def _slug(key: str) -> str:
    return "".join(c if c.isalnum() else "_" for c in key)


def _prepare(df: pd.DataFrame, key: str) -> tuple[pd.DataFrame, list, bool]:
    lev, levels, numeric = _levels(df[key])
    d = df.assign(_level=lev, success=_success(df)).dropna(subset=["_level"])
    return d, levels, numeric


def _level_axis(ax: Any, levels: list, numeric: bool, axis: str = "x") -> None:
    set_ticks = ax.set_xticks if axis == "x" else ax.set_yticks
    if not numeric:
        set_ticks(range(len(levels)), [fmt_value(v) for v in levels], rotation=30 if axis == "x" else 0)
        return
    if is_log(levels, numeric):
        (ax.set_xscale if axis == "x" else ax.set_yscale)("log")
    if len(levels) <= 8:
        set_ticks([float(v) for v in levels], [fmt_value(v) for v in levels], minor=False)
        if is_log(levels, numeric):
            (ax.xaxis if axis == "x" else ax.yaxis).set_minor_formatter(lambda *_: "")


def plot_param(df: pd.DataFrame, key: str, out: Path) -> Path:
    """Success rate, retreat, final error and step time against one varied key, a line per controller."""
    d, levels, numeric = _prepare(df, key)
    fig = Figure(figsize=(4.2 * len(PLOTS), 3.4), layout="constrained")
    axes = fig.subplots(1, len(PLOTS))
    for ax, (col, label, how) in zip(axes, PLOTS, strict=True):
        for name, g in d.groupby("controller", sort=True):
            series = g.groupby("_level")[col].agg(how)
            x = series.index.to_numpy(dtype=float) if numeric else [levels.index(v) for v in series.index]
            st = style(str(name))
            ax.plot(x, series.to_numpy(dtype=float), marker=st.marker, **st.line(1.4), label=str(name))
        _level_axis(ax, levels, numeric)
        if col == "success":
            ax.set_ylim(-0.05, 1.05)
        ax.set_xlabel(key)
        ax.set_ylabel(label)
        ax.grid(True, alpha=0.3)
    axes[0].legend(fontsize="small")
    return save(fig, out / f"param-{_slug(key)}.png", dpi=SWEEP_DPI)


def _grid_axes(ax: Any, levels_x: list, levels_y: list) -> None:
    ax.set_xticks(range(len(levels_x)), [fmt_value(v) for v in levels_x], rotation=30)
    ax.set_yticks(range(len(levels_y)), [fmt_value(v) for v in levels_y])


def plot_heatmap(df: pd.DataFrame, kx: str, ky: str, out: Path) -> Path | None:
    """Success rate over two varied keys, one panel per controller (cells: the rate, printed)."""
    dx, levels_x, _ = _prepare(df, kx)
    dy, levels_y, _ = _prepare(df, ky)
    d = df.assign(_x=dx["_level"], _y=dy["_level"], success=dx["success"]).dropna(subset=["_x", "_y"])
    controllers = sorted(dict.fromkeys(d["controller"]))
    if not controllers or len(levels_x) < 2 or len(levels_y) < 2:
        return None
    fig = Figure(figsize=(4.0 * len(controllers) + 1.0, 3.6), layout="constrained")
    axes = fig.subplots(1, len(controllers), squeeze=False)[0]
    im = None
    for ax, name in zip(axes, controllers, strict=True):
        g = d[d["controller"] == name]
        grid = np.full((len(levels_y), len(levels_x)), np.nan)
        for (vx, vy), s in g.groupby(["_x", "_y"])["success"]:
            grid[levels_y.index(vy), levels_x.index(vx)] = s.mean()
        im = ax.imshow(grid, origin="lower", vmin=0.0, vmax=1.0, cmap="viridis", aspect="auto")
        _grid_axes(ax, levels_x, levels_y)
        for (iy, ix), v in np.ndenumerate(grid):
            if np.isfinite(v):
                ax.text(ix, iy, f"{v:.2f}", ha="center", va="center", fontsize=7, color=label_color(im.to_rgba(v)))
        ax.set_xlabel(kx)
        ax.set_ylabel(ky)
        ax.set_title(f"{name}: success rate", color=style(str(name)).color)
    if im is not None:
        fig.colorbar(im, ax=list(axes), shrink=0.8)
    return save(fig, out / f"heatmap-{_slug(kx)}--{_slug(ky)}.png", dpi=SWEEP_DPI)


def per_problem_table(df: pd.DataFrame, key: str) -> pd.DataFrame:
    """Per problem, controller and value of ``key``: runs, success rate, median max retreat (not pooled)."""
    d, _, _ = _prepare(df, key)
    agg = d.groupby(["problem", "controller", "_level"], sort=True).agg(
        runs=("run_key", "size"), success_rate=("success", "mean"), max_retreat_m=("max_retreat_m", "median"),
        final_error_px=("final_error_px", "median"))
    return agg.rename_axis(["problem", "controller", key])


def plot_per_problem(df: pd.DataFrame, key: str, out: Path) -> Path | None:
    """Success per problem against ``key``, one panel per controller: the breakdown pooling would hide
    (cells coloured by success rate, printed with the median max retreat in mm)."""
    d, levels, _ = _prepare(df, key)
    problems = sorted(set(d["problem"]))
    controllers = sorted(set(d["controller"]))
    if len(problems) < 2 or len(levels) < 2:
        return None
    fig = Figure(figsize=(3.2 + 2.6 * len(controllers) + 0.25 * len(levels) * len(controllers),
                          1.4 + 0.32 * len(problems)), layout="constrained")
    axes = fig.subplots(1, len(controllers), squeeze=False, sharey=True)[0]
    im = None
    for ax, name in zip(axes, controllers, strict=True):
        g = d[d["controller"] == name]
        rate = np.full((len(problems), len(levels)), np.nan)
        retreat = np.full_like(rate, np.nan)
        for (p, v), s in g.groupby(["problem", "_level"]):
            rate[problems.index(p), levels.index(v)] = s["success"].mean()
            retreat[problems.index(p), levels.index(v)] = s["max_retreat_m"].median()
        im = ax.imshow(rate, vmin=0.0, vmax=1.0, cmap="RdYlGn", aspect="auto")
        _grid_axes(ax, levels, problems)
        for (iy, ix), v in np.ndenumerate(retreat):
            if np.isfinite(v):  # a cell without a rate is blank (white)
                cell = im.to_rgba(rate[iy, ix]) if np.isfinite(rate[iy, ix]) else (1.0, 1.0, 1.0)
                ax.text(ix, iy, f"{1000 * v:.0f}", ha="center", va="center", fontsize=7, color=label_color(cell))
        ax.set_xlabel(key)
        ax.set_title(f"{name}", color=style(str(name)).color)
    if im is not None:
        fig.colorbar(im, ax=list(axes), shrink=0.8, label="success rate")
    fig.suptitle(f"per problem: success rate (colour) and median max retreat (mm, printed) against {key}",
                 fontsize=9)
    return save(fig, out / f"problems-{_slug(key)}.png", dpi=SWEEP_DPI)
