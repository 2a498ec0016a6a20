"""Sweep specifications (TOML): parsing, validation of every varied key, grid and random expansion.

A spec names problems (globs or suite names, relative to the spec file), controllers, and the keys to
vary: ``controller.<param>`` for a controller parameter (applied to every listed controller that has
it), ``section.key`` for a problem override (``limits.retreat_max_m``, ``sim.noise_px``...).
``[grid]`` is a Cartesian product; ``[random]`` draws ``count`` seeded samples, crossed with the grid.
Everything is checked before anything runs; errors name the spec file and the key.
"""

from __future__ import annotations

import glob
import hashlib
import itertools
import json
import math
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..controllers import available_controllers, make_controller
from ..errors import ParameterError, ProblemError
from ..fingerprint import code_fingerprint
from ..problem import Problem, check_value, key_kind, load_problem, read_toml
from ..suites import SUITES, suite_files

CONTROLLER_PREFIX = "controller."
SWEEP_KEYS = {"name": "a string", "description": "a string", "problems": "a list of globs or suite names",
              "controllers": "a list of controller names"}
# Beyond this many distinct override combinations per problem, each value is validated alone.
MAX_FULL_VALIDATION = 500
# A sweep of more runs than this is refused (its size is counted before anything is expanded) unless
# the caller raises the limit (``vservo sweep run --max-runs N``): a typo like 1000 x 1000 values must
# not take hours and gigabytes before a word is said.
MAX_RUNS = 100_000


class SpecError(ProblemError):
    """A sweep spec is invalid; names the spec file and the key (exit code 2 on the command line)."""


@dataclass(frozen=True)
class RunSpec:
    """One closed-loop run of a sweep (or a comparison): a problem with overrides, a controller with
    parameters. ``key`` (:func:`run_key`) names the problem's content, the controller, every parameter and
    the code, so a result is reused only by the same run of the same code."""

    key: str
    problem_path: str
    problem: str  # the problem's name
    problem_hash: str  # Problem.content_hash() after the overrides
    controller: str
    params: dict[str, Any]  # every controller parameter (defaults filled in)
    overrides: dict[str, Any]  # every problem override applied to the file (dotted keys)
    varied: dict[str, Any]  # the varied keys that apply to this run, with their values

    def task(self, with_text: bool = False) -> dict[str, Any]:
        """What a worker needs (plain data, picklable); ``with_text`` adds the problem file's text, for
        workers that do not share the sweep's file system."""
        t = {"key": self.key, "problem_path": self.problem_path, "problem_hash": self.problem_hash,
             "controller": self.controller, "params": self.params, "overrides": self.overrides}
        if with_text:
            t["problem_text"] = Path(self.problem_path).read_text()
        return t


@dataclass
class SweepSpec:
    """A parsed, validated sweep specification.

    A comparison report is a sweep without varied keys: its ``controller_params`` fix parameters per
    controller, ``overrides`` fix problem keys for every problem, and ``problem_overrides`` per problem
    file (a suite's own settings). Varied keys win over fixed overrides, which win over a problem's own.
    """

    name: str
    path: Path | None
    problems: list[Path]
    controllers: list[str]
    grid: dict[str, list[Any]] = field(default_factory=dict)
    random_count: int = 0
    random_seed: int = 0
    random: dict[str, dict[str, Any]] = field(default_factory=dict)  # key -> {"uniform": [a, b]} | {"choice": [...]}
    description: str = ""
    overrides: dict[str, Any] = field(default_factory=dict)
    problem_overrides: dict[Path, dict[str, Any]] = field(default_factory=dict)
    controller_params: dict[str, dict[str, Any]] = field(default_factory=dict)
    # The problems as loaded during validation (fixed overrides applied; then per override set):
    # expansion hashes exactly what was validated.
    loaded: dict[Path, Problem] = field(default_factory=dict, repr=False, compare=False)
    built: dict[tuple[Path, str], Problem] = field(default_factory=dict, repr=False, compare=False)

    @property
    def varied_keys(self) -> list[str]:
        """Grid keys, then random keys (a key may appear in both: the random draw wins)."""
        return list(dict.fromkeys([*self.grid, *self.random]))

    def fixed_overrides(self, path: Path) -> dict[str, Any]:
        """The overrides every run of one problem file gets: the problem's own, then the sweep's."""
        return {**self.problem_overrides.get(path, {}), **self.overrides}


