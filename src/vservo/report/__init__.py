"""Comparison reports: run problems x controllers, write index.html, README.md and results.csv.

Python use::

    from vservo.report import compare
    result = compare(["problems/seed"], controllers=["ibvs", "partitioned"], out="reports/seed")
    print(result.ran, result.reused)   # keys run now / found in reports/seed/results.sqlite

A comparison is a sweep without varied keys (:mod:`vservo.sweep`): its results are one typed table,
``OUT/results.sqlite``, one row per (problem, controller, settings), that later calls resume.
"""

from __future__ import annotations

import csv
import io
import json
import shutil
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import pandas as pd

from ..metrics import Metrics
from ..outputs import output_dir, slug
from ..problem import Problem
from ..safety import atomic_write_text
from ..sweep.store import ERROR_STATUS, FAILED_STATUS, STAT_METRICS, STATS, ResultsStore
from .compare import (
    CompareResult,
    ProblemItem,
    compare_spec,
    default_jobs,
    frame_records,
    results_path,
    run_grid,
    spec_problems,
    start_method,
)
from .tables import (
    PENALTY_FACTOR,
    failures_table,
    metadata,
    perception_tables,
    problem_variants,
    runs_table,
    summary_tables,
)

# figures (matplotlib), html and markdown are imported when a report is written: `vservo --help` stays fast.

__all__ = ["CompareResult", "compare", "compare_spec", "csv_columns", "frame_records", "run_grid", "write_report"]


def compare(problem_files: Sequence[ProblemItem], controllers: Sequence[str] | None = None,
            params: dict[str, dict] | None = None, out: str | Path = "reports/compare", *, rerun: bool = False,
            jobs: int | None = None, overrides: dict[str, Any] | None = None, progress: bool = True,
            suite: str | None = None) -> CompareResult:
    """Run the grid (reusing finished runs in ``out`` unless ``rerun``), time the controllers in a
    separate single-process pass, and write the report there.

    ``problem_files``: files or folders, or ``(file, overrides)`` pairs for problems that carry their own
    overrides (a suite's settings); ``overrides`` apply to every problem, after a problem's own.
    """
    from .timing import time_runs

    spec = compare_spec(problem_files, controllers, params, overrides, name=suite or "compare")
    out = output_dir(out, "--out")
    problems = spec_problems(spec)
    names = list(spec.controllers)
    result = run_grid(spec, out, rerun=rerun, jobs=jobs, progress=progress)
    by_hash: dict[str, list] = {}
    ok = {r["key"] for r in result.records if r["status"] not in (ERROR_STATUS, FAILED_STATUS)}
    for s in result.specs:
        by_hash.setdefault(s.problem_hash, []).append(s)
    with ResultsStore(results_path(out)) as store:
        timings, timing = time_runs([(p, [s for s in by_hash.get(p.content_hash(), []) if s.key in ok])
                                     for p in problems], store, rerun=rerun, progress=progress)
    result.records = [{**r, **_timing_columns(timings.get(r["key"]))} for r in result.records]
    result.timing = {"timed": timing.timed, "reused": timing.reused, "others_cores": timing.others_cores,
                     "loaded": timing.loaded, "failed": timing.failed}
    params_of = {s.controller: s.params for s in reversed(result.specs)}
    settings = {
        "suite": suite or "(files given)", "problems": str(len(problems)),
        "controllers": "; ".join(f"{c} {json.dumps(params_of[c], sort_keys=True)}" for c in names)
                       if len(params_of) == len(names) else ", ".join(names),
        "problem overrides": json.dumps(overrides or {}, sort_keys=True)
                             + (f"; per problem: {len(spec.problem_overrides)} problem(s) with the suite's own"
                                if spec.problem_overrides else ""),
        "runs": f"{len(result.specs)} ({len(result.ran)} run now, {len(result.reused)} reused from "
                f"{results_path(out)})",
        "worker processes": str(jobs if jobs is not None else default_jobs()),
        "step times": timing.describe(),
        "penalty": f"a run that did not succeed counts {PENALTY_FACTOR:g} x t_max in time to converge",
    }
    write_report(out, problems, names, result.records, settings, jobs=jobs)
    return result


def _timing_columns(row: dict[str, Any] | None) -> dict[str, Any]:
    if row is None:
        return {"bench_step_us_median": None, "bench_step_us_min": None, "bench_step_us_max": None}
    return {"bench_step_us_median": row["median_us"], "bench_step_us_min": row["min_us"],
            "bench_step_us_max": row["max_us"]}


# --- results.csv ---------------------------------------------------------------------------------
# Beyond the metrics contract: what each column holds is in its name (``converged``: the run ended with
# status converged; ``success``: it did, and respected every [limits] bound, the contract's flag).
PLANT_METRICS = ("peak_velocity_ratio", "peak_acceleration_ratio", "peak_speed_m_s", "peak_angular_speed_rad_s",
                 "saturated_fraction", "detection_error_px", "frames_missing", "peak_jerk_ratio",
                 "peak_cartesian_ratio", "clipped_fraction", "max_clip_excess")
TIMING_CSV = ["bench_step_us_median", "bench_step_us_min", "bench_step_us_max"]
EXTRA_COLUMNS = ["min_joint_margin_rad", "message", "problem_file", "problem_hash", "key", "wall_time_s"]


