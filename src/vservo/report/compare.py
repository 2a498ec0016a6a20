"""The comparison grid: every problem x controller, a sweep without varied keys.

``compare`` builds a :class:`~vservo.sweep.SweepSpec` (fixed controller parameters, fixed and
per-problem overrides, no grid) and runs it with :func:`vservo.sweep.run` into ``OUT/results.sqlite``:
one typed row per (problem, controller, settings), keyed by the problem's content, the controller, its
full parameter set and a fingerprint of the code, so a second ``compare`` with the same arguments runs
nothing and a changed file, parameter, default or line of code runs anew. Each run also writes its
compact trajectory (``OUT/runs/<key>.npz``, what the figures need) before its row is committed, so a
stored row always has its data; a row whose file has gone is run again. Runs the harness failed (a
worker died) are run again by a plain rerun; runs that raised keep their ``error`` row until
``--rerun`` (or a code change).
"""

from __future__ import annotations

import multiprocessing as mp
import os
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from ..controllers import available_controllers
from ..errors import ParameterError, ProblemError
from ..fingerprint import code_fingerprint
from ..problem import Problem, find_problems
from ..safety import folder_lock
from ..sweep import run as run_sweep
from ..sweep.executors import trajectory_path
from ..sweep.spec import RunSpec, SweepSpec, expand, validate
from ..sweep.store import ERROR_STATUS, FAILED_STATUS, ResultsStore

RESULTS_FILE = "results.sqlite"
RUNS_DIR = "runs"
ProblemItem = str | Path | tuple[str | Path, dict[str, Any]]


@dataclass
class CompareResult:
    """What ``compare`` ran and found: records in grid order (problems, then controllers)."""

    specs: list[RunSpec]
    records: list[dict[str, Any]]
    ran: list[str]  # keys run by this call
    reused: list[str]  # keys found in the results file
    wall_time_s: float
    frame: pd.DataFrame = field(default_factory=pd.DataFrame, repr=False)  # the typed results table
    held_elsewhere: int = 0  # runs another process was running on the same results file (not in records)
    timing: dict[str, Any] = field(default_factory=dict)  # the step-time pass (see report.timing)
    pruned: int = 0  # files removed from OUT/runs/: runs of older code, or of no stored run


# --- building the grid ---------------------------------------------------------------------------
def parse_controller_params(items: Sequence[tuple[str, Any]], controllers: Sequence[str]) -> dict[str, dict]:
    """``[("ibvs.gain", 2.0), ...]`` -> ``{"ibvs": {"gain": 2.0}}``; each prefix must be a compared controller."""
    out: dict[str, dict] = {c: {} for c in controllers}
    for dotted, value in items:
        name, sep, key = dotted.partition(".")
        if not sep or not key:
            raise ParameterError("?", dotted, "expected --param controller.key=value (e.g. ibvs.gain=2.0)")
        if name not in out:
            raise ParameterError(name, key, f"--param names a controller that is not compared "
                                            f"(compared: {', '.join(controllers)})")
        out[name][key] = value
    return out


def resolve_problem_files(items: Sequence[ProblemItem]) -> list[tuple[Path, dict[str, Any]]]:
    """Files as given, each with its own overrides (``(path, {"plant.actuator": "clip"})``, else none);
    a folder stands for every problem file under it."""
    files: list[tuple[Path, dict[str, Any]]] = []
    for item in items:
        entry, own = (item if isinstance(item, tuple) else (item, {}))
        path = Path(entry)
        if path.is_dir():
            found = find_problems(path)
            if not found:
                raise ProblemError(str(path), None, "no problem files (*.toml) in this folder")
            files.extend((f, dict(own)) for f in found)
        elif path.is_file():
            files.append((path, dict(own)))
        else:
            raise ProblemError(str(path), None, "no such file or folder")
    return files


def compare_spec(problem_files: Sequence[ProblemItem], controllers: Sequence[str] | None = None,
                 params: dict[str, dict] | None = None, overrides: dict[str, Any] | None = None,
                 name: str = "compare") -> SweepSpec:
    """The comparison as a validated sweep spec: no varied key, ``params`` fixed per controller,
    ``overrides`` for every problem, per-problem overrides from ``problem_files`` entries. Bad files
    raise ProblemError, bad controllers or parameters ParameterError."""
    regs = available_controllers()
    names = list(controllers) if controllers else list(regs)
    for c in names:
        if c not in regs:
            raise ParameterError(c, None, f"unknown controller (available: {', '.join(regs)})")
    if len(set(names)) != len(names):
        raise ParameterError(",".join(names), None, "a controller is listed twice in --controllers")
    files: dict[Path, dict[str, Any]] = {}
    for path, own in resolve_problem_files(problem_files):
        files.setdefault(path, own)  # a file listed twice runs once
    spec = SweepSpec(name=name, path=None, problems=list(files), controllers=names,
                     overrides=dict(overrides or {}), problem_overrides={p: o for p, o in files.items() if o},
                     controller_params={c: dict(v) for c, v in (params or {}).items() if v})
    validate(spec, "<compare>")
    return spec


