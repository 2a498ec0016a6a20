"""``vservo twin-report``: the kinematic plant vs the MuJoCo twin, written as a report folder.

    vservo twin-report --suite twin --out reports/twin [--controllers ibvs,qp,mpc] [--param gain=2.0]

Also runnable without the main CLI: ``python -m vservo.twin.cli ...``. Bad input (an unknown suite,
a bad problem file, a missing mujoco package) exits 2 through ``vservo.cli.main``.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any

from ..errors import ProblemError, UsageError

DEFAULT_CONTROLLERS = "ibvs,qp,mpc"


def _cmd_twin_report(args: argparse.Namespace) -> int:
    from ..controllers import make_controller
    from ..keyvalue import parse_params
    from ..problem import load_problem
    from ..suites import suite_files
    from .page import write_twin_report

    if bool(args.suite) == bool(args.problems):
        raise ProblemError(None, "--suite", "give either --suite NAME or problem files, not both or neither")
    files = suite_files(args.suite) if args.suite else [Path(p) for p in args.problems]
    if not files:
        raise ProblemError(None, "--suite", f"suite {args.suite!r} has no problem files")
    controllers = [c.strip() for c in args.controllers.split(",") if c.strip()]
    if not controllers:
        raise UsageError("--controllers", f"expected comma-separated controller names, got {args.controllers!r}")
    params = parse_params(args.param)
    for name in controllers:  # unknown controllers or parameters: exit 2 before any run
        make_controller(name, **params)
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise UsageError("--out", f"expected a folder, {out} is a file")
    problems = [load_problem(f) for f in files]
    t0 = time.perf_counter()
    comparisons = write_twin_report(out, problems, controllers, **params)
    wall = time.perf_counter() - t0
    for c in comparisons:
        print(f"{c.problem:<18} {c.controller:<5} kinematic {c.status[0]:<10} twin {c.status[1]:<10}")
    print(f"wrote {out / 'index.html'} ({len(comparisons)} runs per plant, {wall:.1f} s)")
    return 0


def add_parser(subparsers: Any) -> None:
    """Register ``twin-report`` on the ``vservo`` command line."""
    p = subparsers.add_parser("twin-report", help="kinematic plant vs MuJoCo twin: table of differences and "
                                                  "the twin's camera frames (needs mujoco)")
    p.add_argument("problems", nargs="*", metavar="PROBLEM", help="problem files (or use --suite)")
    p.add_argument("--suite", "-s", help="a named suite, e.g. twin")
    p.add_argument("--controllers", "-c", default=DEFAULT_CONTROLLERS, help=f"default: {DEFAULT_CONTROLLERS}")
    p.add_argument("--param", "-p", action="append", metavar="KEY=VALUE", help="parameter for every controller")
    p.add_argument("--out", "-o", default="reports/twin", help="output folder (default: reports/twin)")
    p.set_defaults(func=_cmd_twin_report)


def main(argv: list[str] | None = None) -> int:
    """``python -m vservo.twin.cli``: ``vservo twin-report`` with the main CLI's error handling."""
    from ..cli import main as vservo_main

    return vservo_main(["twin-report", *(sys.argv[1:] if argv is None else argv)])


if __name__ == "__main__":
    sys.exit(main())
