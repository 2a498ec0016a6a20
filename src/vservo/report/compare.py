"""The comparison grid: every problem x controller, run once and kept in the output folder.

Each run is identified by a key hashed from the problem's content (after overrides), the controller's
name, its full parameter set (defaults included) and a fingerprint of the vservo code, so a second
``compare`` with the same arguments finds every result in ``OUT/runs/<key>.json`` and runs nothing; a
changed problem file, parameter, default or line of code gets a new key. A run writes its trajectory
(``<key>.npz``, compact: what the figures need) before its record (``<key>.json``), so a record on disk
always has its data. A run that raises is
recorded with status ``error`` and the exception, never dropped.
"""

from __future__ import annotations

import hashlib
import json
import math
import multiprocessing as mp
import os
import time
import traceback
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..controllers import available_controllers, make_controller
from ..errors import ParameterError, ProblemError
from ..fingerprint import code_fingerprint
from ..metrics import Metrics
from ..problem import Problem, find_problems, load_problem

ERROR_STATUS = "error"  # the run raised outside the controller's step (a failed reset, a bad model, ...)
RECORD_VERSION = 1


@dataclass
class RunSpec:
    """One cell of the grid: a problem file (with overrides) and a controller with its parameters."""

    problem_file: str
    problem_name: str
    problem_hash: str
    controller: str
    params: dict[str, Any]  # the controller's full parameter set (defaults included)
    user_params: dict[str, Any] = field(default_factory=dict)  # as given on the command line
    overrides: dict[str, Any] = field(default_factory=dict)  # problem keys (e.g. sim.t_max)

    @property
    def key(self) -> str:
        """Cache key: problem content, controller, parameters, code."""
        text = json.dumps({"problem": self.problem_hash, "controller": self.controller, "params": self.params,
                           "code": code_fingerprint()}, sort_keys=True, default=str)
        return hashlib.sha256(text.encode()).hexdigest()[:20]


@dataclass
class CompareResult:
    """What ``compare`` ran and found: records in grid order (problems, then controllers)."""

    specs: list[RunSpec]
    records: list[dict[str, Any]]
    ran: list[str]  # keys run by this call
    reused: list[str]  # keys found in the output folder
    wall_time_s: float


# --- building the grid ---------------------------------------------------------------------------
def parse_controller_params(items: Sequence[tuple[str, Any]], controllers: Sequence[str]) -> dict[str, dict]:
    """``[("ibvs.gain", 2.0), ...]`` -> ``{"ibvs": {"gain": 2.0}}``; each prefix must be a compared controller."""
    out: dict[str, dict] = {c: {} for c in controllers}
    for dotted, value in items:
        name, sep, key = dotted.partition(".")
        if not sep or not key:
            raise ParameterError("?", dotted, "expected --param controller.key=value (e.g. ibvs.gain=2.0)")
        if name not in out:
            raise ParameterError(name, key, f"--param names a controller that is not compared "
                                            f"(compared: {', '.join(controllers)})")
        out[name][key] = value
    return out


def resolve_problem_files(items: Sequence[str | Path]) -> list[Path]:
    """Files as given; a folder stands for every problem file under it."""
    files: list[Path] = []
    for item in items:
        path = Path(item)
        if path.is_dir():
            found = find_problems(path)
            if not found:
                raise ProblemError(str(path), None, "no problem files (*.toml) in this folder")
            files.extend(found)
        elif path.is_file():
            files.append(path)
        else:
            raise ProblemError(str(path), None, "no such file or folder")
    return files


def build_grid(problem_files: Sequence[Path], controllers: Sequence[str] | None = None,
               params: dict[str, dict] | None = None, overrides: dict[str, Any] | None = None
               ) -> tuple[list[Problem], list[RunSpec]]:
    """Load every problem (bad files raise ProblemError), check the controllers and parameters
    (ParameterError), and list the runs: for each problem, each controller, in the given order."""
    regs = available_controllers()
    names = list(controllers) if controllers else list(regs)
    for name in names:
        if name not in regs:
            raise ParameterError(name, None, f"unknown controller (available: {', '.join(regs)})")
    if len(set(names)) != len(names):
        raise ParameterError(",".join(names), None, "a controller is listed twice in --controllers")
    params = params or {}
    full = {name: make_controller(name, **params.get(name, {})).params for name in names}
    problems, specs = [], []
    seen: set[str] = set()
    for path in problem_files:
        problem = load_problem(path, overrides or None)
        h = problem.content_hash()
        if h in seen:  # the same content twice (a file listed twice): run it once
            continue
        seen.add(h)
        problems.append(problem)
        for name in names:
            specs.append(RunSpec(str(path), problem.name, h, name, dict(full[name]), dict(params.get(name, {})),
                                 dict(overrides or {})))
    return problems, specs


