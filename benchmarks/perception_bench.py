"""Rendered perception per frame at 640x480: render, detect (+ undistort) and their sum, per detector.

    PYTHONPATH=src python benchmarks/perception_bench.py [--frames 300] [--problem PATH]

The camera of problems/perception/rotz-90-rendered.toml (AprilTag 36h11, 0.2 m at 1 m, noise 2,
blur 0.7 px, mild lens) turns about its optical axis at 0.5 rad/s and drifts sideways, one frame
per 10 ms; the dots row paints dots at the same 4 points. Prints medians and p99 in microseconds.
"""

from __future__ import annotations

import argparse
import json
import os
import platform

from vservo.perception.bench import DEFAULT_PROBLEM, perception_rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=300)
    parser.add_argument("--problem", default=str(DEFAULT_PROBLEM))
    parser.add_argument("--json", action="store_true", help="print the rows as JSON")
    args = parser.parse_args()
    rows = perception_rows(args.problem, args.frames)
    if args.json:
        print(json.dumps(rows, indent=2))
        return
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"# {platform.processor() or platform.machine()}, {os.cpu_count()} cores, load {load:.1f}; "
          f"{rows[0]['image']}, {args.frames} frames")
    print("microseconds per frame; p10 shows the cost when the process has a core to itself")
    print(f"{'detector':10s} {'render med':>11s} {'p10':>6s} {'detect med':>11s} {'p10':>6s} {'total med':>10s} "
          f"{'p10':>6s} {'p99':>7s} {'missing':>8s} {'error med px':>13s}")
    for r in rows:
        err = r["detection_error_px"]
        ren, det, tot = r["render"], r["detect"], r["total"]
        print(f"{r['detector']:10s} {ren['median_us']:11.0f} {ren['p10_us']:6.0f} {det['median_us']:11.0f} "
              f"{det['p10_us']:6.0f} {tot['median_us']:10.0f} {tot['p10_us']:6.0f} {tot['p99_us']:7.0f} "
              f"{r['frames_missing']:8d} {(err['median'] if err else float('nan')):13.3f}")


if __name__ == "__main__":
    main()
