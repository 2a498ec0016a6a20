"""The twin's speed: simulated seconds per wall-clock second of the real-robot loop on MuJoCo.

    .venv/bin/python benchmarks/twin_bench.py [--problem PATH ...] [--repeat 3] [--json OUT.json]

Each problem (default: the ``twin`` suite, 320x240 images at 30 Hz) runs ``ibvs`` (gain 2) through
``vservo.twin.loop.run_twin`` (``vservo.simulate`` on the twin): per period one MuJoCo render (EGL, else OSMesa,
unless ``MUJOCO_GL`` says otherwise), one detection, one controller step and 1 ms physics substeps.
Reported per problem: the median over the repeats of the real-time factor (simulated s / wall s; the
goal is >= 0.5) and of the time per period spent rendering + detecting, in the controller, and in
the rest of the loop (the arm's physics, the actuator, the kinematics the loop records).
``--compare ibvs,qp,mpc`` adds, per problem and controller, the kinematic plant beside the twin:
times to converge, peak joint speeds, the twin's velocity tracking error (rad/s).
The detector is the perception stream's (``Detector.from_problem``).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
from pathlib import Path
from typing import Any

from vservo.twin.gl import choose_backend  # noqa: E402 (before mujoco: EGL, then OSMesa, unless MUJOCO_GL is set)

choose_backend()

from vservo.controllers import make_controller  # noqa: E402
from vservo.problem import load_problem  # noqa: E402
from vservo.suites import suite_files  # noqa: E402
from vservo.twin.loop import run_twin  # noqa: E402


def bench(paths: list[Path], repeat: int) -> dict[str, Any]:
    rows: dict[str, Any] = {}
    for path in paths:
        problem = load_problem(path)
        runs = [run_twin(problem, make_controller("ibvs", gain=2.0), keep_frames=False) for _ in range(repeat)]
        periods = [len(r.trajectory.t) for r in runs]
        rows[problem.name] = {
            "status": [r.status for r in runs],
            "image": f"{problem.camera.width}x{problem.camera.height}",
            "rate_hz": round(1.0 / problem.sim.dt, 3),
            "simulated_s": statistics.median(r.simulated_s for r in runs),
            "real_time_factor": statistics.median(r.real_time_factor for r in runs),
            "sensor_ms_per_period": statistics.median(1e3 * r.sensor_s / n for r, n in zip(runs, periods, strict=True)),
            "rest_ms_per_period": statistics.median(1e3 * (r.wall_s - r.sensor_s - r.controller_s) / max(1, n - 1)
                                                    for r, n in zip(runs, periods, strict=True)),
            "controller_ms_per_period": statistics.median(1e3 * r.controller_s / max(1, n - 1)
                                                          for r, n in zip(runs, periods, strict=True)),
            "detector": problem.perception.detector,
        }
    return {"python": platform.python_version(), "machine": platform.machine(), "cpus": os.cpu_count(),
            "MUJOCO_GL": os.environ.get("MUJOCO_GL"), "rows": rows}


def compare(paths: list[Path], controllers: list[str]) -> list[dict[str, Any]]:
    """Kinematic plant vs twin per problem and controller (``vservo.twin.report.compare_plants``)."""
    from vservo.twin.report import compare_plants

    return [compare_plants(load_problem(p), c, gain=2.0).as_dict() for p in paths for c in controllers]


def _s(t: float | None) -> str:
    return "-" if t is None else f"{t:.2f}"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--problem", action="append", type=Path, help="problem file (repeatable; default: twin suite)")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--json", type=Path, help="write the results here too")
    ap.add_argument("--compare", default="", help="also compare with the kinematic plant for these controllers "
                                                  "(comma-separated, e.g. ibvs,qp,mpc; gain 2)")
    args = ap.parse_args(argv)
    paths = args.problem or suite_files("twin")
    out = bench(paths, args.repeat)
    if args.compare:
        out["compare"] = compare(paths, [c for c in args.compare.split(",") if c])
    print(f"{'problem':<18} {'status':<10} {'sim s':>6} {'x real time':>11} {'sensor ms':>9} {'rest ms':>10} "
          f"{'ctrl ms':>7}")
    for name, r in out["rows"].items():
        print(f"{name:<18} {r['status'][0]:<10} {r['simulated_s']:6.2f} {r['real_time_factor']:11.2f} "
              f"{r['sensor_ms_per_period']:9.2f} {r['rest_ms_per_period']:10.2f} "
              f"{r['controller_ms_per_period']:7.2f}")
    detector = next(iter(out["rows"].values()))["detector"]
    print(f"detector: vservo.perception {detector}; MUJOCO_GL={out['MUJOCO_GL']}; "
          f"medians of {args.repeat} runs per problem")
    if args.compare:
        print(f"\n{'problem':<18} {'ctrl':<5} {'t_conv kin':>10} {'t_conv twin':>11} {'peak qd kin':>11} "
              f"{'peak qd twin':>12} {'track max':>9} {'track rms':>9}")
        for r in out["compare"]:
            tk, tt = r["time_to_converge_s_kinematic"], r["time_to_converge_s_twin"]
            print(f"{r['problem']:<18} {r['controller']:<5} {_s(tk):>10} {_s(tt):>11} "
                  f"{r['peak_joint_speed_kinematic']:11.3f} {r['peak_joint_speed_twin']:12.3f} "
                  f"{r['tracking_error_max_twin']:9.3f} {r['tracking_error_rms_twin']:9.3f}")
    if args.json:
        args.json.write_text(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