def spec_problems(spec: SweepSpec) -> list[Problem]:
    """The compared problems, each once (by content), in the spec's order."""
    seen: dict[str, Problem] = {}
    for path in spec.problems:
        p = spec.loaded[path]
        seen.setdefault(p.content_hash(), p)
    return list(seen.values())


# --- running the grid ----------------------------------------------------------------------------
def default_jobs() -> int:
    """Worker processes: the CPU count, at most 2 (the runs are short and the machine is shared)."""
    return max(1, min(2, os.cpu_count() or 1))


def start_method() -> str:
    """fork where the platform has it (fast start, keeps controllers registered at run time), else spawn."""
    return "fork" if "fork" in mp.get_all_start_methods() else "spawn"


def results_path(out: str | Path) -> Path:
    """The typed results table of a report folder."""
    return Path(out) / RESULTS_FILE


def run_grid(spec: SweepSpec, out: str | Path, *, rerun: bool = False, jobs: int | None = None,
             progress: bool = True) -> CompareResult:
    """Run every run of ``spec`` not already in ``out`` (all of them with ``rerun``); collect the records."""
    with folder_lock(out, "this report folder"):  # reentrant: the CLI may hold it already
        return _run_grid(spec, Path(out), rerun, jobs, progress)


def _run_grid(spec: SweepSpec, out: Path, rerun: bool, jobs: int | None, progress: bool) -> CompareResult:
    t0 = time.perf_counter()
    runs_dir = out / RUNS_DIR
    runs_dir.mkdir(parents=True, exist_ok=True)
    runs = expand(spec)
    keys = [r.key for r in runs]
    redo = set(keys) if rerun else _without_trajectory(out, keys)
    ran: list[str] = []
    df = run_sweep(spec, results_path(out), workers=jobs or default_jobs(), progress=progress, redo=redo,
                   task_extra={"trajectory_dir": str(runs_dir), "replay": True}, start_method=start_method(),
                   on_result=lambda row: ran.append(row["run_key"]))
    records = frame_records(df)
    done, present = set(ran), set(df["run_key"])
    kept = [r for r in runs if r.key in present]
    pruned = prune_stale_runs(out)
    return CompareResult(kept, records, [k for k in keys if k in done], [k for k in keys if k in present - done],
                         time.perf_counter() - t0, frame=df, held_elsewhere=len(runs) - len(kept), pruned=pruned)


def prune_stale_runs(out: str | Path) -> int:
    """Delete the trajectory and replay files under ``OUT/runs/`` that no row of the current code holds:
    runs of older code (their rows are never reused: the run key carries the code) and files of no
    stored run. Returns how many files went. Runs of the current code stay, whichever report shows them."""
    runs_dir = Path(out) / RUNS_DIR
    path = results_path(out)
    if not path.is_file() or not runs_dir.is_dir():
        return 0
    with ResultsStore(path) as store:
        df = store.dataframe()
    current = set(df.loc[df["code"] == code_fingerprint(), "run_key"])
    removed = 0
    for f in runs_dir.iterdir():
        if f.is_file() and f.suffix in (".npz", ".html") and f.stem not in current:
            f.unlink()
            removed += 1
    return removed


def _without_trajectory(out: Path, keys: list[str]) -> set[str]:
    """Stored runs with metrics whose trajectory file is missing: run them again."""
    path = results_path(out)
    if not path.is_file():
        return set()
    with ResultsStore(path) as store:
        df = store.dataframe(keys=keys)
    has_metrics = df[~df["status"].isin([ERROR_STATUS, FAILED_STATUS])]
    return {k for k in has_metrics["run_key"] if not trajectory_path(out / RUNS_DIR, k).is_file()}


def _plain(v: Any) -> Any:
    if isinstance(v, np.generic):
        v = v.item()
    if v is pd.NA or (isinstance(v, float) and np.isnan(v)):
        return None
    return v


def frame_records(df: pd.DataFrame) -> list[dict[str, Any]]:
    """The results table as one dict per run (None for missing values), with the report's names:
    ``key`` (the run key) and ``problem_file`` (the file as given)."""
    out = []
    for row in df.to_dict("records"):
        rec = {k: _plain(v) for k, v in row.items()}
        rec["key"], rec["problem_file"] = rec["run_key"], rec["problem_path"]
        out.append(rec)
    return out


def load_trajectory(out: str | Path, key: str) -> dict[str, np.ndarray] | None:
    """A run's compact trajectory arrays, or None (a run that raised has none)."""
    path = trajectory_path(Path(out) / RUNS_DIR, key)
    if not path.is_file():
        return None
    with np.load(path) as data:
        return {k: data[k] for k in data.files}