# --- parsing ------------------------------------------------------------------------------------
def load_spec(path: str | Path, max_runs: int = MAX_RUNS, overrides: dict[str, Any] | None = None) -> SweepSpec:
    """Read and validate a sweep spec file (raises SpecError naming the file and key); a name that is no
    file, such as ``retreat-vs-gain``, is one of the specs that ship with vservo (``vservo.resources``).
    ``overrides`` (e.g. ``{"sim.t_max": 5.0}``, the CLI's --t-max) apply to every problem, under the
    varied keys."""
    path = Path(path)
    if not path.exists() and path.parent == Path("."):
        from ..resources import bundled_specs

        path = bundled_specs().get(path.name.removesuffix(".toml"), path)
    return parse_spec(read_toml(path, SpecError, "the sweep spec"), path, max_runs=max_runs, overrides=overrides)


def _axis_size(value: Any) -> int:
    """How many values a [grid] entry stands for, without building them (1 for what is not a list or a
    well-formed linspace / logspace: those are reported by the full parse)."""
    if isinstance(value, list):
        return max(1, len(value))
    if isinstance(value, dict) and len(value) == 1:
        args = next(iter(value.values()))
        if isinstance(args, list) and len(args) == 3 and isinstance(args[2], int) and args[2] >= 1:
            return args[2]
    return 1


def count_runs(data: dict[str, Any], n_problems: int, n_controllers: int) -> int:
    """Runs a spec stands for at most (before duplicates are merged), from the sizes alone."""
    grid = data.get("grid", {})
    n = n_problems * n_controllers
    if isinstance(grid, dict):
        n *= math.prod(_axis_size(v) for v in grid.values())
    rnd = data.get("random", {})
    count = rnd.get("count") if isinstance(rnd, dict) else None
    if isinstance(count, int) and not isinstance(count, bool) and count > 1:
        n *= count
    return n


def parse_spec(data: dict[str, Any], path: str | Path | None = None, base_dir: str | Path | None = None,
               max_runs: int = MAX_RUNS, overrides: dict[str, Any] | None = None) -> SweepSpec:
    """Validate a spec given as a dict (as parsed from TOML); globs are relative to ``base_dir``
    (default: the spec file's folder, else the current folder). A spec of more than ``max_runs`` runs
    is refused before its grid is built."""
    path = Path(path) if path is not None else None
    file = str(path) if path else "<sweep spec>"
    base = Path(base_dir) if base_dir is not None else (path.parent if path else Path.cwd())
    for key in data:
        if key not in ("sweep", "grid", "random"):
            raise SpecError(file, key, "unknown section (expected [sweep], [grid], [random])")
    sw = data.get("sweep")
    if not isinstance(sw, dict):
        raise SpecError(file, "sweep", "required: a [sweep] table with problems and controllers")
    for key in sw:
        if key not in SWEEP_KEYS:
            raise SpecError(file, f"sweep.{key}", f"unknown key (expected one of: {', '.join(SWEEP_KEYS)})")
    name = sw.get("name", path.stem if path else "sweep")
    if not isinstance(name, str) or not name:
        raise SpecError(file, "sweep.name", f"expected a non-empty string, got {name!r}")
    desc = sw.get("description", "")
    if not isinstance(desc, str):
        raise SpecError(file, "sweep.description", f"expected a string, got {desc!r}")
    problem_overrides: dict[Path, dict[str, Any]] = {}
    problems = resolve_problems(sw.get("problems"), base, file, problem_overrides)
    controllers = _controllers(sw.get("controllers"), file)
    total = count_runs(data, len(problems), len(controllers))
    if total > max_runs:
        raise SpecError(file, "grid", f"this sweep has {total:,} runs ({len(problems)} problem(s) x "
                                      f"{len(controllers)} controller(s) x the [grid] and [random] values), more "
                                      f"than the limit of {max_runs:,}; pass --max-runs {total} (Python: "
                                      f"max_runs={total}) to run it anyway, or use fewer values")

    grid_d = data.get("grid", {})
    if not isinstance(grid_d, dict):
        raise SpecError(file, "grid", "expected a table of key = [values] or {linspace|logspace = [a, b, n]}")
    grid = {k: _grid_values(k, v, file) for k, v in grid_d.items()}

    rnd = dict(data.get("random", {}))
    if not isinstance(data.get("random", {}), dict):
        raise SpecError(file, "random", "expected a table")
    count, seed = 0, 0
    random: dict[str, dict[str, Any]] = {}
    if rnd:
        count = rnd.pop("count", None)
        if not isinstance(count, int) or isinstance(count, bool) or count < 1:
            raise SpecError(file, "random.count", f"required with [random]: an integer >= 1, got {count!r}")
        seed = rnd.pop("seed", 0)
        if not isinstance(seed, int) or isinstance(seed, bool) or seed < 0:
            raise SpecError(file, "random.seed", f"expected an integer >= 0, got {seed!r}")
        if not rnd:
            raise SpecError(file, "random", "no key to sample (add e.g. \"sim.noise_px\" = { uniform = [0.0, 1.0] })")
        random = {k: _distribution(k, v, file) for k, v in rnd.items()}

    spec = SweepSpec(name=name, path=path, problems=problems, controllers=controllers, grid=grid,
                     random_count=count, random_seed=seed, random=random, description=desc,
                     problem_overrides=problem_overrides, overrides=dict(overrides or {}))
    validate(spec, file)
    return spec


