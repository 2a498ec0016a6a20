"""``vservo compare``: the comparison report of problems x controllers."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ..errors import ParameterError, ProblemError
from ..safety import folder_lock


def _cmd_compare(args: argparse.Namespace) -> int:
    from ..controllers import available_controllers
    from ..keyvalue import parse_param
    from ..outputs import output_dir
    from ..suites import suite_files
    from ..sweep.spec import suite_overrides
    from . import compare
    from .compare import parse_controller_params

    if args.suite and args.problems:
        raise ProblemError(None, "--suite", "give either --suite NAME or problem files, not both")
    if not args.suite and not args.problems:
        raise ProblemError(None, "--suite", "expected --suite NAME or one or more problem files / folders")
    files: list = list(args.problems)
    if args.suite:
        own = suite_overrides(args.suite)  # the suite's own settings, per problem file
        files = [(f, own.get(f.resolve(), {})) for f in suite_files(args.suite)]
    if not files:
        raise ProblemError(None, "--suite", f"suite {args.suite!r} has no problem files yet")
    if args.controllers:
        controllers = [c.strip() for c in args.controllers.split(",") if c.strip()]
        if not controllers:
            raise ParameterError(args.controllers, None, "--controllers: expected a comma-separated list of names")
    else:
        controllers = list(available_controllers())
    params = parse_controller_params([parse_param(p) for p in args.param or []], controllers)
    overrides = {}
    if args.t_max is not None:
        if args.t_max <= 0:
            raise ProblemError(None, "--t-max", f"expected a positive number of seconds, got {args.t_max}")
        overrides["sim.t_max"] = float(args.t_max)
    if args.jobs is not None and args.jobs < 1:
        raise ParameterError("compare", "--jobs", f"expected an integer >= 1, got {args.jobs}")
    out = Path(args.out) if args.out else Path("reports") / (args.suite or "compare")
    output_dir(out, "--out", create=False)  # a bad (or unwritable) path fails before anything runs
    try:
        # One compare at a time per folder: another one waits (saying so) rather than pruning, or
        # overwriting, what this one writes.
        with folder_lock(out, "this report folder"):
            result = compare(files, controllers, params, out, rerun=args.rerun, jobs=args.jobs,
                             overrides=overrides, progress=not args.no_progress, suite=args.suite)
    except KeyboardInterrupt:
        print(f"vservo compare: interrupted; the finished runs are kept in {out / 'results.sqlite'}; run the "
              "same command again to resume (only the missing runs are run)", file=sys.stderr)
        raise
    raised = sum(r["status"] == "error" for r in result.records)
    lost = sum(r["status"] == "failed" for r in result.records)
    print(f"{len(result.records)} runs ({len(result.ran)} run now, {len(result.reused)} reused) in "
          f"{result.wall_time_s:.1f} s; report: {out / 'index.html'}"
          + (f"; {raised} run(s) raised (status 'error')" if raised else "")
          + (f"; {lost} run(s) lost by the harness (status 'failed': run the same command again to retry them)"
             if lost else ""), file=sys.stderr)
    if result.pruned:
        print(f"removed {result.pruned} file(s) of runs of older code from {out / 'runs'}", file=sys.stderr)
    if result.held_elsewhere:
        print(f"note: {result.held_elsewhere} run(s) were being run by another process on {out}: the report lacks "
              "them; run the same command again once it has finished", file=sys.stderr)
    if result.timing.get("loaded"):
        print(f"note: the machine was loaded while the step times were measured (other processes kept "
              f"{result.timing['others_cores']:.2f} cores busy): they may run high", file=sys.stderr)
    return 0


def add_parser(subparsers) -> None:
    """Add ``vservo compare`` to the main parser."""
    p = subparsers.add_parser(
        "compare", help="run problems x controllers and write a comparison report",
        description="Run every problem with every controller (finished runs in OUT/runs are reused) and write "
                    "OUT/index.html, OUT/README.md and OUT/results.csv.")
    p.add_argument("problems", nargs="*", metavar="PROBLEM", help="problem files or folders (or use --suite)")
    p.add_argument("--suite", "-s", help="a named suite (see `vservo problems`)")
    p.add_argument("--controllers", "-c", help="comma-separated controller names (default: every registered one)")
    p.add_argument("--param", "-p", action="append", metavar="CONTROLLER.KEY=VALUE",
                   help="a controller parameter, value parsed as TOML (repeatable)")
    p.add_argument("--out", "-o", help="output folder (default: reports/<suite> or reports/compare)")
    p.add_argument("--rerun", action="store_true",
                   help="run every cell again and re-time the controllers, ignoring finished results")
    p.add_argument("--jobs", "-j", type=int, help="worker processes (default: min(2, CPU count))")
    p.add_argument("--t-max", type=float, help="override every problem's sim.t_max (s)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd_compare)
