"""``vservo sweep run | summary | export``."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ..outputs import output_dir, output_file
from .spec import MAX_RUNS, SpecError


def _cmd_run(args: argparse.Namespace) -> int:
    from . import load_spec, run
    from .spec import expand

    if args.max_runs is not None and args.max_runs < 1:
        raise SpecError(None, "--max-runs", f"expected an integer >= 1, got {args.max_runs}")
    if args.t_max is not None and not args.t_max > 0:
        raise SpecError(None, "--t-max", f"expected a positive number of seconds, got {args.t_max}")
    spec = load_spec(args.spec, max_runs=args.max_runs or MAX_RUNS,
                     overrides={"sim.t_max": float(args.t_max)} if args.t_max is not None else None)
    output_file(args.out, "--out", create_parents=True)
    if args.dry_run:
        runs = expand(spec)
        print(f"{spec.name}: {len(runs)} runs ({len(spec.problems)} problem(s) x {len(spec.controllers)} "
              f"controller(s); varied: {', '.join(spec.varied_keys) or 'nothing'})")
        return 0
    try:
        df = run(spec, args.out, executor=args.executor, workers=args.workers, scheduler=args.scheduler,
                 progress=not args.no_progress, retry_failed=args.retry_failed)
    except KeyboardInterrupt:
        print(f"vservo sweep: interrupted; finished runs are kept in {args.out}; run the same command again "
              "to resume", file=sys.stderr)
        raise
    s = df.attrs["sweep"]
    rate = s["ran"] / s["wall_s"] if s["wall_s"] > 0 else 0.0
    print(f"{spec.name}: {s['runs']} runs, {s['skipped']} already in {args.out}, ran {s['ran']} on {s['executor']} "
          f"in {s['wall_s']:.1f} s ({rate:.2f} runs/s): {s['converged']} converged, {s['errors']} error(s), "
          f"{s['failed']} failed")
    if s["claimed_elsewhere"]:
        print(f"{s['claimed_elsewhere']} run(s) were being run by another sweep process on {args.out} and were "
              "left to it; run the same command again once it has finished to collect them", file=sys.stderr)
    return 0


PRINTED = ("runs", "success", "success_rate", "statuses", "final_error_px_median", "max_retreat_m_median",
           "time_to_converge_s_median", "step_time_us_median")


def _cmd_summary(args: argparse.Namespace) -> int:
    from .store import read_results
    from .summary import controller_table, write_summary

    df = read_results(_results(args.results))
    out = Path(args.out) if args.out else Path(args.results).with_suffix("").with_name(
        Path(args.results).stem + "-summary")
    output_dir(out, "--out")
    index = write_summary(df, out, title=Path(args.results).stem)
    table = controller_table(df)
    print(table[[c for c in PRINTED if c in table.columns]].to_string())
    print(f"summary of {len(df)} runs written to {index}")
    return 0


def _cmd_export(args: argparse.Namespace) -> int:
    from .export import export

    output_file(args.output, "--output")
    n = export(_results(args.results), args.output, args.format)
    print(f"{n} runs written to {args.output}")
    return 0


def _results(path: str) -> str:
    if not Path(path).is_file():
        raise SpecError(path, None, "no such results file (written by `vservo sweep run SPEC --out FILE`)")
    return path


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    """Add ``vservo sweep`` and its subcommands."""
    p = subparsers.add_parser("sweep", help="parametric sweeps: run, summarise, export")
    sub = p.add_subparsers(dest="sweep_command", required=True)

    r = sub.add_parser("run", help="run a sweep spec (skips runs already in the results file)")
    r.add_argument("spec", help="sweep spec (.toml)")
    r.add_argument("--out", "-o", required=True, metavar="RESULTS.sqlite", help="results database (created or resumed)")
    r.add_argument("--executor", choices=("local", "dask"), default="local",
                   help="local process pool (default) or dask.distributed")
    r.add_argument("--workers", "-j", type=int, help="worker processes (default: the core count)")
    r.add_argument("--scheduler", metavar="tcp://HOST:PORT", help="Dask scheduler (default: start a local cluster)")
    r.add_argument("--retry-failed", action="store_true",
                   help="also run again the runs stored as error (runs that raised); runs the harness failed "
                        "(status failed: a worker died) are always run again")
    r.add_argument("--no-progress", action="store_true", help="no progress bar")
    r.add_argument("--dry-run", action="store_true", help="validate the spec and count its runs, run nothing")
    r.add_argument("--max-runs", type=int, metavar="N",
                   help=f"accept a sweep of up to N runs (default limit: {MAX_RUNS:,}; larger sweeps are refused "
                        "before they are expanded)")
    r.add_argument("--t-max", type=float, metavar="SECONDS", help="override every run's sim.t_max (s)")
    r.set_defaults(func=_cmd_run)

    s = sub.add_parser("summary", help="tables and plots of a results file (PNG + HTML)")
    s.add_argument("results", help="results database")
    s.add_argument("--out", "-o", metavar="DIR", help="output folder (default: RESULTS-summary beside the file)")
    s.set_defaults(func=_cmd_summary)

    e = sub.add_parser("export", help="export a results file as CSV or Parquet")
    e.add_argument("results", help="results database")
    e.add_argument("--format", "-f", choices=("csv", "parquet"), required=True)
    e.add_argument("-o", "--output", required=True, metavar="FILE")
    e.set_defaults(func=_cmd_export)