def _controllers(value: Any, file: str) -> list[str]:
    if isinstance(value, str):
        value = [value]
    if not isinstance(value, list) or not value or not all(isinstance(c, str) for c in value):
        raise SpecError(file, "sweep.controllers", f"expected a non-empty list of controller names, got {value!r}")
    known = available_controllers()
    for c in value:
        if c not in known:
            raise SpecError(file, "sweep.controllers", f"unknown controller {c!r} (available: {', '.join(known)})")
    if len(set(value)) != len(value):
        raise SpecError(file, "sweep.controllers", f"a controller is listed twice: {value!r}")
    return list(value)


def _suite(name: str, file: str) -> list[Path]:
    """The files of a named suite (``vservo.suites``)."""
    try:
        return list(suite_files(name))
    except ProblemError as exc:
        raise SpecError(file, "sweep.problems", f"suite {name!r}: {exc}") from None


def suite_overrides(name: str) -> dict[Path, dict[str, Any]]:
    """The problem overrides a suite carries, per (resolved) problem file (``vservo.suites.suite_overrides``:
    e.g. the standard suite's clip actuator and free-camera limits)."""
    from .. import suites

    return {Path(p).resolve(): dict(ov) for p, ov in suites.suite_overrides(name).items() if ov}


def resolve_problems(value: Any, base: Path, file: str,
                     overrides: dict[Path, dict[str, Any]] | None = None) -> list[Path]:
    """``[sweep] problems``: globs relative to ``base``, or suite names (``vservo problems`` lists them)."""
    if isinstance(value, str):
        value = [value]
    if not isinstance(value, list) or not value or not all(isinstance(p, str) for p in value):
        raise SpecError(file, "sweep.problems", f"expected a non-empty list of globs or suite names, got {value!r}")
    paths: list[Path] = []
    for item in value:
        pattern = Path(item) if Path(item).is_absolute() else base / item
        hits = [Path(h) for h in sorted(glob.glob(str(pattern), recursive=True))]
        hits = [h for h in hits if h.is_file()] + [p for h in hits if h.is_dir() for p in sorted(h.rglob("*.toml"))]
        if not hits and item in SUITES:
            hits = _suite(item, file)
            if overrides is not None:
                overrides.update(suite_overrides(item))
        if not hits:
            raise SpecError(file, "sweep.problems", f"{item!r} matches no problem file (relative to {base}); "
                                                    f"suites: {', '.join(SUITES)}")
        paths.extend(hits)
    unique = list(dict.fromkeys(p.resolve() for p in paths))
    return unique


def _is_num(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)


def _grid_values(key: str, value: Any, file: str) -> list[Any]:
    where = f"grid.{key}"
    if isinstance(value, list):
        if not value:
            raise SpecError(file, where, "expected a non-empty list of values")
        return list(value)
    if isinstance(value, dict) and len(value) == 1 and next(iter(value)) in ("linspace", "logspace"):
        kind, args = next(iter(value.items()))
        if not (isinstance(args, list) and len(args) == 3 and _is_num(args[0]) and _is_num(args[1])
                and isinstance(args[2], int) and not isinstance(args[2], bool) and args[2] >= 1):
            raise SpecError(file, where, f"expected {{{kind} = [a, b, n]}} with numbers a, b and an integer n >= 1, "
                                         f"got {args!r}")
        a, b, n = args
        if kind == "logspace" and (a <= 0 or b <= 0):
            raise SpecError(file, where, f"logspace bounds are values (not exponents) and must be > 0, got {a}, {b}")
        arr = np.linspace(a, b, n) if kind == "linspace" else np.geomspace(a, b, n)
        return [float(x) for x in arr]
    if not isinstance(value, list | dict):
        return [value]  # a single value: a fixed override for the whole sweep
    raise SpecError(file, where, f"expected a list of values or {{linspace|logspace = [a, b, n]}}, got {value!r}")


