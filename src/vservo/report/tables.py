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
from collections.abc import Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from importlib.metadata import PackageNotFoundError, version
from typing import TYPE_CHECKING, Any

import pandas as pd

from ..sweep.summary import (
    ALL_STATUSES,
    NO_METRICS,
    PENALTY_FACTOR,
    STEP_SHIFT_US,
    TIME_SHIFT_S,
    controller_table,
    hard_limits_kept,
    penalised_times,
    shifted_geometric_mean,
)

if TYPE_CHECKING:
    from ..problem import Problem

__all__ = ["ALL_STATUSES", "PENALTY_FACTOR", "Table", "constrained_tables", "failures_table", "metadata",
           "perception_tables", "perception_variants", "problem_variants", "runs_table", "shifted_geometric_mean",
           "summary_tables"]

PACKAGES = ("numpy", "scipy", "pin", "example-robot-data-loaders", "casadi", "qpsolvers", "osqp", "daqp",
            "proxsuite", "clarabel", "opencv-python-headless", "numba", "mujoco", "matplotlib", "pandas", "tqdm")


@dataclass
class Table:
    """A titled table of text cells; ``row_classes`` mark rows (``fail``) for the HTML styling.

    ``groups`` (HTML only): (label, span) over consecutive columns, drawn as a header row above them ("":
    ungrouped); ``short``: the column headers shown under their group (default: ``columns``), the full
    name staying in each header's tooltip. Markdown and tests read ``columns``.
    """

    title: str
    columns: list[str]
    rows: list[list[str]]
    row_classes: list[str] = field(default_factory=list)
    note: str = ""
    groups: list[tuple[str, int]] = field(default_factory=list)
    short: list[str] = field(default_factory=list)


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


# Plant and perception metrics (docs/metrics.md): (summary column, summary title, runs-table title, record key, digits).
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
    ("peak_jerk_ratio_max", "peak jerk / limit, max", "peak jerk / limit", "peak_jerk_ratio", 2),
    ("peak_cartesian_ratio_max", "peak Cartesian / limit, max", "peak Cartesian / limit", "peak_cartesian_ratio", 2),
    ("clipped_fraction_mean", "clipped robot periods, mean (%)", "clipped robot periods (%)", "clipped_fraction", 2),
    ("max_clip_excess_max", "largest clip change, max", "largest clip change", "max_clip_excess", 3),
)
# Their headers under a "plant and perception" group of the HTML tables (same order).
PLANT_SHORT = ("velocity / limit", "accel. / limit", "speed (m/s)", "angular speed (rad/s)", "saturated steps (%)",
               "detection p99 (px)", "frames missing", "jerk / limit", "Cartesian / limit", "clipped periods (%)",
               "largest clip")


def _plant_cell(value: Any, key: str, digits: int) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "—"
    if key.startswith(("saturated_fraction", "clipped_fraction")):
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
                     str(int(s["retreat_violations"])), str(int(s["joint_violations"])),
                     f"{int(s.get('kept_by_controller', 0))}/{int(s['runs'])}", fmt(s["sgm_time_s"], 2),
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
            "do; saturated steps: the share of steps in which the plant scaled the command down; clipped robot "
            "periods: the share of the robot's own periods in which the clip actuator changed the command, the "
            "largest clip change its largest change of a component relative to the velocity limit; hard limits "
            "kept by the controller: runs in which no command asked beyond a velocity, acceleration, jerk or "
            "Cartesian limit, the plant repaired none, and no joint passed its position limit (a bound counts as "
            "kept by a controller only where the plant did not repair its commands); '—': not measured (no "
            "limit); under ideal perception the detection error is the problem's pixel noise.")
    return [
        Table("Summary per controller",
              ["controller", "success", "success rate (%)", "visibility violations", "retreat violations",
               "joint-limit violations", "hard limits kept by the controller",
               "time to converge, sgm (s)", "time norm.", "step time, sgm (us)",
               "step time norm.", *(t for _, t, _, _, _ in PLANT_COLUMNS)], rows, note=note,
              groups=[("", 1), ("success", 2), ("runs violating", 3), ("hard limits", 1),
                      ("time to converge, sgm", 2), ("step time, sgm", 2),
                      ("plant and perception, worst run", len(PLANT_COLUMNS))],
              short=["controller", "count", "rate (%)", "visibility", "retreat", "joint limits", "kept by controller",
                     "s", "norm.", "µs", "norm.", *PLANT_SHORT[:4], "saturated steps, mean (%)", *PLANT_SHORT[5:]]),
        Table("Run status counts per controller", ["controller", *statuses], counts,
              note="status: how each run ended (metrics contract); 'error': the run raised before or outside "
                   "the controller's steps (see the run's message); 'failed': the harness lost the run (its "
                   "worker died on every attempt), a plain rerun runs it again."),
    ]


