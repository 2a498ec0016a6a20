"""The report's step times: a separate single-process pass after the runs, as ``vservo bench`` times.

Step times measured inside the closed-loop runs share the machine with the other worker processes and
move with the load (the same mpc run gave 1950, 6652 and 18545 us). So the report times each problem's
controllers again, in this process alone, on the same recorded states (an ``ibvs`` run's, as ``vservo
bench`` records them), taking turns block by block, ``PASSES`` times; it reports the median of the pass
medians and their spread, and how busy the rest of the machine was meanwhile. The clock is the
process's CPU time: on a loaded machine a step longer than the scheduler's time slice is preempted,
and wall time would charge it the wait for a core (mpc's steps tripled under a load of 7 on 2 cores,
while qp's 60 us steps, done within one slice, did not move). Measurements are kept in the results
file (table ``step_timings``, with the wall-time median beside) and reused for the same runs on the
same host.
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
BLOCK = 20  # consecutive states a controller steps through before the next one takes its turn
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
        verdict = (": the machine was loaded, so the times may run high (CPU time leaves out the waits for a "
                   "core, not the caches and memory bandwidth shared with the other processes; the ratios "
                   "between controllers, measured in turns, hold better); rerun on an idle machine for "
                   "reference figures"
                   if self.loaded else ": the machine was idle")
        fails = f"; not timed: {'; '.join(self.failed)}" if self.failed else ""
        return (f"single-process pass after the runs, {PASSES} passes over up to {STATES} recorded states per "
                f"problem, controllers in turns, CPU time per step ({self.timed} problem(s) timed now, "
                f"{self.reused} reused, {self.wall_s:.1f} s); {load}{verdict}{fails}")


def time_in_turns(problem: Problem, rows: dict[str, tuple[str, dict[str, Any]]], states: list,
                  block: int = BLOCK) -> dict[str, dict[str, Any]]:
    """Per row: the median CPU time and wall time (us) of a step over ``states``, or the row's error.

    One pass of :func:`vservo.bench.step_samples` (one process, every controller on the same states,
    in turns block by block). The clock reported first is this process's CPU time: a step that waits
    for a core of a loaded machine is not charged the wait (on an idle machine CPU and wall time agree).
    """
    from ..bench import step_samples

    samples, out = step_samples(problem, rows, states, block)
    for row, s in samples.items():
        if s:
            out[row] = {"cpu_us": statistics.median(c for c, _ in s) / 1e3,
                        "wall_us": statistics.median(w for _, w in s) / 1e3}
    return out


def _time_problem(problem: Problem, runs: list[RunSpec]) -> tuple[dict[str, dict[str, Any]], float, float]:
    """Time ``runs`` (one problem) ``PASSES`` times: key -> each pass's medians; with the load and wall time."""
    from ..bench import record_states

    states = record_states(problem, STATES)
    rows = {r.key: (r.controller, r.params) for r in runs}
    cpu: dict[str, list[float]] = {k: [] for k in rows}
    wall: dict[str, list[float]] = {k: [] for k in rows}
    errors: set[str] = set()
    with LoadMeter() as meter:
        for _ in range(PASSES):
            for k, r in time_in_turns(problem, rows, states).items():
                if "cpu_us" in r:
                    cpu[k].append(float(r["cpu_us"]))
                    wall[k].append(float(r["wall_us"]))
                else:
                    errors.add(k)
    out = {k: {"medians": cpu[k], "wall": wall[k], "states": len(states)} for k in rows if cpu[k] and k not in errors}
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
        from ..progress import progress_bar

        bar = progress_bar(len(todo), "step times", "problem")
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
                       "max_us": max(m["medians"]), "wall_median_us": statistics.median(m["wall"]),
                       "passes": len(m["medians"]), "states": m["states"],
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
