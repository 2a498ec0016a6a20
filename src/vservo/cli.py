"""Command line: vservo run | problems | controllers | bench (+ compare, sweep from their modules)."""

from __future__ import annotations

import argparse
import importlib
import json
import os
import signal
import sys
from pathlib import Path
from typing import Any

from .errors import InputError, ProblemError, UsageError, VservoError
from .keyvalue import parse_param, parse_params
from .safety import check_output_path, dumps

# Commands that other modules add (each module has add_parser(subparsers)), with their one-line help.
# A module is imported only when its command runs, so `vservo --help` loads none of them
# (tests/test_cli_startup.py holds these lines to what each module registers).
_EXTENSIONS: dict[str, tuple[str, str]] = {
    "compare": ("vservo.report.cli", "run problems x controllers and write a comparison report"),
    "sweep": ("vservo.sweep.cli", "parametric sweeps: run, summarise, export"),
    "replay": ("vservo.replay", "a self-contained HTML page that plays a saved run in 3D"),
    "twin-report": ("vservo.twin.cli", "kinematic plant vs MuJoCo twin: table of differences and the twin's "
                                       "camera frames (needs mujoco)"),
}


def _num(v: Any, spec: str, unit: str = "") -> str:
    """A metric for the summary: formatted, or "n/a" where the JSON holds null."""
    return "n/a" if v is None else f"{v:{spec}}" + (f" {unit}" if unit else "")


def _cmd_run(args: argparse.Namespace) -> int:
    from . import load_problem, make_controller, simulate

    # Every argument is checked before the run: a bad output path costs no simulation.
    for path, flag in ((args.save, "--save"), (args.plot, "--plot")):
        if path:
            check_output_path(path, flag)
    if args.t_max is not None and not args.t_max > 0:
        raise UsageError("--t-max", f"expected a positive number of seconds, got {args.t_max}")
    overrides: dict[str, Any] = {k: v for k, v in (("plant.model", args.plant), ("perception.mode", args.perception))
                                 if v}
    if args.t_max is not None:
        overrides["sim.t_max"] = float(args.t_max)
    problem = load_problem(args.problem, overrides)
    controller = make_controller(args.controller, **parse_params(args.param))
    from .progress import RunProgress

    progress = RunProgress(problem.name, problem.sim.dt, enabled=not args.no_progress)
    with progress:
        traj = simulate(problem, controller, on_step=progress.step)
    m = traj.metrics.to_dict()
    if args.save:
        traj.save(args.save)
    if args.plot:
        from .plots import plot_run

        plot_run(traj, args.plot)
    if progress.interrupted:
        kept = f"; the run so far is saved in {args.save}" if args.save else ""
        print(f"vservo run: interrupted at t = {traj.t[-1]:.2f} s (status 'interrupted'){kept}; run the same "
              "command again to start it over (--t-max caps the simulated time)", file=sys.stderr)
        if args.json:
            print(dumps(m))
        return 130
    if args.json:
        print(dumps(m))
        return 0
    print(f"{m['problem']} / {m['controller']}: {m['status']}"
          + (f" in {m['time_to_converge_s']:.2f} s" if m["time_to_converge_s"] is not None else "")
          + ("" if m["converged"] or m["status"] != "converged" else " (but a [limits] bound was violated)"))
    if traj.message:
        print(f"  {traj.message}")
    final = (_num(m["final_error_px"], ".3f", "px") if m["final_error_px"] is not None
             else f"none ({m.get('final_error_reason')})")
    st = m["step_time_us"]
    rows = [("final error", final), ("max retreat", _num(m["max_retreat_m"], ".4f", "m")),
            ("min image margin", _num(m["min_image_margin_px"], ".1f", "px")),
            ("violations", f"visibility {_num(m['visibility_violation_px'], '.2f', 'px')}, joints "
                           f"{_num(m['joint_limit_violation_rad'], '.4f', 'rad')}, retreat "
                           f"{_num(m['retreat_violation_m'], '.4f', 'm')}"),
            ("camera path", _num(m["camera_path_m"], ".3f", "m")),
            ("image path", _num(m["image_path_px"], ".1f", "px")),
            ("steps", str(m["steps"])),
            ("step time", f"median {_num(st['median'], '.1f', 'us')}, p99 {_num(st['p99'], '.1f', 'us')}"),
            ("min perceptibility", _num(m["min_perceptibility"], ".4g"))]
    for k, v in rows:
        print(f"  {k:<20} {v}")
    return 0