def constrained_tables(records: list[dict], controllers: Sequence[str], problems: Sequence[Problem]) -> list[Table]:
    """Per controller, its successes on the problems tagged ``constrained`` (one bound decides each:
    problems/generate/constrained.py) and the ones it fails; [] when the report has none."""
    names = {p.content_hash() for p in problems if "constrained" in p.tags}
    recs = [r for r in records if r.get("problem_hash") in names]
    if not recs:
        return []
    rows = []
    for c in controllers:
        mine = [r for r in recs if r["controller"] == c]
        failed = sorted(r["problem"] for r in mine if not succeeded(r))
        rows.append([c, f"{len(mine) - len(failed)}/{len(mine)}", ", ".join(failed) or "—"])
    return [Table("Constrained problems (one bound decides each)", ["controller", "success", "failed on"], rows,
                  note="the problems tagged 'constrained' (problems/constrained/): each description says which "
                       "bound it tests and why a classic law fails there.")]


# The runs tables show the plant columns up to the perception's; the four hard-limit columns (jerk, Cartesian,
# clipped periods, largest clip) are summarised per run as "kept by the controller" (all in results.csv).
RUN_PLANT_COLUMNS = PLANT_COLUMNS[:7]
RUN_COLUMNS = ["problem", "controller", "status", "success", "hard limits kept by the controller",
               "time to converge (s)", "final error (px)",
               "max retreat (m)", "min image margin (px)", "joint-limit margin (rad)", "max view angle (deg)",
               "visibility violation (px)", "retreat violation (m)", "joint violation (rad)", "look-ahead (s)",
               *(t for _, _, t, _, _ in RUN_PLANT_COLUMNS), "step median (us)", "step spread (%)"]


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
            "yes" if hard_limits_kept(rec) else "no",
            fmt(rec.get("time_to_converge_s"), 2), fmt(rec.get("final_error_px"), 2),
            fmt(rec.get("max_retreat_m"), 4), fmt(rec.get("min_image_margin_px"), 1),
            fmt(rec.get("min_joint_margin_rad"), 3), fmt(rec.get("max_view_angle_deg"), 1),
            fmt(rec.get("visibility_violation_px"), 2), fmt(rec.get("retreat_violation_m"), 4),
            fmt(rec.get("joint_limit_violation_rad"), 4), fmt(rec.get("lookahead_s"), 2),
            *(_plant_cell(rec.get(k), k, d) for _, _, _, k, d in RUN_PLANT_COLUMNS), *step_cells(rec)]


# The HTML header of the runs tables: groups over RUN_COLUMNS and the headers under them.
RUN_GROUPS = [("", 5), ("outcome", 2), ("over the run", 4), ("[limits] violated by", 3), ("", 1),
              ("plant and perception, peak", len(RUN_PLANT_COLUMNS)), ("step time", 2)]
RUN_SHORT = ["problem", "controller", "status", "success", "limits kept", "time to converge (s)", "final error (px)",
             "max retreat (m)", "min image margin (px)", "min joint margin (rad)", "max view angle (°)",
             "visibility (px)", "retreat (m)",
             "joints (rad)", "look-ahead (s)", *PLANT_SHORT[:len(RUN_PLANT_COLUMNS)], "median (µs)", "spread (%)"]


