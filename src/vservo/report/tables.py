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

import numpy as np

from ..metrics import JOINT_TOL_RAD, MARGIN_TOL_PX, RETREAT_TOL_M
from ..trajectory import STATUSES
from .compare import ERROR_STATUS

PENALTY_FACTOR = 2.0  # a run that did not succeed counts as PENALTY_FACTOR * t_max in time to converge
TIME_SHIFT_S = 1.0  # shift of the geometric mean of times to converge
STEP_SHIFT_US = 10.0  # shift of the geometric mean of step times
PACKAGES = ("numpy", "scipy", "pin", "example-robot-data-loaders", "casadi", "qpsolvers", "osqp", "daqp",
            "proxsuite", "clarabel", "matplotlib", "pandas", "tqdm")
ALL_STATUSES = (*STATUSES, ERROR_STATUS)


@dataclass
class Table:
    """A titled table of text cells; ``row_classes`` mark rows (``fail``) for the HTML styling."""

    title: str
    columns: list[str]
    rows: list[list[str]]
    row_classes: list[str] = field(default_factory=list)
    note: str = ""


def shifted_geometric_mean(values: list[float] | np.ndarray, shift: float) -> float:
    """exp(mean(log(x + shift))) - shift: a mean of ratios that small values cannot dominate."""
    x = np.asarray(values, dtype=float)
    if x.size == 0:
        return math.nan
    return float(np.exp(np.mean(np.log(x + shift))) - shift)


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


def violations(rec: dict) -> dict[str, bool]:
    """Which bounds a run violated beyond the numerical tolerance of the metrics contract."""
    if rec["status"] == ERROR_STATUS:
        return {"visibility": False, "retreat": False, "joints": False}
    return {"visibility": (rec["visibility_violation_px"] or 0.0) > MARGIN_TOL_PX,
            "retreat": (rec["retreat_violation_m"] or 0.0) > RETREAT_TOL_M,
            "joints": (rec["joint_limit_violation_rad"] or 0.0) > JOINT_TOL_RAD}


def penalised_time(rec: dict, t_max: float) -> float:
    """Time to converge of a successful run, else the penalty time."""
    if succeeded(rec) and rec.get("time_to_converge_s") is not None:
        return float(rec["time_to_converge_s"])
    return PENALTY_FACTOR * t_max


def controller_summary(records: list[dict], controllers: list[str], t_max: dict[str, float]) -> dict[str, dict]:
    """Per controller: counts, success rate, violation counts and the shifted geometric means."""
    out: dict[str, dict] = {}
    for c in controllers:
        recs = [r for r in records if r["controller"] == c]
        times = [penalised_time(r, t_max[r["problem_hash"]]) for r in recs]
        steps = [r["step_time_us"]["median"] for r in recs
                 if r["status"] != ERROR_STATUS and r.get("steps") and r.get("step_time_us")]
        v = [violations(r) for r in recs]
        out[c] = {
            "runs": len(recs), "success": sum(succeeded(r) for r in recs),
            "status": {s: sum(r["status"] == s for r in recs) for s in ALL_STATUSES},
            "visibility": sum(x["visibility"] for x in v), "retreat": sum(x["retreat"] for x in v),
            "joints": sum(x["joints"] for x in v),
            "sgm_time_s": shifted_geometric_mean(times, TIME_SHIFT_S),
            "sgm_step_us": shifted_geometric_mean(steps, STEP_SHIFT_US) if steps else math.nan,
        }
    for key in ("sgm_time_s", "sgm_step_us"):
        vals = [s[key] for s in out.values() if math.isfinite(s[key])]
        best = min(vals) if vals else math.nan
        for s in out.values():
            s[key + "_norm"] = s[key] / best if math.isfinite(s[key]) and best > 0 else math.nan
    return out


def summary_tables(records: list[dict], controllers: list[str], t_max: dict[str, float]) -> list[Table]:
    """The per-controller summary and the status counts."""
    summ = controller_summary(records, controllers, t_max)
    rows, counts = [], []
    for c in controllers:
        s = summ[c]
        rate = 100.0 * s["success"] / s["runs"] if s["runs"] else math.nan
        rows.append([c, f"{s['success']}/{s['runs']}", fmt(rate, 1), str(s["visibility"]), str(s["retreat"]),
                     str(s["joints"]), fmt(s["sgm_time_s"], 2), fmt(s["sgm_time_s_norm"], 2),
                     fmt(s["sgm_step_us"], 1), fmt(s["sgm_step_us_norm"], 2)])
        counts.append([c, *(str(s["status"][st]) for st in ALL_STATUSES)])
    note = (f"success = converged with every [limits] bound respected; time to converge: shifted geometric mean "
            f"(shift {TIME_SHIFT_S:g} s) over all runs, a run that did not succeed counting as "
            f"{PENALTY_FACTOR:g} x its t_max; step time: shifted geometric mean (shift {STEP_SHIFT_US:g} us) of each "
            "run's median controller compute time; 'norm.' = ratio to the best controller (1.00 = best).")
    return [
        Table("Summary per controller",
              ["controller", "success", "success rate (%)", "visibility violations", "retreat violations",
               "joint-limit violations", "time to converge, sgm (s)", "time norm.", "step time, sgm (us)",
               "step time norm."], rows, note=note),
        Table("Run status counts per controller", ["controller", *ALL_STATUSES], counts,
              note="status: how each run ended (metrics contract); 'error': the run raised before or outside "
                   "the controller's steps (see the run's message)."),
    ]


RUN_COLUMNS = ["problem", "controller", "status", "success", "time to converge (s)", "final error (px)",
               "max retreat (m)", "min image margin (px)", "joint-limit margin (rad)",
               "visibility violation (px)", "retreat violation (m)", "joint violation (rad)",
               "step median (us)", "step p99 (us)"]


def run_row(rec: dict) -> list[str]:
    """One run as a table row (RUN_COLUMNS)."""
    st = rec.get("step_time_us") or {}
    return [rec["problem"], rec["controller"], rec["status"], "yes" if succeeded(rec) else "no",
            fmt(rec.get("time_to_converge_s"), 2), fmt(rec.get("final_error_px"), 2),
            fmt(rec.get("max_retreat_m"), 4), fmt(rec.get("min_image_margin_px"), 1),
            fmt(rec.get("min_joint_margin_rad"), 3), fmt(rec.get("visibility_violation_px"), 2),
            fmt(rec.get("retreat_violation_m"), 4), fmt(rec.get("joint_limit_violation_rad"), 4),
            fmt(st.get("median"), 1), fmt(st.get("p99"), 1)]


def runs_table(records: list[dict], title: str = "Runs: one row per problem and controller") -> Table:
    """Every run, in grid order; runs that did not succeed are marked."""
    return Table(title, list(RUN_COLUMNS), [run_row(r) for r in records],
                 ["ok" if succeeded(r) else "fail" for r in records],
                 note="joint-limit margin: smallest distance of any joint to the model's limits over the run "
                      "(— for the free camera); violations: how far a [limits] bound was exceeded (0 if never).")


def failures_table(records: list[dict]) -> Table:
    """The message of every run that ended in a failure status or an error."""
    rows = [[r["problem"], r["controller"], r["status"], (r.get("message") or "").splitlines()[0][:200]
             if r.get("message") else ""]
            for r in records if r["status"] not in ("converged", "timeout")]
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