# --- running one cell ----------------------------------------------------------------------------
def _record_path(runs_dir: Path, key: str) -> Path:
    return runs_dir / f"{key}.json"


def traj_path(runs_dir: Path, key: str) -> Path:
    """The compact trajectory file of a run."""
    return runs_dir / f"{key}.npz"


def _base_record(spec: RunSpec) -> dict[str, Any]:
    return {"record_version": RECORD_VERSION, "key": spec.key, "problem": spec.problem_name,
            "problem_file": spec.problem_file, "problem_hash": spec.problem_hash, "controller": spec.controller,
            "params": spec.params, "overrides": spec.overrides}


def error_record(spec: RunSpec, message: str, tb: str = "") -> dict[str, Any]:
    """The record of a run that raised: status ``error``, metrics absent (None)."""
    rec = _base_record(spec)
    for k in Metrics.keys():
        rec.setdefault(k, None)
    rec.update(status=ERROR_STATUS, converged=False, message=message, error=message, traceback=tb,
               min_joint_margin_rad=None, t_max=None)
    return rec


def min_joint_margin(problem: Problem, q: np.ndarray) -> float | None:
    """Smallest distance (rad) of any bounded joint to the model's position limits over a run (None: no joints)."""
    iq, _ = problem.robot.bounded_joints
    if iq.size == 0 or len(q) == 0:
        return None
    lo, hi = problem.robot.position_lower[iq], problem.robot.position_upper[iq]
    qq = q[:, iq]
    return float(np.min(np.minimum(qq - lo, hi - qq)))


def save_compact(path: Path, traj) -> None:
    """What the report's figures need, in float32 where precision does not matter."""
    problem = traj.problem
    iq, _ = problem.robot.bounded_joints
    names = problem.robot.joint_names()
    np.savez_compressed(
        path, t=traj.t, pixels=traj.pixels.astype(np.float32), error_px=traj.error_px.astype(np.float32),
        camera_position=traj.camera_position.astype(np.float32), retreat_m=traj.retreat_m.astype(np.float32),
        twist=traj.twist.astype(np.float32), q=traj.q[:, iq].astype(np.float32), joint_index=iq,
        joint_names=np.array([names[i] if i < len(names) else str(i) for i in iq]),
        step_time_us=traj.step_time_us.astype(np.float32))


def execute(spec: RunSpec, runs_dir: str | Path) -> dict[str, Any]:
    """Run one cell and write its files; never raises for the run's own failure."""
    runs_dir = Path(runs_dir)
    t0 = time.perf_counter()
    try:
        from ..simulate import simulate

        problem = load_problem(spec.problem_file, spec.overrides or None)
        if problem.content_hash() != spec.problem_hash:
            raise ProblemError(spec.problem_file, None, "the file changed while the comparison was running")
        controller = make_controller(spec.controller, **spec.user_params)
        traj = simulate(problem, controller)
        rec = _base_record(spec)
        rec.update(traj.metrics.to_dict())
        rec["params"] = spec.params
        rec.update(message=traj.message, error=None, traceback="",
                   min_joint_margin_rad=min_joint_margin(problem, traj.q), t_max=problem.sim.t_max)
        save_compact(traj_path(runs_dir, spec.key), traj)
        rec["replay_error"] = _write_replay(traj, runs_dir / f"{spec.key}.html")
    except Exception as exc:  # noqa: BLE001 (a run that raises is a result, recorded with its error)
        rec = error_record(spec, f"{type(exc).__name__}: {exc}", traceback.format_exc(limit=6))
    rec["wall_time_s"] = time.perf_counter() - t0
    write_record(runs_dir, rec)
    return rec


def _write_replay(traj, path: Path) -> str | None:
    """The run's 3D replay page (report/html.py links it); a failure is noted, never fatal."""
    try:
        from .html import write_replay

        write_replay(traj, path)
        return None
    except Exception as exc:  # noqa: BLE001 (the run's result stands without its replay)
        return f"{type(exc).__name__}: {exc}"


