"""The report's tables, computed once and rendered by both the HTML and the Markdown writers.

Summary statistics follow qpbenchmark: a success rate, and shifted geometric means of times
normalised to the best controller (1.00 = best). Time to converge counts every run: a run that did
not succeed (did not converge, or converged but violated a [limits] bound) counts with a penalty
time of ``PENALTY_FACTOR`` x its problem's t_max.
"""

from __future__ import annotations

import math
import os
import platform
import sys
from dataclasses import dataclass, field
from datetime import UTC, datetime
from importlib.metadata import PackageNotFoundError, version
from typing import Any

import pandas as pd

from ..sweep.summary import (
    ALL_STATUSES,
    NO_METRICS,
    PENALTY_FACTOR,
    STEP_SHIFT_US,
    TIME_SHIFT_S,
    controller_table,
    shifted_geometric_mean,
)

__all__ = ["ALL_STATUSES", "PENALTY_FACTOR", "Table", "failures_table", "metadata", "runs_table",
           "shifted_geometric_mean", "summary_tables"]

PACKAGES = ("numpy", "scipy", "pin", "example-robot-data-loaders", "casadi", "qpsolvers", "osqp", "daqp",
            "proxsuite", "clarabel", "matplotlib", "pandas", "tqdm")


@dataclass
class Table:
    """A titled table of text cells; ``row_classes`` mark rows (``fail``) for the HTML styling."""

    title: str
    columns: list[str]
    rows: list[list[str]]
    row_classes: list[str] = field(default_factory=list)
    note: str = ""


def fmt(x: Any, digits: int = 3) -> str:
    """A number for a table: fixed decimals, '—' for missing."""
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "—"
    if isinstance(x, bool):
        return "yes" if x else "no"
    if isinstance(x, int):
        return str(x)
    if abs(x) >= 1e6:
        return f"{x:.3g}"
    return f"{x:.{digits}f}"


def succeeded(rec: dict) -> bool:
    """Converged with every [limits] bound respected (the metrics contract's ``converged``)."""
    return bool(rec.get("converged"))


# Plant and perception metrics (DESIGN §4): (summary column, summary title, runs-table title, record key, digits).
PLANT_COLUMNS = (
    ("peak_velocity_ratio_max", "peak velocity / limit, max", "peak velocity / limit", "peak_velocity_ratio", 2),
    ("peak_acceleration_ratio_max", "peak accel. / limit, max", "peak accel. / limit", "peak_acceleration_ratio", 2),
    ("peak_speed_m_s_max", "peak speed, max (m/s)", "peak speed (m/s)", "peak_speed_m_s", 3),
    ("peak_angular_speed_rad_s_max", "peak angular speed, max (rad/s)", "peak angular speed (rad/s)",
     "peak_angular_speed_rad_s", 3),
    ("saturated_fraction_mean", "saturated steps, mean (%)", "saturated steps (%)", "saturated_fraction", 1),
    ("detection_error_px_p99_max", "detection error p99, max (px)", "detection error p99 (px)",
     "detection_error_px_p99", 2),
    ("frames_missing_sum", "frames missing, total", "frames missing", "frames_missing", 0),
)


def _plant_cell(value: Any, key: str, digits: int) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "—"
    if key.startswith("saturated_fraction"):
        return fmt(100.0 * float(value), digits)
    if digits == 0:
        return str(int(value))
    return fmt(float(value), digits)


def step_column(df: pd.DataFrame) -> str:
    """The step-time column the report ranks by: the single-process pass's, else the runs' own."""
    return "bench_step_us_median" if "bench_step_us_median" in df and df["bench_step_us_median"].notna().any() \
        else "step_time_us_median"


def summary_tables(df: pd.DataFrame, controllers: list[str]) -> list[Table]:
    """The per-controller summary and the status counts, from the results table."""
    steps = step_column(df)
    summ = controller_table(df, controllers, step_column=steps)
    rows, counts = [], []
    statuses = [s for s in ALL_STATUSES if s not in NO_METRICS[1:] or (df["status"] == s).any()]
    for c in controllers:
        s = summ.loc[c]
        rate = 100.0 * s["success_rate"] if s["runs"] else math.nan
        rows.append([c, f"{int(s['success'])}/{int(s['runs'])}", fmt(rate, 1), str(int(s["visibility_violations"])),
                     str(int(s["retreat_violations"])), str(int(s["joint_violations"])), fmt(s["sgm_time_s"], 2),
                     fmt(s["sgm_time_s_norm"], 2), fmt(s["sgm_step_us"], 1), fmt(s["sgm_step_us_norm"], 2),
                     *(_plant_cell(s[col], col, d) for col, _, _, _, d in PLANT_COLUMNS)])
        counts.append([c, *(str(int(s.get(f"n_{st}", 0))) for st in statuses)])
    timed = ("each run's median step CPU time in the single-process timing pass" if steps.startswith("bench")
             else "each run's median controller compute time inside the closed loop")
    note = (f"success = converged with every [limits] bound respected; time to converge: shifted geometric mean "
            f"(shift {TIME_SHIFT_S:g} s) over all runs, a run that did not succeed counting as "
            f"{PENALTY_FACTOR:g} x its t_max; step time: shifted geometric mean (shift {STEP_SHIFT_US:g} us) of "
            f"{timed}; 'norm.' = ratio to the best controller (1.00 = best). Peak ratios: the largest commanded "
            "velocity (acceleration) component over its limit, above 1 the robot was asked for more than it can "
            "do; saturated steps: the share of steps in which the plant scaled the command down; '—': not "
            "measured (no limit); under ideal perception the detection error is the problem's pixel noise.")
    return [
        Table("Summary per controller",
              ["controller", "success", "success rate (%)", "visibility violations", "retreat violations",
               "joint-limit violations", "time to converge, sgm (s)", "time norm.", "step time, sgm (us)",
               "step time norm.", *(t for _, t, _, _, _ in PLANT_COLUMNS)], rows, note=note),
        Table("Run status counts per controller", ["controller", *statuses], counts,
              note="status: how each run ended (metrics contract); 'error': the run raised before or outside "
                   "the controller's steps (see the run's message); 'failed': the harness lost the run (its "
                   "worker died on every attempt), a plain rerun runs it again."),
    ]


