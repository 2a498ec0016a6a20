"""Comparison reports: run problems x controllers, write index.html, README.md and results.csv.

Python use::

    from vservo.report import compare
    result = compare(["problems/seed"], controllers=["ibvs", "partitioned"], out="reports/seed")
    print(result.ran, result.reused)   # keys run now / found in reports/seed/runs
"""

from __future__ import annotations

import csv
import io
import json
import re
import shutil
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from ..metrics import Metrics
from ..problem import Problem
from .compare import CompareResult, RunSpec, build_grid, default_jobs, load_trajectory, run_grid
from .tables import PENALTY_FACTOR, Table, failures_table, metadata, runs_table, summary_tables

# figures (matplotlib), html and markdown are imported when a report is written: `vservo --help` stays fast.

__all__ = ["CompareResult", "RunSpec", "build_grid", "compare", "run_grid", "write_report", "csv_columns"]


def compare(problem_files: Sequence[str | Path], controllers: Sequence[str] | None = None,
            params: dict[str, dict] | None = None, out: str | Path = "reports/compare", *, rerun: bool = False,
            jobs: int | None = None, overrides: dict[str, Any] | None = None, progress: bool = True,
            suite: str | None = None) -> CompareResult:
    """Run the grid (reusing finished runs in ``out`` unless ``rerun``) and write the report there."""
    from .compare import resolve_problem_files

    files = resolve_problem_files(problem_files)
    problems, specs = build_grid(files, controllers, params, overrides)
    names = list(dict.fromkeys(s.controller for s in specs)) or list(controllers or [])
    result = run_grid(specs, out, rerun=rerun, jobs=jobs, progress=progress)
    settings = {
        "suite": suite or "(files given)", "problems": str(len(problems)),
        "controllers": "; ".join(f"{c} {json.dumps(next(s.params for s in specs if s.controller == c), sort_keys=True)}"
                                 for c in names) if specs else ", ".join(names),
        "problem overrides": json.dumps(overrides or {}, sort_keys=True),
        "runs": f"{len(specs)} ({len(result.ran)} run now, {len(result.reused)} reused from {Path(out) / 'runs'})",
        "worker processes": str(jobs if jobs is not None else default_jobs()),
        "penalty": f"a run that did not succeed counts {PENALTY_FACTOR:g} x t_max in time to converge",
    }
    write_report(out, problems, names, result.records, settings, jobs=jobs)
    return result


# --- results.csv ---------------------------------------------------------------------------------
EXTRA_COLUMNS = ["min_joint_margin_rad", "message", "problem_file", "problem_hash", "key", "wall_time_s"]


def csv_columns() -> list[str]:
    """Metrics-contract columns (step_time_us flattened to median/p99/max, params as JSON), then extras."""
    cols = []
    for k in Metrics.keys():
        if k == "step_time_us":
            cols += ["step_time_us_median", "step_time_us_p99", "step_time_us_max"]
        else:
            cols.append(k)
    return cols + EXTRA_COLUMNS


def csv_text(records: list[dict]) -> str:
    """results.csv: one row per run, in grid order."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    cols = csv_columns()
    w.writerow(cols)
    for r in records:
        st = r.get("step_time_us") or {}
        row = []
        for c in cols:
            if c.startswith("step_time_us_"):
                v = st.get(c.removeprefix("step_time_us_"))
            elif c == "params":
                v = json.dumps(r.get("params", {}), sort_keys=True)
            elif c == "message":
                v = (r.get("message") or "").replace("\n", " ")
            else:
                v = r.get(c)
            row.append("" if v is None else (str(v).lower() if isinstance(v, bool) else v))
        w.writerow(row)
    return buf.getvalue()


# --- the report ----------------------------------------------------------------------------------
def _slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9._-]+", "-", text).strip("-") or "problem"


def _problem_ids(problems: list[Problem]) -> dict[str, str]:
    """Folder / anchor name per problem hash: the problem's name, disambiguated when two share it."""
    names = [_slug(p.name) for p in problems]
    return {p.content_hash(): (n if names.count(n) == 1 else f"{n}-{p.content_hash()[:8]}")
            for p, n in zip(problems, names, strict=True)}


def _draw(problem_file: str, overrides: dict, runs: list[tuple[str, str, str, str]], out: str, folder: str
          ) -> dict[str, Path]:
    # Runs in a worker: reload the problem (cheap, cached robots) rather than pickling Pinocchio models.
    from ..problem import load_problem
    from .figures import RunCurves, draw_problem

    problem = load_problem(problem_file, overrides or None)
    curves = [RunCurves(c, color, status, load_trajectory(out, key)) for c, color, status, key in runs]
    return draw_problem(problem, curves, folder)


