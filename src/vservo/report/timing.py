"""The report's step times: a separate single-process pass after the runs, as ``vservo bench`` times.

Step times measured inside the closed-loop runs share the machine with the other worker processes and
move with the load (the same mpc run gave 1950, 6652 and 18545 us). So the report times each problem's
controllers again, in this process alone, on the same recorded states (an ``ibvs`` run's), taking turns
block by block (:func:`vservo.bench.time_controllers`), ``PASSES`` times; it reports the median of the
pass medians and their spread, and how busy the rest of the machine was meanwhile. Measurements are
kept in the results file (table ``step_timings``) and reused for the same runs on the same host.
"""

from __future__ import annotations

import os
import socket
import statistics
import time
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any

from ..problem import Problem
from ..sweep.spec import RunSpec
from ..sweep.store import ResultsStore

STATES = 150  # recorded states per problem
PASSES = 3  # timing passes per problem (the spread is over their medians)
LOADED_CORES = 0.25  # other processes busier than this (cores, on average) during the pass: "loaded"


def _cpu_busy_s() -> float | None:
    """Seconds of CPU time the whole machine has spent busy since boot (Linux /proc/stat), or None."""
    try:
        with open("/proc/stat") as f:
            fields = f.readline().split()
    except OSError:
        return None
    if not fields or fields[0] != "cpu":
        return None
    ticks = [int(x) for x in fields[1:]]
    idle = ticks[3] + (ticks[4] if len(ticks) > 4 else 0)  # idle + iowait
    busy = sum(ticks[:8]) - idle  # user nice system idle iowait irq softirq steal (guest is within user)
    return busy / os.sysconf("SC_CLK_TCK")


class LoadMeter:
    """How many cores other processes kept busy, on average, while the block ran.

    Uses the machine's busy CPU time (/proc/stat) less this process's own CPU time; without /proc, the
    1-minute load average less one (this process) at the end.
    """

    def __init__(self) -> None:
        self.others_cores = 0.0
        self.wall_s = 0.0

    def __enter__(self) -> LoadMeter:
        self._busy0, self._own0, self._t0 = _cpu_busy_s(), time.process_time(), time.perf_counter()
        return self

    def __exit__(self, *exc: object) -> None:
        self.wall_s = max(time.perf_counter() - self._t0, 1e-9)
        busy1, own = _cpu_busy_s(), time.process_time() - self._own0
        if self._busy0 is not None and busy1 is not None:
            self.others_cores = max(0.0, (busy1 - self._busy0 - own) / self.wall_s)
        elif hasattr(os, "getloadavg"):
            self.others_cores = max(0.0, os.getloadavg()[0] - 1.0)


@dataclass
class TimingPass:
    """What the step-time pass did: problems timed now or reused, and the machine's load meanwhile."""

    timed: int = 0  # problems timed by this call
    reused: int = 0  # problems whose timings were found in the results file
    failed: list[str] = field(default_factory=list)  # problems that could not be timed (with the reason)
    others_cores: float = float("nan")  # mean over the report's timings
    cores: int = os.cpu_count() or 1
    wall_s: float = 0.0

    @property
    def loaded(self) -> bool:
        return self.others_cores == self.others_cores and self.others_cores > LOADED_CORES

    def describe(self) -> str:
        """One sentence for the report's header."""
        if not self.timed and not self.reused:
            return "not measured (no run to time)"
        load = (f"other processes kept {self.others_cores:.2f} of {self.cores} cores busy on average during it"
                if self.others_cores == self.others_cores else "the machine's load was not measurable")
        verdict = (": the machine was loaded, so absolute times are inflated (the ratios between controllers, "
                   "measured in turns, hold better); rerun on an idle machine for reference figures"
                   if self.loaded else ": the machine was idle")
        fails = f"; not timed: {'; '.join(self.failed)}" if self.failed else ""
        return (f"single-process pass after the runs, {PASSES} passes over up to {STATES} recorded states per "
                f"problem ({self.timed} problem(s) timed now, {self.reused} reused, {self.wall_s:.1f} s); {load}"
                f"{verdict}{fails}")


def _time_problem(problem: Problem, runs: list[RunSpec]) -> tuple[dict[str, dict[str, Any]], float, float]:
    """Time ``runs`` (one problem) in turns: key -> medians of each pass; with the load and the wall time."""
    from ..bench import record_states, time_controllers

    states = record_states(problem, STATES)
    rows = {r.key: (r.controller, r.params) for r in runs}
    medians: dict[str, list[float]] = {k: [] for k in rows}
    errors: dict[str, str] = {}
    with LoadMeter() as meter:
        for _ in range(PASSES):
            result = time_controllers(problem, rows, states)
            for k, r in result.items():
                if "median_us" in r:
                    medians[k].append(float(r["median_us"]))
                else:
                    errors[k] = str(r.get("error", "no time"))
    out = {k: {"medians": m, "states": len(states)} for k, m in medians.items() if m and k not in errors}
    return out, meter.others_cores, meter.wall_s


def time_runs(problems: Iterable[tuple[Problem, list[RunSpec]]], store: ResultsStore, *, rerun: bool = False,
              progress: bool = True) -> tuple[dict[str, dict[str, Any]], TimingPass]:
    """Step times of every run (key -> stored row: median_us, min_us, max_us, passes, states...).

    A problem is timed again (all its controllers together) when one of its runs has no measurement
    from this host, or with ``rerun``. Runs that produced no metrics are not timed.
    """
    host = socket.gethostname()
    items = list(problems)
    have = {} if rerun else store.timings(r.key for _, runs in items for r in runs)
    summary = TimingPass()
    bar = None
    todo = [(p, runs) for p, runs in items if runs and not all(
        r.key in have and have[r.key]["host"] == host for r in runs)]
    if progress and todo:
        from tqdm import tqdm

        bar = tqdm(total=len(todo), desc="step times", unit="problem", dynamic_ncols=True)
    t0 = time.perf_counter()
    try:
        for problem, runs in todo:
            try:
                measured, others, _ = _time_problem(problem, runs)
            except Exception as exc:  # noqa: BLE001 (a problem that cannot be timed keeps its runs' results)
                summary.failed.append(f"{problem.name} ({type(exc).__name__}: {exc})")
                measured, others = {}, float("nan")
            for key, m in measured.items():
                row = {"run_key": key, "median_us": statistics.median(m["medians"]), "min_us": min(m["medians"]),
                       "max_us": max(m["medians"]), "passes": len(m["medians"]), "states": m["states"],
                       "others_cores": others, "cores": os.cpu_count() or 1, "host": host,
                       "measured_at": time.time()}
                store.add_timing(row)
                have[key] = row
            summary.timed += 1
            if bar is not None:
                bar.update(1)
    finally:
        if bar is not None:
            bar.close()
    summary.wall_s = time.perf_counter() - t0
    summary.reused = sum(1 for _, runs in items if runs) - len(todo)
    keys = {r.key for _, runs in items for r in runs}
    loads = [have[k]["others_cores"] for k in keys if k in have and have[k].get("others_cores") is not None]
    loads = [x for x in loads if x == x]
    if loads:
        summary.others_cores = float(statistics.fmean(loads))
    return {k: v for k, v in have.items() if k in keys}, summary