def _distribution(key: str, value: Any, file: str) -> dict[str, Any]:
    where = f"random.{key}"
    if isinstance(value, dict) and len(value) == 1:
        kind, args = next(iter(value.items()))
        if kind in ("uniform", "loguniform"):
            if not (isinstance(args, list) and len(args) == 2 and all(_is_num(x) for x in args) and args[0] <= args[1]):
                raise SpecError(file, where, f"expected {{{kind} = [low, high]}} with low <= high, got {args!r}")
            if kind == "loguniform" and args[0] <= 0:
                raise SpecError(file, where, f"loguniform needs low > 0, got {args[0]}")
            return {kind: [float(args[0]), float(args[1])]}
        if kind == "choice":
            if not isinstance(args, list) or not args:
                raise SpecError(file, where, f"expected {{choice = [v1, v2, ...]}} (non-empty), got {args!r}")
            return {kind: list(args)}
        if kind == "randint":
            if not (isinstance(args, list) and len(args) == 2 and all(isinstance(x, int) and not isinstance(x, bool)
                                                                     for x in args) and args[0] <= args[1]):
                raise SpecError(file, where, f"expected {{randint = [low, high]}} (integers, inclusive), got {args!r}")
            return {kind: list(args)}
    raise SpecError(file, where, "expected {uniform = [a, b]}, {loguniform = [a, b]}, {randint = [a, b]} "
                                 f"or {{choice = [...]}}, got {value!r}")


def _candidate_values(spec: SweepSpec, key: str) -> list[Any]:
    """Every value a key can take, for validation (a uniform range contributes its two ends)."""
    vals = list(spec.grid.get(key, []))
    dist = spec.random.get(key)
    if dist is not None:
        kind, args = next(iter(dist.items()))
        vals.extend(args)
    return vals


# --- validation ---------------------------------------------------------------------------------
def validate(spec: SweepSpec, file: str) -> None:
    """Check every varied key and value, and that every problem loads with every override combination."""
    classes = available_controllers()
    for c, params in spec.controller_params.items():
        make_controller(c, **params)  # ParameterError names the controller and the key
    for key, v in spec.overrides.items():
        check_value(key, v, file)
    for key in spec.varied_keys:
        section = "grid" if key in spec.grid else "random"
        if key.startswith(CONTROLLER_PREFIX):
            pname = key[len(CONTROLLER_PREFIX):]
            having = [c for c in spec.controllers if pname in classes[c].param_spec()]
            if not having:
                raise SpecError(file, f"{section}.{key}", f"no listed controller ({', '.join(spec.controllers)}) "
                                                          f"has a parameter {pname!r}")
            for c in having:
                for v in _candidate_values(spec, key):
                    try:
                        make_controller(c, **{**spec.controller_params.get(c, {}), pname: v})
                    except ParameterError as exc:
                        raise SpecError(file, f"{section}.{key}", str(exc)) from None
        else:
            if key_kind(key) is None:
                raise SpecError(file, f"{section}.{key}", "unknown key: not a problem key (section.key, e.g. "
                                                          "limits.retreat_max_m) nor controller.<parameter>")
            for v in _candidate_values(spec, key):
                try:
                    check_value(key, v, file)
                except ProblemError as exc:
                    raise SpecError(file, f"{section}.{key}", exc.detail) from None
    # Combinations can still be invalid (e.g. sim.dt > sim.t_max): build each problem with them.
    problem_keys = [k for k in spec.varied_keys if not k.startswith(CONTROLLER_PREFIX)]
    combos = _problem_override_sets(spec, problem_keys)
    for path in spec.problems:
        try:
            base = load_problem(path, spec.fixed_overrides(path) or None)
        except ProblemError as exc:
            if spec.path is None:  # no spec file (a comparison): the problem's own error
                raise
            raise SpecError(file, "sweep.problems", f"problem file does not load: {exc}") from None
        spec.loaded[path] = base
        for ov in combos:
            try:
                spec.built[(path, _canon(ov))] = base.with_overrides(ov)
            except ProblemError as exc:
                raise SpecError(file, ", ".join(ov) or None,
                                f"invalid for problem {path} with {json.dumps(ov)}: {exc.detail}") from None


def _canon(overrides: dict[str, Any]) -> str:
    return json.dumps(overrides, sort_keys=True, default=str)