STAMP = "drawn-from.json"  # what a figure folder was drawn from: redraw only when it changes


def _drawn(args: tuple) -> dict[str, Path] | None:
    """The figures of a folder if they were drawn from the same runs (and all still exist)."""
    folder = Path(args[4])
    try:
        stamp = json.loads((folder / STAMP).read_text())
    except (OSError, ValueError):
        return None
    from .figures import FIGURES_VERSION

    if stamp.get("args") != json.loads(json.dumps(list(args[:3]))) or stamp.get("version") != FIGURES_VERSION:
        return None
    paths = {k: folder / f"{k}.png" for k in stamp.get("kinds", [])}
    return paths if paths and all(p.is_file() for p in paths.values()) else None


def _draw_all(jobs_args: list[tuple], jobs: int) -> list[dict[str, Path]]:
    from .figures import FIGURES_VERSION

    results: list[dict[str, Path] | None] = [_drawn(a) for a in jobs_args]
    todo = [i for i, r in enumerate(results) if r is None]
    if jobs <= 1 or len(todo) <= 1:
        drawn = [_draw(*jobs_args[i]) for i in todo]
    else:
        from concurrent.futures import ProcessPoolExecutor

        from .compare import _pool_context

        with ProcessPoolExecutor(max_workers=min(jobs, len(todo)), mp_context=_pool_context()) as pool:
            drawn = list(pool.map(_draw, *zip(*(jobs_args[i] for i in todo), strict=True)))
    for i, paths in zip(todo, drawn, strict=True):
        results[i] = paths
        stamp = {"args": list(jobs_args[i][:3]), "kinds": list(paths), "version": FIGURES_VERSION}
        (Path(jobs_args[i][4]) / STAMP).write_text(json.dumps(stamp, sort_keys=True))
    return results  # type: ignore[return-value]


def write_report(out: str | Path, problems: list[Problem], controllers: list[str], records: list[dict],
                 settings: dict[str, Any], title: str | None = None, jobs: int | None = None) -> dict[str, Path]:
    """Figures, index.html, README.md and results.csv in ``out`` from finished records."""
    from PIL import Image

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
    t_max = {p.content_hash(): p.sim.t_max for p in problems}
    by_problem: dict[str, list[dict]] = {h: [] for h in ids}
    for r in records:
        by_problem.setdefault(r["problem_hash"], []).append(r)
    draw_args = []
    for p in problems:
        h = p.content_hash()
        recs = by_problem[h]
        file = recs[0]["problem_file"] if recs else str(p.path)
        overrides = recs[0].get("overrides", {}) if recs else {}
        draw_args.append((file, overrides, [(r["controller"], colors[r["controller"]], r["status"], r["key"])
                                            for r in recs], str(out), str(fig_root / ids[h])))
    drawn = _draw_all(draw_args, default_jobs() if jobs is None else jobs)
    sections = []
    for p, paths in zip(problems, drawn, strict=True):
        h = p.content_hash()
        recs = by_problem[h]
        figures = []
        for kind, path in paths.items():
            with Image.open(path) as im:
                w, hgt = im.size
            figures.append((FIGURE_TITLES[kind], path.relative_to(out).as_posix(), w, hgt))
        sections.append({"name": p.name, "anchor": ids[h], "description": p.description, "tags": p.tags,
                         "file": str(p.path) if p.path else "", "figures": figures,
                         "table": runs_table(recs, title=f"Runs of {p.name}"), **problem_extras(out, p, recs)})
    summary = summary_tables(records, controllers, t_max)
    runs = [runs_table(records), failures_table(records)]
    meta = metadata(settings)
    title = title or f"vservo comparison: {settings.get('suite', '')}".rstrip(": ")
    files = {"index.html": out / "index.html", "README.md": out / "README.md", "results.csv": out / "results.csv"}
    files["index.html"].write_text(render_html(title, meta, summary, runs, sections))
    md_sections = [{**s, "figures": [(c, rel) for c, rel, _, _ in s["figures"]]} for s in sections]
    files["README.md"].write_text(render_markdown(title, meta, summary, runs, md_sections))
    files["results.csv"].write_text(csv_text(records))
    return files


def tables_of(records: list[dict], problems: list[Problem], controllers: list[str]) -> list[Table]:
    """Every table of a report (summary, status counts, runs, failures), for programmatic use."""
    t_max = {p.content_hash(): p.sim.t_max for p in problems}
    return [*summary_tables(records, controllers, t_max), runs_table(records), failures_table(records)]
