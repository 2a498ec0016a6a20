"""Sweep throughput (runs/s) on a small standard sweep: 1 and 2 local workers, and Dask with 2 workers.

    .venv/bin/python benchmarks/sweep_throughput.py [--gains 6] [--t-max 2.0] [--json OUT.json]

The sweep: the free-camera problems of the seed, Gans and Monte-Carlo sets, the classic IBVS law,
a grid of gains. Each configuration runs the same sweep into a fresh results file. Two rates:
``end-to-end`` (the whole ``vservo.sweep.run`` call: worker or cluster start-up included) and
``steady`` (runs committed per second between the first and the last commit, start-up excluded).
Configurations are interleaved and repeated (``--repeat``); the table keeps each one's best repetition.
Goals (issue 6): 2 local workers >= 1.6x one; Dask within 20% of local at 2 workers.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import vservo
import vservo.sweep as sweep
from vservo.sweep.spec import parse_spec

ROOT = Path(__file__).resolve().parents[1]


def standard_spec(gains: int, t_max: float) -> sweep.SweepSpec:
    return parse_spec({
        "sweep": {"name": "throughput", "controllers": ["ibvs"],
                  "problems": ["problems/seed/rotz-90.toml", "problems/gans/gans-rotz-*.toml",
                               "problems/montecarlo/free-mc-*.toml"]},
        "grid": {"controller.gain": {"logspace": [0.5, 4.0, gains]}, "sim.t_max": [t_max]},
    }, base_dir=ROOT)


def measure(spec: sweep.SweepSpec, executor: str, workers: int) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        df = sweep.run(spec, Path(tmp) / "r.sqlite", executor=executor, workers=workers, progress=False)
        wall = time.perf_counter() - t0
    n = len(df)
    done = df["finished_at"].sort_values().to_numpy()
    steady = (n - 1) / (done[-1] - done[0]) if n > 1 and done[-1] > done[0] else float("nan")
    bad = int(df["status"].isin(["error", "failed"]).sum())
    return {"executor": executor, "workers": workers, "runs": n, "wall_s": wall, "end_to_end_runs_per_s": n / wall,
            "steady_runs_per_s": steady, "errors": bad, "run_wall_s_median": float(df["wall_time_s"].median())}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--gains", type=int, default=6, help="gain values in the grid (runs = 22 problems x gains)")
    ap.add_argument("--t-max", type=float, default=2.0, help="simulated seconds per run")
    ap.add_argument("--repeat", type=int, default=3, help="repetitions of each configuration (best kept)")
    ap.add_argument("--json", help="also write the results as JSON")
    args = ap.parse_args()
    spec = standard_spec(args.gains, args.t_max)
    n_runs = len(sweep.expand(spec))
    print(f"vservo {vservo.__version__}, Python {platform.python_version()}, {os.cpu_count()} cores, "
          f"load average {os.getloadavg()[0]:.2f}; sweep: {n_runs} runs ({len(spec.problems)} problems x "
          f"{args.gains} gains, t_max {args.t_max} s)", flush=True)
    configs = [("local", 1), ("local", 2), ("dask", 2)]
    # The machine may be shared: configurations are interleaved, and each keeps its best repetition.
    best: dict[tuple[str, int], dict] = {}
    for rep in range(args.repeat):
        for ex, n in configs:
            r = measure(spec, ex, n)
            print(f"  repetition {rep + 1}: {ex} x{n}: {r['steady_runs_per_s']:.2f} runs/s steady, "
                  f"{r['end_to_end_runs_per_s']:.2f} end-to-end", flush=True)
            if (ex, n) not in best or r["steady_runs_per_s"] > best[(ex, n)]["steady_runs_per_s"]:
                best[(ex, n)] = r
    rows = [best[c] for c in configs]
    print(f"\n{'executor':<8} {'workers':>7} {'runs':>5} {'wall s':>8} {'runs/s e2e':>11} {'runs/s steady':>14} "
          f"{'errors':>6}")
    for r in rows:
        print(f"{r['executor']:<8} {r['workers']:>7} {r['runs']:>5} {r['wall_s']:>8.2f} "
              f"{r['end_to_end_runs_per_s']:>11.2f} {r['steady_runs_per_s']:>14.2f} {r['errors']:>6}")
    one, two, dask = rows
    for label, key in (("end-to-end", "end_to_end_runs_per_s"), ("steady", "steady_runs_per_s")):
        print(f"{label}: 2 workers / 1 = {two[key] / one[key]:.2f}x (goal >= 1.6); "
              f"dask / local at 2 workers = {dask[key] / two[key]:.2f} (goal >= 0.8)")
    print(f"load average after: {os.getloadavg()[0]:.2f}")
    if args.json:
        Path(args.json).write_text(json.dumps({"runs": n_runs, "results": rows}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
