"""Command line: vservo run | problems | controllers | bench (+ compare, sweep from their modules)."""

from __future__ import annotations

import argparse
import importlib
import json
import sys
import tomllib
from pathlib import Path
from typing import Any

from .errors import ParameterError, ProblemError, VservoError

# Modules that add subcommands: each has add_parser(subparsers).
_EXTENSIONS = ("vservo.report.cli", "vservo.sweep.cli")


def parse_param(text: str) -> tuple[str, Any]:
    """``key=value`` with the value parsed as TOML (a bare word is taken as a string)."""
    if "=" not in text:
        raise ParameterError("?", text, "expected key=value")
    key, raw = text.split("=", 1)
    key = key.strip()
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw
    return key, value


def parse_params(items: list[str] | None) -> dict[str, Any]:
    return dict(parse_param(p) for p in items or [])


def _cmd_run(args: argparse.Namespace) -> int:
    from . import load_problem, make_controller, simulate

    problem = load_problem(args.problem)
    controller = make_controller(args.controller, **parse_params(args.param))
    traj = simulate(problem, controller)
    m = traj.metrics.to_dict()
    if args.save:
        traj.save(args.save)
    if args.plot:
        from .plots import plot_run

        plot_run(traj, args.plot)
    if args.json:
        print(json.dumps(m))
    else:
        print(f"{m['problem']} / {m['controller']}: {m['status']}"
              + (f" in {m['time_to_converge_s']:.2f} s" if m["time_to_converge_s"] is not None else "")
              + ("" if m["converged"] or m["status"] != "converged" else " (but a [limits] bound was violated)"))
        if traj.message:
            print(f"  {traj.message}")
        rows = [("final error", f"{m['final_error_px']:.3f} px"), ("max retreat", f"{m['max_retreat_m']:.4f} m"),
                ("min image margin", f"{m['min_image_margin_px']:.1f} px"),
                ("violations", f"visibility {m['visibility_violation_px']:.2f} px, joints "
                               f"{m['joint_limit_violation_rad']:.4f} rad, retreat {m['retreat_violation_m']:.4f} m"),
                ("camera path", f"{m['camera_path_m']:.3f} m"), ("image path", f"{m['image_path_px']:.1f} px"),
                ("steps", str(m["steps"])),
                ("step time", f"median {m['step_time_us']['median']:.1f} us, p99 {m['step_time_us']['p99']:.1f} us"),
                ("min perceptibility", f"{m['min_perceptibility']:.4g}")]
        for k, v in rows:
            print(f"  {k:<20} {v}")
    return 0


def _cmd_problems(args: argparse.Namespace) -> int:
    from .problem import find_problems, load_problem

    root = Path(args.dir)
    if not root.exists():
        raise ProblemError(str(root), None, "no such file or folder")
    for path in find_problems(root):
        try:
            p = load_problem(path)
            print(f"{str(path):<50} {p.name:<28} {p.description}")
        except ProblemError as exc:
            print(f"{str(path):<50} INVALID: {exc}")
    try:
        from .suites import suite_counts

        counts = suite_counts()
        print("\nsuites (problem files): " + ", ".join(
            f"{name} ({n if n >= 0 else 'a named file is missing'})" for name, n in counts.items()))
    except ImportError:
        pass
    return 0


def _cmd_controllers(args: argparse.Namespace) -> int:
    from .controllers import available_controllers

    for name, cls in available_controllers().items():
        print(f"{name}: {cls.summary}")
        for key, p in cls.param_spec().items():
            choices = f" [{' | '.join(map(str, p.choices))}]" if p.choices else ""
            print(f"    {key} = {p.default!r}{choices}  {p.doc}")
    return 0


def _cmd_bench(args: argparse.Namespace) -> int:
    from .bench import DEFAULT_BENCH_PROBLEM, format_table, parse_bench_params, run_bench, run_horizons

    only = args.controllers.split(",") if args.controllers else None
    params = parse_bench_params([parse_param(p) for p in args.param or []])
    problem = args.problem or DEFAULT_BENCH_PROBLEM
    if args.horizons:
        try:
            horizons = [int(h) for h in args.horizons.split(",")]
        except ValueError:
            raise ParameterError("mpc", "horizon", f"--horizons: expected integers like 10,20,40, "
                                                   f"got {args.horizons!r}") from None
        result = run_horizons(problem, horizons, steps=args.steps, only=only, repeat=args.repeat, params=params)
    else:
        result = run_bench(problem, steps=args.steps, only=only, repeat=args.repeat, params=params)
    print(json.dumps(result, indent=1) if args.json else format_table(result))
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="vservo", description="Constrained visual servoing: run, compare, sweep.")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("run", help="simulate one problem with one controller")
    p.add_argument("problem", help="problem file (.toml)")
    p.add_argument("--controller", "-c", default="ibvs", help="controller name (see `vservo controllers`)")
    p.add_argument("--param", "-p", action="append", metavar="KEY=VALUE", help="controller parameter (TOML value)")
    p.add_argument("--json", action="store_true", help="print the metrics as one JSON object")
    p.add_argument("--save", metavar="TRAJ.npz", help="save the trajectory")
    p.add_argument("--plot", metavar="OUT.png", help="plot the run")
    p.set_defaults(func=_cmd_run)

    p = sub.add_parser("problems", help="list problem files and suites")
    p.add_argument("dir", nargs="?", default="problems")
    p.set_defaults(func=_cmd_problems)

    p = sub.add_parser("controllers", help="list controllers, their parameters and defaults")
    p.set_defaults(func=_cmd_controllers)

    p = sub.add_parser("bench", help="per-step compute time of each controller on the same recorded states")
    p.add_argument("--problem", help="problem file (default: the panda bench problem)")
    p.add_argument("--steps", type=int, default=300, help="recorded states to replay")
    p.add_argument("--repeat", type=int, default=1, help="replays per controller (times are pooled)")
    p.add_argument("--controllers", help="comma-separated row names (default: all)")
    p.add_argument("--param", "-p", action="append", metavar="CONTROLLER.KEY=VALUE",
                   help="a parameter for every row of that controller, e.g. mpc.horizon=20 (repeatable)")
    p.add_argument("--horizons", metavar="N,N,...", help="the mpc rows at each horizon: the scaling table")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_cmd_bench)

    for mod in _EXTENSIONS:
        try:
            importlib.import_module(mod).add_parser(sub)
        except ModuleNotFoundError as exc:
            if exc.name is None or not mod.startswith(exc.name):
                raise
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point; exit 0 when the command completed, 2 for bad input, 1 for an internal error."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (ProblemError, ParameterError) as exc:
        print(f"vservo: error: {exc}", file=sys.stderr)
        return 2
    except VservoError as exc:
        print(f"vservo: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 130
    except Exception as exc:  # noqa: BLE001
        import traceback

        traceback.print_exc()
        print(f"vservo: internal error: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
