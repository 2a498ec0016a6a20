"""The standard suite on each task: successes and camera path per controller, one run each, in one process.

    .venv/bin/python benchmarks/task_suite.py [--tasks points,polar] [--controllers ibvs,qp,mpc] [--json OUT]

Each problem of ``load_suite("standard")`` (its physical limits) runs with ``task.features`` overridden;
a problem that refuses a task (a goal point at the image centre for ``polar``, an isotropic target for
``moments``) is counted as refused. Prints, per task and controller: successes (converged with every
[limits] bound respected), refusals, and the median and largest camera path of the successful runs, then
the runs that did not succeed.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

from vservo import make_controller, simulate
from vservo.errors import ProblemError
from vservo.problem import load_problem
from vservo.suites import suite_files, suite_overrides


def run(tasks: list[str], controllers: list[str]) -> list[dict[str, Any]]:
    """One row per problem, task and controller: status and camera path (None: the problem refused the task)."""
    extra = suite_overrides("standard")
    rows = []
    for path in suite_files("standard"):
        for task in tasks:
            try:
                problem = load_problem(path, {**extra.get(path, {}), "task.features": task})
            except ProblemError as exc:
                rows.extend({"problem": path.stem, "task": task, "controller": c, "status": "refused",
                             "message": str(exc)} for c in controllers)
                continue
            for c in controllers:
                m = simulate(problem, make_controller(c)).metrics
                rows.append({"problem": path.stem, "task": task, "controller": c, "status": m.status,
                             "success": bool(m.converged), "camera_path_m": m.camera_path_m,
                             "final_error_px": m.final_error_px})
                print(f"{path.stem:24s} {task:8s} {c:6s} {m.status:13s} path {m.camera_path_m:7.3f} m",
                      file=sys.stderr, flush=True)
    return rows


def summary(rows: list[dict[str, Any]]) -> str:
    """The table of successes and camera paths, then the runs that did not succeed."""
    lines = ["| task | controller | successes | refused | median path (m) | largest path (m) |",
             "|---|---|---|---|---|---|"]
    keys = sorted({(r["task"], r["controller"]) for r in rows}, key=lambda k: (k[0] != "points", k))
    for task, c in keys:
        sel = [r for r in rows if r["task"] == task and r["controller"] == c]
        ok = [r for r in sel if r.get("success")]
        paths = [r["camera_path_m"] for r in ok]
        refused = sum(r["status"] == "refused" for r in sel)
        med = f"{np.median(paths):.3f}" if paths else "-"
        top = f"{max(paths):.3f}" if paths else "-"
        lines.append(f"| {task} | {c} | {len(ok)}/{len(sel) - refused} | {refused} | {med} | {top} |")
    bad = [r for r in rows if not r.get("success") and r["status"] != "refused"]
    lines += ["", "not successful: " + (", ".join(f"{r['problem']} ({r['task']}, {r['controller']}: {r['status']})"
                                              for r in bad) or "none")]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tasks", default="points,polar")
    ap.add_argument("--controllers", default="ibvs,qp,mpc")
    ap.add_argument("--json", type=Path)
    a = ap.parse_args(argv)
    rows = run(a.tasks.split(","), a.controllers.split(","))
    print(summary(rows))
    if a.json:
        a.json.write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