def _cmd_problems(args: argparse.Namespace) -> int:
    from .problem import find_problems, load_problem
    from .resources import problems_dir

    root = Path(args.dir) if args.dir is not None else problems_dir()
    if not root.exists():
        raise ProblemError(str(root), None, "no such file or folder")
    for path in find_problems(root):
        shown = str(path.relative_to(root)) if root.is_dir() and path.is_relative_to(root) else str(path)
        try:
            p = load_problem(path)
            print(f"{shown:<50} {p.name:<28} {p.description}")
        except ProblemError as exc:
            print(f"{shown:<50} INVALID: {exc}")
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


def _bench_rows() -> list[str]:
    from .controllers import available_controllers

    return [row for cls in available_controllers().values() for row in cls.bench_variants()]


def _cmd_bench(args: argparse.Namespace) -> int:
    # bench's arguments are checked here, before any state is recorded
    for flag, value in (("--steps", args.steps), ("--repeat", args.repeat)):
        if value < 1:
            raise UsageError(flag, f"expected an integer >= 1, got {value}")
    only = None
    if args.controllers is not None:
        only = [c.strip() for c in args.controllers.split(",") if c.strip()]
        rows = _bench_rows()
        unknown = [c for c in only if c not in rows]
        if unknown or not only:
            raise UsageError("--controllers", f"unknown row(s) {', '.join(unknown) or repr(args.controllers)} "
                                              f"(expected a comma-separated subset of: {', '.join(rows)})")
    if args.problem:
        from .problem import load_problem

        load_problem(args.problem)  # a bad file: exit 2 naming it, before the bench starts
    if args.perception:
        from .errors import require_extra

        for module in ("cv2", "numba"):  # checked before any state is recorded
            require_extra(module, "perception", "vservo bench --perception")
    from .bench import (
        DEFAULT_BENCH_PROBLEM,
        add_perception_rows,
        format_table,
        parse_bench_params,
        run_bench,
        run_horizons,
    )

    params = parse_bench_params([parse_param(p) for p in args.param or []])
    problem = args.problem or DEFAULT_BENCH_PROBLEM
    if args.horizons:
        try:
            horizons = [int(h) for h in args.horizons.split(",")]
        except ValueError:
            raise UsageError("--horizons", f"expected integers like 10,20,40, got {args.horizons!r}") from None
        if not horizons or min(horizons) < 1:
            raise UsageError("--horizons", f"expected positive integers like 10,20,40, got {args.horizons!r}")
        result = run_horizons(problem, horizons, steps=args.steps, only=only, repeat=args.repeat, params=params)
    else:
        result = run_bench(problem, steps=args.steps, only=only, repeat=args.repeat, params=params)
    if args.perception:
        add_perception_rows(result, frames=args.steps)
    print(dumps(result, indent=1) if args.json else format_table(result))
    return 0


def _cmd_schema(args: argparse.Namespace) -> int:
    from .schema_export import json_schema

    text = json.dumps(json_schema(), indent=2, sort_keys=True) + "\n"
    if args.out:
        check_output_path(args.out, "--out")
        Path(args.out).write_text(text)
    else:
        sys.stdout.write(text)
    return 0


