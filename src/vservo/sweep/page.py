"""The sweep summary's HTML page: grouped tables with readable headers and units, the plots, and the
raw tables (every column, as computed) as CSV downloads beside the page.

The page fits a 1400 px screen: the per-controller numbers are split into two grouped tables (outcome;
cost, plant and perception) instead of one row of forty snake_case columns, and every image scales
down to the page's width.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from html import escape
from pathlib import Path
from typing import Any

import pandas as pd

from ..trajectory import STATUSES

CSS = """
body { font-family: system-ui, -apple-system, "Segoe UI", sans-serif; margin: 1.5em auto; max-width: 1400px;
       padding: 0 1em; color: #222; }
h1 { font-size: 1.6em; } h2 { border-bottom: 1px solid #ccc; margin-top: 1.8em; font-size: 1.25em; }
div.table { max-width: 100%; overflow-x: auto; }
table { border-collapse: collapse; margin: 0.5em 0; font-size: 0.8em; }
th, td { border: 1px solid #ccc; padding: 2px 6px; text-align: right; }
thead th { background: #f0f0f0; vertical-align: bottom; }
thead th.group { background: #e4e8ee; text-align: center; }
tbody th { text-align: left; font-weight: 600; background: #fafafa; }
td.text { text-align: left; max-width: 40em; }
img { display: block; max-width: 100%; height: auto; margin: 0.5em 0; }
p.note, p.download { font-size: 0.85em; color: #555; max-width: 75em; }
"""


@dataclass(frozen=True)
class Col:
    """A column of a page table: group label ("" for none), header with unit, source column, formatter."""

    group: str
    header: str
    source: str
    fmt: Callable[[Any], str]


def number(v: Any) -> str:
    """Four significant digits; '—' for missing."""
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "—"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, int):
        return str(v)
    try:
        x = float(v)
    except (TypeError, ValueError):
        return str(v)
    if math.isnan(x):
        return "—"
    return str(int(x)) if x.is_integer() and abs(x) < 1e6 else f"{x:.4g}"


def percent(v: Any) -> str:
    """A fraction as a percentage with one decimal; '—' for missing."""
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "—"
    return f"{100.0 * float(v):.1f}"


def count(v: Any) -> str:
    """An integer count; '—' for missing."""
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "—"
    return str(int(v))


def _has_values(frame: pd.DataFrame, col: Col) -> bool:
    return col.source in frame and bool(pd.to_numeric(frame[col.source], errors="coerce").notna().any())


def table_html(frame: pd.DataFrame, index_header: Sequence[str], cols: Sequence[Col]) -> str:
    """A table with a row of group labels over its columns; the index levels as row headers."""
    present = [c for c in cols if c.source in frame]
    groups: list[tuple[str, int]] = []
    for c in present:
        if groups and groups[-1][0] == c.group and c.group:
            groups[-1] = (c.group, groups[-1][1] + 1)
        else:
            groups.append((c.group, 1))
    grouped = any(g for g, _ in groups)
    span = ' rowspan="2"' if grouped else ""
    top = [f"<th{span}>{escape(h)}</th>" for h in index_header]
    below = []
    i = 0
    for label, n in groups:
        if label:
            top.append(f'<th class="group" colspan="{n}">{escape(label)}</th>')
            below += [f"<th>{escape(c.header)}</th>" for c in present[i:i + n]]
        else:
            top += [f"<th{span}>{escape(c.header)}</th>" for c in present[i:i + n]]
        i += n
    head = f"<tr>{''.join(top)}</tr>" + (f"<tr>{''.join(below)}</tr>" if grouped else "")
    rows = []
    firsts = [k[0] if isinstance(k, tuple) else k for k in frame.index]
    for i, (key, row) in enumerate(frame.iterrows()):
        keys = key if isinstance(key, tuple) else (key,)
        cells = "".join(f"<th>{escape(str(k))}</th>" for k in keys[1:])
        if len(keys) > 1 and i and firsts[i - 1] == firsts[i]:
            pass  # spanned by the first row of its run of equal values
        else:
            n = 1
            while len(keys) > 1 and i + n < len(firsts) and firsts[i + n] == firsts[i]:
                n += 1
            cells = (f'<th rowspan="{n}">' if n > 1 else "<th>") + f"{escape(str(keys[0]))}</th>" + cells
        cells += "".join(f"<td>{escape(c.fmt(row[c.source]))}</td>" for c in present)
        rows.append(f"<tr>{cells}</tr>")
    return (f'<div class="table"><table><thead>{head}</thead><tbody>\n' + "\n".join(rows)
            + "\n</tbody></table></div>")


def outcome_columns(table: pd.DataFrame) -> list[Col]:
    """Per controller: runs and successes, how the runs ended, bounds violated, convergence, final state."""
    statuses = [s for s in dict.fromkeys([*STATUSES, *(c[2:] for c in table.columns if c.startswith("n_"))])
                if f"n_{s}" in table and (pd.to_numeric(table[f"n_{s}"], errors="coerce").fillna(0) > 0).any()]
    return [Col("runs", "runs", "runs", count), Col("runs", "succeeded", "success", count),
            Col("runs", "success rate (%)", "success_rate", percent),
            *(Col("how the runs ended", s.replace("_", " "), f"n_{s}", count) for s in statuses),
            Col("runs violating [limits]", "visibility", "visibility_violations", count),
            Col("runs violating [limits]", "retreat", "retreat_violations", count),
            Col("runs violating [limits]", "joint limits", "joint_violations", count),
            Col("time to converge", "median (s)", "time_to_converge_s_median", number),
            Col("time to converge", "sgm (s)", "sgm_time_s", number),
            Col("time to converge", "sgm, norm.", "sgm_time_s_norm", number),
            Col("final state and motion", "final error, median (px)", "final_error_px_median", number),
            Col("final state and motion", "max retreat, median (m)", "max_retreat_m_median", number),
            Col("final state and motion", "max retreat, max (m)", "max_retreat_m_max", number),
            Col("final state and motion", "min image margin (px)", "min_image_margin_px_min", number)]


# Plant and perception summaries (sweep.summary.PLANT_SUMMARY's columns), with their headers.
PLANT_HEADERS = (("peak_velocity_ratio_max", "velocity / limit, max"),
                 ("peak_acceleration_ratio_max", "accel. / limit, max"), ("peak_speed_m_s_max", "speed, max (m/s)"),
                 ("peak_angular_speed_rad_s_max", "angular speed, max (rad/s)"),
                 ("saturated_fraction_mean", "saturated steps, mean (%)"),
                 ("detection_error_px_p99_max", "detection error p99, max (px)"),
                 ("frames_missing_sum", "frames missing, total"))


def cost_columns(table: pd.DataFrame) -> list[Col]:
    """Per controller: step and wall time, then the plant and perception metrics that were measured."""
    cols = [Col("step time", "median (µs)", "step_time_us_median", number),
            Col("step time", "p99, max (µs)", "step_time_us_p99_max", number),
            Col("step time", "sgm (µs)", "sgm_step_us", number),
            Col("step time", "sgm, norm.", "sgm_step_us_norm", number),
            Col("", "wall time per run, median (s)", "wall_time_s_median", number)]
    for source, header in PLANT_HEADERS:
        fmt = percent if source.startswith("saturated") else count if source.startswith("frames") else number
        cols.append(Col("plant and perception", header, source, fmt))
    return [c for c in cols if _has_values(table, c)]


PARAM_COLUMNS = (Col("", "runs", "runs", count), Col("", "success rate (%)", "success_rate", percent),
                 Col("median over the runs", "max retreat (m)", "max_retreat_m", number),
                 Col("median over the runs", "final error (px)", "final_error_px", number),
                 Col("median over the runs", "step time (µs)", "step_time_us", number))


def _download(name: str, what: str) -> str:
    return f'<p class="download">Download {escape(what)}: <a href="{escape(name)}" download>{escape(name)}</a></p>'


def _img(path: Path, alt: str) -> str:
    return f"<img src='{escape(path.name)}' alt='{escape(alt)}'>"


def render_page(title: str, df: pd.DataFrame, keys: list[str], table: pd.DataFrame,
                param: Sequence[tuple[str, Path, pd.DataFrame, str]], heatmaps: Sequence[tuple[tuple[str, str], Path]],
                per_problem: Sequence[tuple[str, Path, pd.DataFrame, str]]) -> str:
    """The page's HTML. ``table``: :func:`vservo.sweep.summary.controller_table` (written as controllers.csv);
    ``param`` and ``per_problem``: (key, plot, table with formatted index values, CSV file name)."""
    versions = ", ".join(sorted(set(df["vservo_version"].dropna()))) if "vservo_version" in df else ""
    problems = ", ".join(sorted(set(df["problem"].astype(str))))
    parts = [f'<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8">'
             f'<meta name="viewport" content="width=device-width, initial-scale=1"><title>{escape(title)}</title>'
             f"<style>{CSS}</style></head><body>",
             f"<h1>Sweep summary: {escape(title)}</h1>",
             f"<p>{len(df)} runs; problems: {escape(problems)}; varied: {escape(', '.join(keys) or 'nothing')}; "
             f"vservo {escape(versions)}</p>"]
    if len(table):
        parts += ["<h2>Per controller: outcome</h2>", table_html(table, ["controller"], outcome_columns(table)),
                  '<p class="note">success = converged with every [limits] bound respected; sgm: shifted geometric '
                  "mean over all runs, a run that did not succeed counting as a multiple of its t_max; norm.: ratio "
                  "to the best controller (1 = best).</p>"]
        cost = cost_columns(table)
        if cost:
            parts += ["<h2>Per controller: cost, plant and perception</h2>", table_html(table, ["controller"], cost)]
        parts.append(_download("controllers.csv", f"every per-controller column ({len(table.columns)} columns)"))
    errors = df[df["status"].isin(["error", "failed"])]
    if len(errors):
        parts.append(f"<h2>Runs without metrics ({len(errors)})</h2>")
        shown = errors[["problem", "controller", "status", "varied", "error"]].head(50).fillna("")
        rows = "".join("<tr>" + "".join(f'<td class="text">{escape(str(v))}</td>' for v in r) + "</tr>"
                       for r in shown.itertuples(index=False))
        head = "".join(f"<th>{c}</th>" for c in shown.columns)
        parts.append(f'<div class="table"><table><thead><tr>{head}</tr></thead><tbody>{rows}</tbody></table></div>')
    for k, plot, pt, csv in param:
        parts += [f"<h2>Against {escape(k)}</h2>", _img(plot, f"metrics against {k}"),
                  table_html(pt, ["controller", k], PARAM_COLUMNS), _download(csv, f"this table ({k})")]
    for (kx, ky), plot in heatmaps:
        parts += [f"<h2>Success rate: {escape(kx)} x {escape(ky)}</h2>", _img(plot, f"success heatmap {kx} x {ky}")]
    for k, plot, pp, csv in per_problem:
        parts += [f"<h2>Per problem, against {escape(k)}</h2><p>Each problem on its own (pooling problems hides, "
                  "e.g., the rotation angle a sweep varies).</p>", _img(plot, f"per-problem success against {k}"),
                  "<details><summary>table</summary>" + table_html(pp, ["problem", "controller", k], PARAM_COLUMNS)
                  + "</details>", _download(csv, f"this table ({k})")]
    parts.append("</body></html>\n")
    return "\n".join(parts)
