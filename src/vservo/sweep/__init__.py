"""Parametric sweeps: many closed-loop runs from one TOML spec, on local processes or a Dask cluster.

::

    import vservo.sweep
    df = vservo.sweep.run("sweeps/retreat-vs-gain.toml", "results.sqlite", workers=2)
    df.groupby(["controller", "controller.gain"])["converged"].mean()

Results go to an SQLite store, one row per run, each committed as it arrives; running the same spec
again skips the finished runs, so an interrupted sweep resumes where it stopped. A run's key includes
a fingerprint of the vservo code: after a code change the same spec runs again (in the same file).
"""

from __future__ import annotations

import json
import tempfile
import time
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

import pandas as pd

from ..fingerprint import code_fingerprint
from ..outputs import output_file
from .executors import DaskExecutor, LocalExecutor, RunFunction, execute_run, make_executor
from .spec import MAX_RUNS, RunSpec, SpecError, SweepSpec, expand, load_spec, parse_spec, run_key
from .store import (
    ERROR_STATUS,
    FAILED_STATUS,
    LEASE_S,
    TIMING_COLUMNS,
    LeaseKeeper,
    ResultsStore,
    metrics_row,
    read_results,
)

__all__ = ["DaskExecutor", "LocalExecutor", "ResultsStore", "RunSpec", "SpecError", "SweepSpec", "TIMING_COLUMNS",
           "execute_run", "expand", "load_spec", "parse_spec", "read_results", "run", "run_key"]


def _version() -> str:
    from .. import __version__

    return __version__


def as_spec(spec: str | Path | SweepSpec | dict[str, Any], max_runs: int = MAX_RUNS) -> SweepSpec:
    """A SweepSpec from a spec file path, a parsed dict (globs relative to the current folder) or a SweepSpec;
    a spec of more than ``max_runs`` runs is refused before it is expanded."""
    if isinstance(spec, SweepSpec):
        return spec
    if isinstance(spec, dict):
        return parse_spec(spec, max_runs=max_runs)
    return load_spec(spec, max_runs=max_runs)


def result_row(run: RunSpec, result: dict[str, Any], sweep: str, version: str) -> dict[str, Any]:
    """The store row of one finished run."""
    row: dict[str, Any] = {
        "run_key": run.key, "sweep": sweep, "problem": run.problem, "problem_path": run.problem_path,
        "problem_hash": run.problem_hash, "controller": run.controller, "params": run.params,
        "overrides": run.overrides, "varied": run.varied, "status": result["status"], "error": result.get("error"),
        "message": result.get("message"), "t_max": result.get("t_max"),
        "min_joint_margin_rad": result.get("min_joint_margin_rad"),
        "wall_time_s": result.get("wall_time_s"), "worker": result.get("worker"),
        "attempts": result.get("attempts", 1), "vservo_version": version, "code": code_fingerprint(),
    }
    if result.get("metrics") is not None:
        row.update(metrics_row(result["metrics"]))
        row["status"] = result["status"]
    return row