def csv_columns() -> list[str]:
    """Metrics-contract columns (``step_time_us`` and ``detection_error_px`` flattened to median/p99/max,
    params as JSON; ``success`` beside ``converged``), the step-time pass, then extras."""
    cols: list[str] = []
    for k in dict.fromkeys([*Metrics.keys(), *PLANT_METRICS]):
        if k in STAT_METRICS:
            cols += [f"{k}_{s}" for s in STATS]
        elif k == "converged":
            cols += ["success", "converged"]
        else:
            cols.append(k)
    return cols + TIMING_CSV + EXTRA_COLUMNS


def csv_text(records: list[dict]) -> str:
    """results.csv: one row per run, in grid order."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    cols = csv_columns()
    w.writerow(cols)
    for r in records:
        row = []
        for c in cols:
            v: Any
            if c == "params":
                p = r.get("params", {})
                v = p if isinstance(p, str) else json.dumps(p, sort_keys=True)
            elif c == "message":
                v = (r.get("message") or "").replace("\n", " ")
            elif c == "success":
                v = None if r["status"] in (ERROR_STATUS, FAILED_STATUS) else bool(r.get("converged"))
            elif c == "converged":
                v = None if r["status"] in (ERROR_STATUS, FAILED_STATUS) else r["status"] == "converged"
            else:
                v = r.get(c)
            row.append("" if v is None else (str(v).lower() if isinstance(v, bool) else v))
        w.writerow(row)
    return buf.getvalue()


# --- the report ----------------------------------------------------------------------------------
def _problem_ids(problems: list[Problem]) -> dict[str, str]:
    """Folder / anchor name per problem hash: the problem's name, disambiguated when two share it."""
    names = [slug(p.name, "problem") for p in problems]
    return {p.content_hash(): (n if names.count(n) == 1 else f"{n}-{p.content_hash()[:8]}")
            for p, n in zip(problems, names, strict=True)}


def write_report(out: str | Path, problems: list[Problem], controllers: list[str], records: list[dict],
                 settings: dict[str, Any], title: str | None = None, jobs: int | None = None) -> dict[str, Path]:
    """Figures, index.html, README.md and results.csv in ``out`` from finished records."""
    from PIL import Image

    from .draw import draw_all
    from .figures import FIGURE_TITLES
    from .html import problem_extras, render_html
    from .markdown import render_markdown

    out = Path(out)
    fig_root = out / "figures"
    colors = {c: f"C{i % 10}" for i, c in enumerate(controllers)}
    ids = _problem_ids(problems)
    if fig_root.exists():  # figures of problems no longer compared must not linger
        for d in fig_root.iterdir():
            if d.name not in ids.values():
                shutil.rmtree(d) if d.is_dir() else d.unlink()
    by_problem: dict[str, list[dict]] = {h: [] for h in ids}
    for r in records:
        by_problem.setdefault(r["problem_hash"], []).append(r)
    tasks = []
    for p in problems:
        h = p.content_hash()
        recs = by_problem[h]
        overrides = recs[0].get("overrides") if recs else {}
        tasks.append({"key": h, "problem_path": recs[0]["problem_file"] if recs else str(p.path),
                      "overrides": json.loads(overrides) if isinstance(overrides, str) else (overrides or {}),
                      "runs": [(r["controller"], colors[r["controller"]], r["status"], r["key"]) for r in recs],
                      "out": str(out), "folder": str(fig_root / ids[h])})
    figures, draw_errors = draw_all(tasks, default_jobs() if jobs is None else jobs, start_method())
    sections: list[dict[str, Any]] = []
    for p in problems:
        h = p.content_hash()
        recs = by_problem[h]
        figs = []
        for kind, path in figures.get(h, {}).items():
            with Image.open(path) as im:
                w, hgt = im.size
            figs.append((FIGURE_TITLES[kind], path.relative_to(out).as_posix(), w, hgt))
        description = p.description + (f" [{draw_errors[h]}]" if h in draw_errors else "")
        sections.append({"name": p.name, "anchor": ids[h], "description": description, "tags": p.tags,
                         "file": str(p.path) if p.path else "", "figures": figs,
                         "table": runs_table(recs, title=f"Runs of {p.name}"),
                         **problem_extras(out, p, recs)})
    summary = summary_tables(pd.DataFrame(records) if records else _empty_frame(), controllers)
    runs = [runs_table(records), failures_table(records)]
    perception = perception_tables(records, controllers, problem_variants(problems))  # [] if none rendered
    meta = metadata(settings)
    title = title or f"vservo comparison: {settings.get('suite', '')}".rstrip(": ")
    files = {"index.html": out / "index.html", "README.md": out / "README.md", "results.csv": out / "results.csv"}
    atomic_write_text(files["index.html"], render_html(title, meta, summary, runs, sections, perception))
    md_sections = [{**s, "figures": [(c, rel) for c, rel, _, _ in s["figures"]]} for s in sections]
    atomic_write_text(files["README.md"], render_markdown(title, meta, summary, runs, md_sections, perception))
    atomic_write_text(files["results.csv"], csv_text(records))
    return files


def _empty_frame() -> pd.DataFrame:
    return pd.DataFrame(columns=["controller", "status", "converged", "time_to_converge_s", "t_max"])