class _VersionAction(argparse.Action):
    """``--version``: the installed version, read only when asked for."""

    def __init__(self, option_strings: list[str], dest: str = argparse.SUPPRESS, **kwargs: Any) -> None:
        super().__init__(option_strings, dest, nargs=0, default=argparse.SUPPRESS, help="print the version and exit")

    def __call__(self, parser: argparse.ArgumentParser, *args: Any, **kwargs: Any) -> None:
        from . import __version__

        print(f"vservo {__version__}")
        parser.exit()


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The command line's parser; ``command`` (the word after ``vservo``) selects which extension module
    is imported to define its full options (None: every extension, as the documentation needs)."""
    parser = argparse.ArgumentParser(prog="vservo", description="Constrained visual servoing: run, compare, sweep.")
    parser.add_argument("--version", action=_VersionAction)
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("run", help="simulate one problem with one controller")
    p.add_argument("problem", help="problem file (.toml)")
    p.add_argument("--controller", "-c", default="ibvs", help="controller name (see `vservo controllers`)")
    p.add_argument("--param", "-p", action="append", metavar="KEY=VALUE", help="controller parameter (TOML value)")
    p.add_argument("--json", action="store_true", help="print the metrics as one JSON object")
    p.add_argument("--save", metavar="TRAJ.npz", help="save the trajectory")
    p.add_argument("--plot", metavar="OUT.png", help="draw the report's figures of this run into one image")
    p.add_argument("--plant", choices=("kinematic", "mujoco"), help="override [plant] model")
    p.add_argument("--perception", choices=("ideal", "rendered"), help="override [perception] mode")
    p.add_argument("--t-max", type=float, metavar="SECONDS", help="override sim.t_max (simulated seconds)")
    p.add_argument("--no-progress", action="store_true", help="no progress display for long runs")
    p.set_defaults(func=_cmd_run)

    p = sub.add_parser("problems", help="list problem files and suites")
    p.add_argument("dir", nargs="?", help="a folder of problem files (default: the problems that ship with vservo)")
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
    p.add_argument("--perception", action="store_true",
                   help="also time rendered perception (render + detect at 640x480 per detector, --steps frames)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_cmd_bench)

    p = sub.add_parser("schema", help="print the JSON Schema of problem files (for editors)")
    p.add_argument("--out", "-o", metavar="FILE.json", help="write it to a file instead")
    p.set_defaults(func=_cmd_schema)

    for name, (mod, help_text) in _EXTENSIONS.items():
        if command is not None and command != name:
            # listed for `vservo --help`; its options are defined when it is the command given
            sub.add_parser(name, help=help_text, add_help=False)
            continue
        importlib.import_module(mod).add_parser(sub)
    return parser


def _command_word(argv: list[str]) -> str:
    """The subcommand in ``argv`` ("" when there is none: then only the main help or version is asked for)."""
    for word in argv:
        if not word.startswith("-"):
            return word
    return ""


def _is_bad_input(exc: VservoError) -> bool:
    """Errors that mean bad input (exit 2): InputError, and a results file that is not one."""
    if isinstance(exc, InputError):
        return True
    try:
        from .sweep.store import StoreError
    except ImportError:  # pragma: no cover (the sweep extras are part of the package)
        return False
    return isinstance(exc, StoreError)


def _broken_pipe() -> int:
    """The reader of our output went away (``vservo problems | head -1``): stop quietly, as Unix tools do."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())  # the interpreter's final flush must not raise again
    except (OSError, ValueError):  # stdout without a file descriptor (captured in tests)
        pass
    return 128 + signal.SIGPIPE


def main(argv: list[str] | None = None) -> int:
    """Entry point; exit 0 when the command completed, 2 for bad input, 1 for an internal error."""
    words = sys.argv[1:] if argv is None else argv
    parser = build_parser(_command_word(words))
    args = parser.parse_args(words)
    try:
        code = int(args.func(args) or 0)
        sys.stdout.flush()
        return code
    except BrokenPipeError:
        return _broken_pipe()
    except VservoError as exc:
        print(f"vservo: error: {exc}", file=sys.stderr)
        return 2 if _is_bad_input(exc) else 1
    except KeyboardInterrupt:
        return 130
    except Exception as exc:  # noqa: BLE001
        import traceback

        traceback.print_exc()
        print(f"vservo: internal error: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