RUN_COLUMNS = ["problem", "controller", "status", "success", "time to converge (s)", "final error (px)",
               "max retreat (m)", "min image margin (px)", "joint-limit margin (rad)",
               "visibility violation (px)", "retreat violation (m)", "joint violation (rad)",
               *(t for _, _, t, _, _ in PLANT_COLUMNS), "step median (us)", "step spread (%)"]


def step_cells(rec: dict) -> list[str]:
    """Median step time and the spread of the timing passes' medians (range / median, %)."""
    med = rec.get("bench_step_us_median")
    if med is None:  # not timed: the closed-loop figure, no spread
        return [fmt(rec.get("step_time_us_median"), 1), "—"]
    lo, hi = rec.get("bench_step_us_min"), rec.get("bench_step_us_max")
    spread = 100.0 * (hi - lo) / med if lo is not None and hi is not None and med > 0 else None
    return [fmt(med, 1), fmt(spread, 1)]


def run_row(rec: dict) -> list[str]:
    """One run as a table row (RUN_COLUMNS)."""
    return [rec["problem"], rec["controller"], rec["status"], "yes" if succeeded(rec) else "no",
            fmt(rec.get("time_to_converge_s"), 2), fmt(rec.get("final_error_px"), 2),
            fmt(rec.get("max_retreat_m"), 4), fmt(rec.get("min_image_margin_px"), 1),
            fmt(rec.get("min_joint_margin_rad"), 3), fmt(rec.get("visibility_violation_px"), 2),
            fmt(rec.get("retreat_violation_m"), 4), fmt(rec.get("joint_limit_violation_rad"), 4),
            *(_plant_cell(rec.get(k), k, d) for _, _, _, k, d in PLANT_COLUMNS), *step_cells(rec)]


def runs_table(records: list[dict], title: str = "Runs: one row per problem and controller") -> Table:
    """Every run, in grid order; runs that did not succeed are marked."""
    return Table(title, list(RUN_COLUMNS), [run_row(r) for r in records],
                 ["ok" if succeeded(r) else "fail" for r in records],
                 note="joint-limit margin: smallest distance of any joint to the model's limits over the run "
                      "(— for the free camera); violations: how far a [limits] bound was exceeded (0 if never); "
                      "step median: the controller's step (CPU time) in the single-process timing pass, median of "
                      "the passes' medians; spread: the range of the passes' medians over their median.")


def failures_table(records: list[dict]) -> Table:
    """The message of every run that ended in a failure status or an error."""
    rows = []
    for r in records:
        if r["status"] not in ("converged", "timeout"):
            text = r.get("message") or r.get("error") or ""
            rows.append([r["problem"], r["controller"], r["status"], text.splitlines()[0][:200] if text else ""])
    return Table("Failed runs and their messages", ["problem", "controller", "status", "message"], rows,
                 ["fail"] * len(rows))


def cpu_name() -> str:
    """The CPU model (from /proc/cpuinfo on Linux), with the core count."""
    name = ""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.lower().startswith("model name"):
                    name = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return f"{name or platform.processor() or platform.machine()} ({os.cpu_count()} logical cores)"


def package_versions() -> dict[str, str]:
    """Versions of the packages that matter for the results."""
    out = {}
    for name in PACKAGES:
        try:
            out[name] = version(name)
        except PackageNotFoundError:
            out[name] = "not installed"
    return out


def metadata(settings: dict[str, Any]) -> list[tuple[str, str]]:
    """The report header: version, date, machine, Python and package versions, the settings."""
    from .. import __version__

    rows = [("vservo", __version__), ("date (UTC)", datetime.now(UTC).strftime("%Y-%m-%d %H:%M:%S")),
            ("CPU", cpu_name()), ("Python", f"{sys.version.split()[0]} ({platform.python_implementation()}, "
                                            f"{platform.system()} {platform.machine()})"),
            ("packages", ", ".join(f"{k} {v}" for k, v in package_versions().items()))]
    rows.extend((k, str(v)) for k, v in settings.items())
    return rows