def _problem_override_sets(spec: SweepSpec, keys: list[str]) -> list[dict[str, Any]]:
    if not keys:
        return []
    unique: dict[str, dict[str, Any]] = {}
    for run in _value_sets(spec):  # streamed: stops as soon as there are too many to build each
        o = {k: v for k, v in run.items() if k in keys}
        unique.setdefault(_canon(o), o)
        if len(unique) > MAX_FULL_VALIDATION:
            return [{k: v} for k in keys for v in _candidate_values(spec, k)]
    return list(unique.values())


# --- expansion ----------------------------------------------------------------------------------
def random_samples(spec: SweepSpec) -> list[dict[str, Any]]:
    """The ``count`` seeded random draws (the same draws for every grid point)."""
    if not spec.random:
        return [{}]
    rng = np.random.default_rng(spec.random_seed)
    cols: dict[str, list[Any]] = {}
    for key, dist in spec.random.items():  # one column at a time, in spec order: reproducible
        kind, args = next(iter(dist.items()))
        if kind == "uniform":
            cols[key] = [float(x) for x in rng.uniform(args[0], args[1], spec.random_count)]
        elif kind == "loguniform":
            cols[key] = [float(x) for x in np.exp(rng.uniform(math.log(args[0]), math.log(args[1]),
                                                              spec.random_count))]
        elif kind == "randint":
            cols[key] = [int(x) for x in rng.integers(args[0], args[1] + 1, spec.random_count)]
        else:
            idx = rng.integers(0, len(args), spec.random_count)
            cols[key] = [args[int(i)] for i in idx]
    return [{k: cols[k][i] for k in cols} for i in range(spec.random_count)]


def grid_points(spec: SweepSpec) -> list[dict[str, Any]]:
    """The Cartesian product of the grid (one empty point when there is no grid)."""
    return list(iter_grid_points(spec))


def iter_grid_points(spec: SweepSpec) -> Iterator[dict[str, Any]]:
    """The grid's points one at a time: expansion streams rather than building the product."""
    keys = list(spec.grid)
    for combo in itertools.product(*(spec.grid[k] for k in keys)):
        yield dict(zip(keys, combo, strict=True))


def _value_sets(spec: SweepSpec) -> Iterator[dict[str, Any]]:
    samples = random_samples(spec)  # drawn once, crossed with every grid point
    return ({**g, **r} for g in iter_grid_points(spec) for r in samples)


def run_key(problem_hash: str, controller: str, params: dict[str, Any], code: str | None = None) -> str:
    """The stable key of a run: problem content (with overrides), controller, every parameter, and the
    code that runs it (``code_fingerprint()`` by default): results of older code are never reused."""
    text = json.dumps({"problem": problem_hash, "controller": controller, "params": params,
                       "code": code if code is not None else code_fingerprint()}, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:24]


def expand(spec: SweepSpec) -> list[RunSpec]:
    """Every run of the sweep, in a stable order (problems, value sets, controllers), without duplicates.

    A ``controller.<p>`` key applies only to the controllers that have ``p``; for the others the runs
    that differ only in that key are the same run (same key) and appear once.
    """
    classes = available_controllers()
    runs: dict[str, RunSpec] = {}
    for path in spec.problems:
        fixed = spec.fixed_overrides(path)
        base: Problem = spec.loaded.get(path) or load_problem(path, fixed or None)
        for vals in _value_sets(spec):
            varied_problem = {k: v for k, v in vals.items() if not k.startswith(CONTROLLER_PREFIX)}
            problem = base
            if varied_problem:
                problem = spec.built.get((path, _canon(varied_problem))) or base.with_overrides(varied_problem)
            phash = problem.content_hash()
            for c in spec.controllers:
                pspec = classes[c].param_spec()
                given = {**spec.controller_params.get(c, {}),
                         **{k[len(CONTROLLER_PREFIX):]: v for k, v in vals.items()
                            if k.startswith(CONTROLLER_PREFIX) and k[len(CONTROLLER_PREFIX):] in pspec}}
                params = make_controller(c, **given).params
                varied = {k: v for k, v in vals.items()
                          if not k.startswith(CONTROLLER_PREFIX) or k[len(CONTROLLER_PREFIX):] in pspec}
                key = run_key(phash, c, params)
                if key not in runs:
                    runs[key] = RunSpec(key=key, problem_path=str(path), problem=base.name, problem_hash=phash,
                                        controller=c, params=params, overrides={**fixed, **varied_problem},
                                        varied=varied)
    return list(runs.values())