def write_record(runs_dir: Path, rec: dict[str, Any]) -> None:
    """Write a record atomically (a reader never sees half a file)."""
    path = _record_path(runs_dir, rec["key"])
    tmp = path.with_suffix(f".json.tmp{os.getpid()}")
    tmp.write_text(json.dumps(_jsonable(rec), indent=1, sort_keys=True))
    tmp.replace(path)


def _jsonable(o: Any) -> Any:
    if isinstance(o, dict):
        return {k: _jsonable(v) for k, v in o.items()}
    if isinstance(o, list | tuple):
        return [_jsonable(v) for v in o]
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, float) and not math.isfinite(o):
        return None if math.isnan(o) else (1e300 if o > 0 else -1e300)
    return o


def load_record(runs_dir: Path, key: str) -> dict[str, Any] | None:
    """A finished record, or None when missing or unreadable (then the run is redone)."""
    path = _record_path(runs_dir, key)
    try:
        rec = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    if rec.get("record_version") != RECORD_VERSION or rec.get("key") != key:
        return None
    if rec.get("status") != ERROR_STATUS and not traj_path(runs_dir, key).is_file():
        return None
    return rec


# --- the grid ------------------------------------------------------------------------------------
def _pool_context() -> mp.context.BaseContext:
    # fork keeps controllers registered at run time (plug-ins, tests) and skips re-importing Pinocchio.
    methods = mp.get_all_start_methods()
    return mp.get_context("fork" if "fork" in methods else "spawn")


def default_jobs() -> int:
    """Worker processes: the CPU count, at most 2 (the runs are short and the machine is shared)."""
    return max(1, min(2, os.cpu_count() or 1))


def run_grid(specs: Sequence[RunSpec], out_dir: str | Path, *, rerun: bool = False, jobs: int | None = None,
             progress: bool = True, on_record: Callable[[dict], None] | None = None) -> CompareResult:
    """Run every spec not already in ``out_dir/runs`` (all of them with ``rerun``) and collect the records."""
    from tqdm import tqdm

    t0 = time.perf_counter()
    runs_dir = Path(out_dir) / "runs"
    runs_dir.mkdir(parents=True, exist_ok=True)
    found: dict[str, dict] = {}
    if not rerun:
        for s in specs:
            rec = load_record(runs_dir, s.key)
            if rec is not None:
                found[s.key] = rec
    pending = [s for s in specs if s.key not in found]
    jobs = default_jobs() if jobs is None else max(1, int(jobs))
    done: dict[str, dict] = {}
    bar = tqdm(total=len(pending), desc="compare", unit="run", disable=not progress or not pending,
               dynamic_ncols=True)
    try:
        if jobs == 1 or len(pending) <= 1:
            for s in pending:
                bar.set_postfix_str(f"{s.problem_name} / {s.controller}", refresh=False)
                done[s.key] = execute(s, runs_dir)
                bar.update(1)
                if on_record:
                    on_record(done[s.key])
        else:
            with ProcessPoolExecutor(max_workers=min(jobs, len(pending)), mp_context=_pool_context()) as pool:
                futures = {pool.submit(execute, s, str(runs_dir)): s for s in pending}
                while futures:
                    finished, _ = wait(futures, return_when=FIRST_COMPLETED)
                    for fut in finished:
                        s = futures.pop(fut)
                        try:
                            rec = fut.result()
                        except Exception as exc:  # noqa: BLE001 (a worker that died: record it, keep going)
                            rec = error_record(s, f"worker failed: {type(exc).__name__}: {exc}")
                            write_record(runs_dir, rec)
                        done[s.key] = rec
                        bar.set_postfix_str(f"{s.problem_name} / {s.controller}: {rec['status']}", refresh=False)
                        bar.update(1)
                        if on_record:
                            on_record(rec)
    finally:
        bar.close()
    records = [done.get(s.key) or found[s.key] for s in specs]
    return CompareResult(list(specs), records, [s.key for s in pending], list(found), time.perf_counter() - t0)


def load_trajectory(out_dir: str | Path, key: str) -> dict[str, np.ndarray] | None:
    """A run's compact trajectory arrays, or None (a run that raised has none)."""
    path = traj_path(Path(out_dir) / "runs", key)
    if not path.is_file():
        return None
    with np.load(path) as data:
        return {k: data[k] for k in data.files}