def runs_table(records: list[dict], title: str = "Runs: one row per problem and controller") -> Table:
    """Every run, in grid order; runs that did not succeed are marked."""
    return Table(title, list(RUN_COLUMNS), [run_row(r) for r in records],
                 ["ok" if succeeded(r) else "fail" for r in records], groups=list(RUN_GROUPS), short=list(RUN_SHORT),
                 note="limits kept: no command beyond a velocity, acceleration, jerk or Cartesian limit and none "
                      "the plant repaired (the peaks and clipped periods are in results.csv and the summary); "
                      "joint-limit margin: smallest distance of any joint to the model's limits over the run "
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


# --- ideal vs rendered perception (issue 12.5) ------------------------------------------------------
IDEAL = "ideal"


def perception_variants(problems: Sequence[tuple[str, str, str]]) -> dict[str, tuple[str, str]]:
    """Pair rendered problems with the ideal problems they render: ``{key: (case, label)}``.

    ``problems``: ``(key, name, perception mode)`` per compared problem (key: the content hash the
    records carry). A problem with ``[perception] mode = "rendered"`` named ``<case>-<label>``, where
    ``<case>`` is the name of a compared problem under ideal perception, is the variant ``label`` of
    that case (problems/generate/perception.py names its variants ``<case>-rendered`` and
    ``<case>-harsh``); the longest such case wins. The ideal problem gets the label ``"ideal"``.
    Problems that pair with nothing are absent; no pair at all gives ``{}``.
    """
    ideal = {name: key for key, name, mode in problems if mode != "rendered"}
    out: dict[str, tuple[str, str]] = {}
    for key, name, mode in problems:
        if mode != "rendered":
            continue
        cases = [c for c in ideal if name.startswith(c + "-") and len(name) > len(c) + 1]
        if not cases:
            continue
        case = max(cases, key=len)
        out[key] = (case, name[len(case) + 1:])
        out[ideal[case]] = (case, IDEAL)
    return out


def problem_variants(problems: Sequence[Any]) -> dict[str, tuple[str, str]]:
    """:func:`perception_variants` of loaded problems (``content_hash()``, ``name``, ``perception.mode``)."""
    return perception_variants([(p.content_hash(), p.name, p.perception.mode) for p in problems])


def _variant_cell(rec: dict | None) -> str:
    if rec is None:
        return "—"
    if succeeded(rec):
        return f"ok {fmt(rec.get('time_to_converge_s'), 2)} s"
    if rec["status"] == "converged":
        return "converged, bound violated"
    return str(rec["status"])


def perception_tables(records: list[dict], controllers: list[str],
                      variants: dict[str, tuple[str, str]]) -> list[Table]:
    """"Ideal vs rendered perception": per controller and perception variant, the successes, the time to
    converge (shifted geometric mean, failures penalised) over the cases compared in every variant, the
    median over runs of the detection error's p99 and the frames missing in total; then per case and
    controller each variant's outcome side by side. ``variants``: :func:`perception_variants`. Empty
    (no table) when no rendered problem pairs with an ideal one."""
    labels = list(dict.fromkeys([IDEAL, *(lab for _, lab in variants.values() if lab != IDEAL)]))
    if len(labels) < 2:
        return []
    cell: dict[tuple[str, str, str], dict] = {}  # (case, label, controller) -> record
    for r in records:
        if r.get("problem_hash") in variants:
            case, label = variants[r["problem_hash"]]
            cell[(case, label, r["controller"])] = r
    cases = list(dict.fromkeys(case for case, _ in variants.values()))
    by_case = {case: {lab for c, lab in variants.values() if c == case} for case in cases}
    common = [case for case in cases if by_case[case] >= set(labels)]
    rows = []
    for c in controllers:
        row = [c]
        for label in labels:
            recs = [cell[k] for k in ((case, label, c) for case in common) if k in cell]
            df = pd.DataFrame(recs) if recs else pd.DataFrame(columns=["status", "converged", "t_max"])
            times = penalised_times(df).dropna() if recs else pd.Series(dtype=float)
            det = pd.to_numeric(df.get("detection_error_px_p99", pd.Series(dtype=float)), errors="coerce").dropna()
            missing = pd.to_numeric(df.get("frames_missing", pd.Series(dtype=float)), errors="coerce").dropna()
            row += [f"{sum(succeeded(x) for x in recs)}/{len(recs)}",
                    fmt(shifted_geometric_mean(times.to_numpy(), TIME_SHIFT_S) if len(times) else math.nan, 2),
                    fmt(float(det.median()) if len(det) else math.nan, 2),
                    str(int(missing.sum())) if len(missing) else "—"]
        rows.append(row)
    columns = ["controller"]
    for label in labels:
        columns += [f"{label}: success", f"{label}: time to converge, sgm (s)", f"{label}: detection error p99 (px)",
                    f"{label}: frames missing"]
    summary = Table("Ideal vs rendered, per controller", columns, rows, note=(
        f"the same {len(common)} case(s) under each perception: 'ideal' = exact projections (plus the problem's "
        "pixel noise), the others rendered, detected and undistorted (problem names <case>-<variant>, "
        "[perception] mode = \"rendered\"); success = converged with every [limits] bound respected; time to "
        f"converge: shifted geometric mean (shift {TIME_SHIFT_S:g} s), a run that did not succeed counting "
        f"{PENALTY_FACTOR:g} x t_max; detection error p99: the median over the runs of each run's 99th "
        "percentile; frames missing: total over the runs."))
    side_rows, classes = [], []
    for case in cases:
        for c in controllers:
            got: list[dict | None] = [cell.get((case, label, c)) for label in labels]
            if all(r is None for r in got):
                continue
            side_rows.append([case, c, *(_variant_cell(r) for r in got)])
            ideal_ok = got[0] is not None and succeeded(got[0])
            lost = ideal_ok and any(r is not None and not succeeded(r) for r in got[1:])
            classes.append("fail" if lost else "")
    side = Table("Ideal vs rendered, per case", ["case", "controller", *labels], side_rows, classes,
                 note="each cell: 'ok' and the time to converge when the run succeeded, else how it ended; "
                      "marked: the run succeeded under ideal perception but not under a rendered one; "
                      "'—': not compared.")
    return [summary, side]