def run(spec: str | Path | SweepSpec | dict[str, Any], out: str | Path | None = None, *, executor: str = "local",
        workers: int | None = None, scheduler: str | None = None, progress: bool = True,
        retry_failed: bool = False, on_result: Callable[[dict[str, Any]], None] | None = None,
        run_function: RunFunction = execute_run, redo: Iterable[str] = (), task_extra: dict[str, Any] | None = None,
        start_method: str = "spawn", lease_s: float = LEASE_S, max_runs: int = MAX_RUNS) -> pd.DataFrame:
    """Run a sweep; return the results of all its runs (those found in ``out`` and the new ones).

    ``spec``: a spec file, a parsed spec dict, or a SweepSpec (validated before anything runs).
    ``out``: the SQLite results file (created if missing; a temporary one if None). Finished runs are
    skipped, except runs the harness failed (status ``failed``: a worker died), which are run again;
    with ``retry_failed`` the runs that raised (``error``) are run again too, and the keys in ``redo``
    are run again whatever their status. Several processes may run one spec on one file at once: each
    run is claimed (a lease of ``lease_s`` seconds, renewed while it runs) by the process that starts
    it, and the others skip it. ``executor``: ``local`` (``workers`` processes, default the core count,
    started by ``start_method``) or ``dask`` (the cluster at ``scheduler``, else a local cluster of
    ``workers`` processes). ``task_extra`` is merged into every task (e.g. a ``trajectory_dir``).
    ``on_result(row)`` is called after each run is committed. The returned DataFrame has one column per
    metrics-contract key (``step_time_us`` as ``step_time_us_median/_p99/_max``), one per varied key,
    and ``df.attrs["sweep"]`` statistics.
    """
    sweep = as_spec(spec, max_runs)
    ex = make_executor(executor, workers, scheduler, run_function, start_method)
    runs = expand(sweep)
    tmp = None
    if out is None:
        tmp = tempfile.TemporaryDirectory(prefix="vservo-sweep-")
        out = Path(tmp.name) / "results.sqlite"
    out = output_file(out, "--out", create_parents=True)
    store = ResultsStore(out)
    try:
        store.set_meta("vservo_version", _version())
        store.set_meta(f"sweep:{sweep.name}", json.dumps({"spec": str(sweep.path) if sweep.path else None,
                                                          "varied_keys": sweep.varied_keys, "runs": len(runs)}))
        retry = (ERROR_STATUS, FAILED_STATUS) if retry_failed else (FAILED_STATUS,)
        stored = store.finished_keys()
        finished = store.finished_keys(retry) - set(redo)
        todo = [r for r in runs if r.key not in finished]
        by_key = {r.key: r for r in todo}
        stats: dict[str, Any] = {"runs": len(runs), "skipped": len(runs) - len(todo), "ran": 0, "converged": 0,
                                 "errors": 0, "failed": 0, "claimed_elsewhere": 0, "executor": "", "wall_s": 0.0}
        bar = _progress(len(todo), sweep.name, progress)
        version = _version()

        def handle(result: dict[str, Any]) -> None:
            r = by_key[result["key"]]
            row = result_row(r, result, sweep.name, version)
            if store.add(row, replace=r.key in stored):
                stats["ran"] += 1
                stats["converged"] += int(bool(row.get("converged")))
                stats["errors"] += int(row["status"] == ERROR_STATUS)
                stats["failed"] += int(row["status"] == FAILED_STATUS)
            if bar is not None:
                bar.update(1)
                bar.set_postfix(converged=f"{stats['converged']}/{stats['ran']}", errors=stats["errors"] +
                                stats["failed"], refresh=False)
            if on_result is not None:
                on_result(row)

        def claim(task: dict[str, Any]) -> bool:
            if store.claim(task["key"], replace=task["key"] in stored, lease_s=lease_s):
                return True
            stats["claimed_elsewhere"] += 1
            if bar is not None:
                bar.update(1)
            return False

        t0 = time.perf_counter()
        try:
            # A cluster's workers may not see the sweep's files: send the problem text along.
            texts = isinstance(ex, DaskExecutor) and ex.scheduler is not None
            tasks = [{**r.task(with_text=texts), **(task_extra or {})} for r in todo]
            with LeaseKeeper(out, store.owner, lease_s):
                if isinstance(ex, DaskExecutor):  # batches go out at once: claim them first
                    ex.run([t for t in tasks if claim(t)], handle)
                else:
                    ex.run(tasks, handle, claim=claim)
        finally:
            store.release_claims()
            stats["wall_s"] = time.perf_counter() - t0
            stats["executor"] = ex.describe()
            if bar is not None:
                bar.close()
        df = store.dataframe(keys=[r.key for r in runs])
        df.attrs["sweep"] = stats
        df.attrs["varied_keys"] = [k for k in sweep.varied_keys if k in df.columns]
        return df
    finally:
        store.close()
        if tmp is not None:
            tmp.cleanup()


def _progress(total: int, name: str, enabled: bool) -> Any:
    if not enabled or total == 0:
        return None
    from ..progress import progress_bar

    return progress_bar(total, name, "run")
