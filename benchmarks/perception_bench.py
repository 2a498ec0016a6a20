"""Rendered perception per frame at 640x480 (render, detect + undistort, per detector) and per closed-loop step.

    PYTHONPATH=src python benchmarks/perception_bench.py [--frames 300] [--problem PATH] [--before REV]
                                                         [--fresh] [--loop-repeat 2] [--no-loop]
                                                         [--loop-detectors aruco,corners,dots]

The camera of problems/perception/rotz-90-rendered.toml (AprilTag 36h11, 0.2 m at 1 m, noise 2,
blur 0.7 px, mild lens) turns about its optical axis at 0.5 rad/s and drifts sideways, one frame
per 10 ms; the dots row paints dots at the same 4 points. Prints medians and p99 in microseconds.

``--before REV`` also loads ``src/vservo/perception`` as it is at git revision REV (e.g. ``main``)
and times it on the same frames, interleaved frame by frame with the working tree's, then prints
the ratios now/before; ``--fresh`` adds the working tree's sensor without its noise bank (fresh noise
every frame), on the same frames too. The closed-loop tables (skipped with ``--no-loop``; one per
``--loop-detectors`` entry) time whole ``qp`` runs of the problem with ideal and with rendered
perception (with ``--before``, also with REV's sensor), interleaved, and print the median over the
repetitions of each rendered run's wall time per step over the ideal run's of the same repetition.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import platform
import subprocess
import sys
import tempfile
from pathlib import Path
from types import ModuleType
from typing import Any

from vservo.perception import RenderedSensor
from vservo.perception_bench import (
    DEFAULT_PROBLEM,
    DETECTOR_PATTERNS,
    closed_loop_cost,
    detector_overrides,
    detector_problems,
    time_sensors,
)

ROOT = Path(__file__).resolve().parents[1]


def load_revision(rev: str) -> tuple[ModuleType, str]:
    """REV's ``vservo.perception``, imported as ``vservo._perception_before`` from a temporary copy."""
    commit = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", rev], capture_output=True, text=True,
                            check=True).stdout.strip()
    names = subprocess.run(["git", "-C", str(ROOT), "ls-tree", "--name-only", f"{rev}:src/vservo/perception"],
                           capture_output=True, text=True, check=True).stdout.split()
    pkg = Path(tempfile.mkdtemp(prefix="perception_before_")) / "_perception_before"
    pkg.mkdir()
    for name in names:
        if name.endswith(".py"):
            text = subprocess.run(["git", "-C", str(ROOT), "show", f"{rev}:src/vservo/perception/{name}"],
                                  capture_output=True, text=True, check=True).stdout
            (pkg / name).write_text(text)
    spec = importlib.util.spec_from_file_location("vservo._perception_before", pkg / "__init__.py",
                                                  submodule_search_locations=[str(pkg)])
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules["vservo._perception_before"] = module
    spec.loader.exec_module(module)
    return module, commit


def _err(row: dict[str, Any]) -> float:
    e = row["detection_error_px"]
    return e["median"] if e else float("nan")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=300)
    parser.add_argument("--problem", default=str(DEFAULT_PROBLEM))
    parser.add_argument("--before", metavar="REV", help="also time src/vservo/perception at git revision REV")
    parser.add_argument("--fresh", action="store_true",
                        help="also time the working tree's sensor drawing fresh noise per frame (no noise bank)")
    parser.add_argument("--loop-repeat", type=int, default=2, help="closed-loop runs of each kind (default 2)")
    parser.add_argument("--no-loop", action="store_true", help="skip the closed-loop table")
    parser.add_argument("--loop-detectors", default="aruco", metavar="LIST",
                        help="comma-separated detectors to time closed loops with (default aruco; "
                             f"any of {','.join(DETECTOR_PATTERNS)})")
    parser.add_argument("--json", action="store_true", help="print the rows as JSON")
    args = parser.parse_args()
    before, commit = load_revision(args.before) if args.before else (None, "")
    rows: list[dict[str, Any]] = []
    for problem in detector_problems(args.problem):
        sensors: dict[str, Any] = {"now": RenderedSensor(problem)}
        if args.fresh:
            sensors["fresh"] = RenderedSensor(problem, noise_bank=False)
        if before is not None:
            sensors["before"] = before.RenderedSensor(problem)
        timed = time_sensors(problem, sensors, args.frames)
        rows.append({"detector": problem.perception.detector, **{k: v for k, v in timed.items()}})
    loops = []
    if not args.no_loop:
        makers: dict[str, Any] = {"now": None}
        if before is not None:
            makers["before"] = before.RenderedSensor
        for detector in args.loop_detectors.split(","):
            loops.append(closed_loop_cost(args.problem, "qp", args.loop_repeat, makers,
                                          detector_overrides(detector.strip())))
    if args.json:
        print(json.dumps({"before": commit or None, "rows": rows, "closed_loops": loops}, indent=2))
        return
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    first = rows[0]["now"]
    against = f"; before = {args.before} ({commit}), interleaved" if commit else ""
    print(f"# {platform.processor() or platform.machine()}, {os.cpu_count()} cores, load {load:.1f}; "
          f"{first['image']}, {args.frames} frames{against}")
    print("microseconds per frame; p10 shows the cost when the process has a core to itself")
    print(f"{'detector':10s} {'':6s} {'render med':>11s} {'p10':>6s} {'detect med':>11s} {'p10':>6s} "
          f"{'total med':>10s} {'p10':>6s} {'p99':>7s} {'missing':>8s} {'error med px':>13s}")
    for row in rows:
        for which in ("before", "fresh", "now"):
            if which not in row:
                continue
            r = row[which]
            ren, det, tot = r["render"], r["detect"], r["total"]
            print(f"{row['detector']:10s} {which:6s} {ren['median_us']:11.0f} {ren['p10_us']:6.0f} "
                  f"{det['median_us']:11.0f} {det['p10_us']:6.0f} {tot['median_us']:10.0f} {tot['p10_us']:6.0f} "
                  f"{tot['p99_us']:7.0f} {r['frames_missing']:8d} {_err(r):13.4f}")
        if "before" in row:
            b, n = row["before"], row["now"]
            print(f"{row['detector']:10s} {'ratio':6s} " + " ".join(
                f"{n[k]['median_us'] / b[k]['median_us']:11.2f} {n[k]['p10_us'] / b[k]['p10_us']:6.2f}"
                for k in ("render", "detect")) + f" {n['total']['median_us'] / b['total']['median_us']:10.2f} "
                f"{n['total']['p10_us'] / b['total']['p10_us']:6.2f}   (now / before)")
    for loop in loops:
        print(f"\nclosed loop, qp on {loop['problem']} ({loop['detector']}): wall time per step, {args.loop_repeat} "
              f"repetitions of an ideal run and each rendered one, interleaved")
        print(f"  ideal  {loop['ms_per_step']['ideal']:.3f} ms a step (median)")
        for which, ratio in loop["ratio"].items():
            statuses = sorted({r["status"] for r in loop["runs"][which]})
            print(f"  {which:6s} {loop['ms_per_step'][which]:.3f} ms a step; rendered/ideal {ratio:.1f}x "
                  f"(median over the repetitions)  ({', '.join(statuses)})")

if __name__ == "__main__":
    main()
