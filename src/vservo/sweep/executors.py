"""Where the runs execute: a local process pool, or a Dask (``dask.distributed``) cluster.

Both executors hand every result back to the sweep process, which alone writes the store. The local
pool gives each worker process one run at a time, so when a worker dies the run it was doing is known
exactly: it is retried once on a fresh worker, then recorded as failed. Dask reschedules the runs of a
lost worker itself; a run that keeps killing workers comes back as ``KilledWorker`` and is recorded as
failed.
"""

from __future__ import annotations

import contextlib
import itertools
import logging
import multiprocessing as mp
import os
import signal
import socket
import sys
import threading
import time
import tomllib
import traceback
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from multiprocessing.connection import Connection, wait
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import VservoError
from ..problem import Problem, load_problem, problem_from_dict
from .spec import SpecError
from .store import ERROR_STATUS, FAILED_STATUS

Task = dict[str, Any]
Result = dict[str, Any]
RunFunction = Callable[[Task], Result]
OnResult = Callable[[Result], None]
Claim = Callable[[Task], bool]
MAX_ATTEMPTS = 2  # a run whose worker died is retried once
CONNECT_TIMEOUT_S = 5.0  # a Dask scheduler that does not answer within this is taken as a wrong address
STARTUP_TIMEOUT_S = 300.0
_READY = "vservo-sweep-worker-ready"
ARGS = "sweep arguments"  # the "file" named by errors in the executor options


def _worker_name() -> str:
    try:
        from distributed import get_worker

        return get_worker().address
    except (ImportError, ValueError):
        return f"{socket.gethostname()}:{os.getpid()}"


def _load(task: Task) -> Problem:
    """The task's problem with its overrides: from its file, or (a cluster worker without the sweep's
    files) from the text the sweep process read."""
    path = Path(task["problem_path"])
    if path.is_file() or not task.get("problem_text"):
        return load_problem(path, task["overrides"] or None)
    problem = problem_from_dict(tomllib.loads(task["problem_text"]), path)
    return problem.with_overrides(task["overrides"]) if task["overrides"] else problem


def min_joint_margin(problem: Problem, q: np.ndarray) -> float | None:
    """Smallest distance (rad) of any bounded joint to the model's position limits over a run (None: no joints)."""
    iq, _ = problem.robot.bounded_joints
    if iq.size == 0 or len(q) == 0:
        return None
    lo, hi = problem.robot.position_lower[iq], problem.robot.position_upper[iq]
    qq = q[:, iq]
    return float(np.min(np.minimum(qq - lo, hi - qq)))


def trajectory_path(folder: str | Path, key: str) -> Path:
    """The compact trajectory file of a run (written when the task names a ``trajectory_dir``)."""
    return Path(folder) / f"{key}.npz"


def save_compact(path: Path, traj: Any) -> None:
    """What a report's figures need, in float32 where precision does not matter; written atomically."""
    problem = traj.problem
    iq, _ = problem.robot.bounded_joints
    names = problem.robot.joint_names()
    tmp = path.with_name(f"{path.stem}.tmp{os.getpid()}.npz")
    np.savez_compressed(
        tmp, t=traj.t, pixels=traj.pixels.astype(np.float32), error_px=traj.error_px.astype(np.float32),
        camera_position=traj.camera_position.astype(np.float32), retreat_m=traj.retreat_m.astype(np.float32),
        twist=traj.twist.astype(np.float32), q=traj.q[:, iq].astype(np.float32), joint_index=iq,
        joint_names=np.array([names[i] if i < len(names) else str(i) for i in iq]),
        step_time_us=traj.step_time_us.astype(np.float32))
    tmp.replace(path)


def _write_replay(traj: Any, path: Path) -> None:
    """The run's replay page (the report links it when it exists); a failure leaves the run's result alone."""
    from ..replay import write_replay

    try:
        write_replay(traj, path)
    except Exception as exc:  # noqa: BLE001 (the run's result stands without its replay)
        print(f"vservo: no replay for run {path.stem}: {type(exc).__name__}: {exc}", file=sys.stderr)


def execute_run(task: Task) -> Result:
    """Run one task (in a worker): load the problem with its overrides, build the controller, simulate.

    With ``task["trajectory_dir"]`` the compact trajectory is written there (before the result is
    returned, so a stored result always has its file). Never raises for the run's own failure: an
    exception becomes ``status = "error"`` with its text.
    """
    from .. import make_controller, simulate

    t0 = time.perf_counter()
    out: Result = {"key": task["key"], "worker": _worker_name()}
    try:
        problem = _load(task)
        if task.get("problem_hash") and problem.content_hash() != task["problem_hash"]:
            # The run key names the content the sweep validated: never store another content's result under it.
            raise VservoError(f"{task['problem_path']}: the problem file changed since the sweep started; "
                              "run the sweep again")
        controller = make_controller(task["controller"], **task["params"])
        traj = simulate(problem, controller)
        metrics = traj.metrics.to_dict()
        out.update(status=metrics["status"], metrics=metrics,
                   error=traj.message or None if metrics["status"] == "solver_failed" else None,
                   message=traj.message or None, t_max=problem.sim.t_max,
                   min_joint_margin_rad=min_joint_margin(problem, traj.q))
        if task.get("trajectory_dir"):
            save_compact(trajectory_path(task["trajectory_dir"], task["key"]), traj)
            if task.get("replay"):  # the report's 3D replay page beside it
                _write_replay(traj, Path(task["trajectory_dir"]) / f"{task['key']}.html")
    except Exception as exc:  # noqa: BLE001 (recorded with the run, the sweep goes on)
        tb = traceback.format_exc(limit=6)
        out.update(status=ERROR_STATUS, metrics=None, error=f"{type(exc).__name__}: {exc}\n{tb}",
                   message=f"{type(exc).__name__}: {exc}")
    out["wall_time_s"] = time.perf_counter() - t0
    return out


def execute_batch(run_function: RunFunction, tasks: list[Task]) -> list[Result]:
    """Run several tasks in one worker call (one scheduler round trip for all of them)."""
    return [run_function(task) for task in tasks]


def failed_result(task: Task, message: str, attempts: int) -> Result:
    """The result of a task the harness could not run (its worker died): status ``failed``."""
    return {"key": task["key"], "status": FAILED_STATUS, "metrics": None, "error": message, "message": message,
            "worker": None, "wall_time_s": None, "attempts": attempts}


# --- local process pool -------------------------------------------------------------------------
PARENT_CHECK_S = 1.0  # how often a worker looks whether its sweep process is still there


def die_with_parent(parent_pid: int) -> None:
    """End this process when ``parent_pid`` (the sweep process) is gone, even in the middle of a run.

    On Linux the kernel does it (``PR_SET_PDEATHSIG``: SIGKILL the moment the parent dies); everywhere a
    daemon thread also checks every second that the parent is still ours (a killed parent re-parents us).
    """
    if sys.platform.startswith("linux"):
        with contextlib.suppress(OSError, AttributeError):
            import ctypes

            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(1, signal.SIGKILL, 0, 0, 0)  # 1 = PR_SET_PDEATHSIG
    if os.getppid() != parent_pid:  # it died before the above took effect
        os._exit(1)

    def watch() -> None:
        while True:
            time.sleep(PARENT_CHECK_S)
            if os.getppid() != parent_pid:
                os._exit(1)

    threading.Thread(target=watch, name="vservo-parent-watch", daemon=True).start()


def _worker_main(conn: Connection, fn: RunFunction, parent_pid: int | None = None) -> None:
    # Ctrl-C reaches the whole process group: the sweep process decides, workers keep quiet.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if parent_pid is not None:
        die_with_parent(parent_pid)
    try:
        conn.send(_READY)
    except OSError:
        return
    while True:
        try:
            task = conn.recv()
        except (EOFError, OSError):  # the sweep process is gone
            return
        if task is None:
            return
        result = fn(task)
        try:
            conn.send(result)
        except (BrokenPipeError, OSError):
            return


@dataclass
class _Slot:
    process: Any
    conn: Connection
    task: Task | None = None


@dataclass
class LocalExecutor:
    """A pool of ``workers`` processes (default: the core count), one run in flight per process."""

    workers: int | None = None
    run_function: RunFunction = execute_run
    # spawn: a clean interpreter per worker (no inherited threads or solver state); fork (where the
    # platform has it) starts faster and keeps controllers registered at run time (plug-ins, tests).
    start_method: str = "spawn"
    slots: list[_Slot] = field(default_factory=list, init=False)

    @property
    def n_workers(self) -> int:
        return max(1, self.workers or os.cpu_count() or 1)

    def describe(self) -> str:
        return f"local ({self.n_workers} worker process{'es' if self.n_workers > 1 else ''})"

    def _spawn(self) -> _Slot:
        ctx: Any = mp.get_context(self.start_method)
        parent, child = ctx.Pipe(duplex=True)
        proc = ctx.Process(target=_worker_main, args=(child, self.run_function, os.getpid()), daemon=True,
                           name="vservo-sweep-worker")
        proc.start()
        child.close()  # only the worker holds its end: its death shows up as EOF here
        return _Slot(proc, parent)

    def _await_ready(self, slot: _Slot) -> None:
        """Wait for a new worker's hello; one that dies first cannot start at all: stop the sweep."""
        try:
            if slot.conn.poll(STARTUP_TIMEOUT_S) and slot.conn.recv() == _READY:
                return
        except (EOFError, OSError):
            pass
        slot.process.join(timeout=5)
        raise VservoError(f"a sweep worker process failed to start (exit code {slot.process.exitcode}); with the "
                          f"'{self.start_method}' start method the main module must be importable (run the sweep "
                          "from a script file or `vservo sweep run`, not from stdin)")

    def run(self, tasks: list[Task], on_result: OnResult, claim: Claim | None = None) -> None:
        """Execute ``tasks``; ``on_result`` is called in this process once per task that ran.

        ``claim(task)``, when given, is asked just before a task starts; a task it refuses (another
        process took it) is skipped.
        """
        if not tasks:
            return
        queue: deque[Task] = deque(tasks)
        attempts: dict[str, int] = {}
        n = min(self.n_workers, len(tasks))
        try:
            self.slots = [self._spawn() for _ in range(n)]
            for slot in self.slots:  # they start in parallel
                self._await_ready(slot)
            while True:
                for slot in self.slots:
                    while slot.task is None and queue:
                        task = queue.popleft()
                        if task["key"] not in attempts and claim is not None and not claim(task):
                            continue
                        slot.task = task
                        attempts[task["key"]] = attempts.get(task["key"], 0) + 1
                        slot.conn.send(task)
                busy = [s for s in self.slots if s.task is not None]
                if not busy:
                    break
                ready = set(wait([s.conn for s in busy] + [s.process.sentinel for s in busy]))
                for i, slot in enumerate(self.slots):
                    if slot.task is None or (slot.conn not in ready and slot.process.sentinel not in ready):
                        continue
                    result = None
                    if slot.conn in ready or slot.conn.poll():
                        try:
                            result = slot.conn.recv()
                        except (EOFError, OSError):
                            result = None
                    task, slot.task = slot.task, None
                    if result is not None:
                        result["attempts"] = attempts[task["key"]]
                        on_result(result)
                        continue
                    # The worker died during this task: replace it, retry the task once.
                    slot.process.join(timeout=5)
                    code = slot.process.exitcode
                    slot.conn.close()
                    self.slots[i] = self._spawn()
                    self._await_ready(self.slots[i])
                    if attempts[task["key"]] < MAX_ATTEMPTS:
                        queue.appendleft(task)
                    else:
                        on_result(failed_result(task, f"worker process died (exit code {code}) on each of "
                                                      f"{MAX_ATTEMPTS} attempts", attempts[task["key"]]))
        finally:
            self.shutdown()

    def shutdown(self) -> None:
        for slot in self.slots:
            if slot.task is None:  # idle: ask it to exit
                with contextlib.suppress(OSError):
                    slot.conn.send(None)
        for slot in self.slots:
            if slot.task is not None and slot.process.is_alive():
                slot.process.terminate()  # interrupted mid-run: that run was not committed, a rerun does it
            slot.process.join(timeout=5)
            if slot.process.is_alive():
                slot.process.kill()
                slot.process.join(timeout=5)
            slot.conn.close()
        self.slots = []


# --- Dask ---------------------------------------------------------------------------------------
@dataclass
class DaskExecutor:
    """Runs on a ``dask.distributed`` cluster: the one at ``scheduler`` (``tcp://host:port``), or a
    local cluster of ``workers`` single-threaded processes started for the sweep."""

    scheduler: str | None = None
    workers: int | None = None
    run_function: RunFunction = execute_run
    window: int | None = None  # batches in flight (default: 4 per worker thread, at least 8)
    batch: int | None = None  # runs per task (default: from the sweep's size, at most 8)
    connect_timeout_s: float = CONNECT_TIMEOUT_S
    _n_threads: int = field(default=0, init=False)

    def describe(self) -> str:
        where = self.scheduler or "a local cluster"
        return f"dask ({where}, {self._n_threads or '?'} worker thread(s))"

    def run(self, tasks: list[Task], on_result: OnResult) -> None:
        """Execute ``tasks`` on the cluster; ``on_result`` is called in this process once per task."""
        if not tasks:
            return
        from ..errors import require_extra

        require_extra("distributed", "sweep", "--executor dask")
        import dask
        from distributed import Client, KilledWorker, LocalCluster, as_completed

        cluster = None
        # For the cluster started here: allowed-failures = 0, so a batch on a worker that dies comes back
        # at once as KilledWorker and this loop retries each of its runs alone, once (the local pool's
        # rule); worker-saturation = 1, so a worker holds only the batch it runs and a death charges no
        # queued batch (batching, not queueing ahead, hides the scheduler's round trip).
        with dask.config.set({"distributed.scheduler.allowed-failures": 0,
                              "distributed.scheduler.worker-saturation": 1.0}):
            if self.scheduler:
                print(f"vservo: connecting to the Dask scheduler at {self.scheduler} (timeout "
                      f"{self.connect_timeout_s:g} s)", file=sys.stderr, flush=True)
                try:
                    client = Client(self.scheduler, timeout=self.connect_timeout_s)
                except (OSError, TimeoutError, ValueError) as exc:
                    raise SpecError(None, "--scheduler", f"{self.scheduler}: no Dask scheduler answered within "
                                                         f"{self.connect_timeout_s:g} s ({exc}); expected the "
                                                         "address of a running scheduler, tcp://HOST:PORT") from None
            else:
                n = max(1, self.workers or os.cpu_count() or 1)
                cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True, dashboard_address=None,
                                       silence_logs=logging.ERROR)
                client = Client(cluster)
        futures: dict[Any, list[Task]] = {}
        attempts: dict[str, int] = {}  # worker deaths each run has been through
        try:
            if self.scheduler and self.workers:
                client.wait_for_workers(1, timeout=self.connect_timeout_s)
            self._n_threads = sum(client.nthreads().values()) or 1
            window = self.window or max(8, 4 * self._n_threads)
            # Runs last tens of ms: batching them amortises the scheduler's per-task cost, while
            # keeping enough batches (>= 8 per worker thread) for the load to stay balanced.
            size = self.batch or max(1, min(8, len(tasks) // (8 * self._n_threads)))
            pending: deque[list[Task]] = deque(tasks[i:i + size] for i in range(0, len(tasks), size))
            done_keys: set[str] = set()

            submitted = itertools.count()

            def submit(batch: list[Task]) -> Any:
                # One task group for every batch (the tuple's first item), so the scheduler queues them
                # as siblings and hands a worker its next batch only when it is free.
                key = ("vservo-runs", next(submitted))
                fut = client.submit(execute_batch, self.run_function, batch, key=key, pure=False)
                futures[fut] = batch
                return fut

            def deliver(result: Result) -> None:
                if result["key"] not in done_keys:  # never twice, whatever the cluster did
                    done_keys.add(result["key"])
                    on_result(result)

            # The first window goes in one message, so the scheduler sees the group's size (and queues
            # it) before it places any batch. with_results: results are gathered in the background.
            first = [pending.popleft() for _ in range(min(window, len(pending)))]
            first_futures = client.map(execute_batch, [self.run_function] * len(first), first,
                                       key=[("vservo-runs", next(submitted)) for _ in first], pure=False)
            futures.update(zip(first_futures, first, strict=True))
            ac = as_completed(first_futures, with_results=True, raise_errors=False)
            for fut, value in ac:
                batch = futures.pop(fut)
                if fut.status == "finished":
                    for result in value:
                        result["attempts"] = attempts.get(result["key"], 0) + 1
                        deliver(result)
                elif fut.status == "error":
                    # as_completed(raise_errors=False) hands over (type, exception, traceback)
                    err = value[1] if isinstance(value, tuple) and len(value) == 3 else value
                    if isinstance(err, KilledWorker):
                        # Which run killed the worker is unknown: each run of the batch is retried alone.
                        retry = []
                        for task in batch:
                            n = attempts[task["key"]] = attempts.get(task["key"], 0) + 1
                            if n < MAX_ATTEMPTS:
                                retry.append([task])
                            else:
                                deliver(failed_result(task, f"dask worker died on each of {n} attempts ({err})", n))
                        pending.extendleft(reversed(retry))
                    else:
                        for task in batch:  # the harness failed (not the run): a plain rerun retries it
                            deliver(failed_result(task, f"{type(err).__name__}: {err}", 1))
                else:  # cancelled (e.g. the scheduler restarted): record nothing, a rerun does it
                    fut.release()
                    continue
                fut.release()
                while pending and len(futures) < window:
                    ac.add(submit(pending.popleft()))
        finally:
            if futures:
                with contextlib.suppress(Exception):
                    client.cancel(list(futures))
            with contextlib.suppress(Exception):
                client.close()
            if cluster is not None:
                with contextlib.suppress(Exception):
                    cluster.close()


def make_executor(kind: str = "local", workers: int | None = None, scheduler: str | None = None,
                  run_function: RunFunction = execute_run, start_method: str = "spawn"
                  ) -> LocalExecutor | DaskExecutor:
    """``local`` or ``dask`` (``scheduler``: address of an existing cluster; default a local one)."""
    if workers is not None and (not isinstance(workers, int) or workers < 1):
        raise SpecError(ARGS, "workers", f"expected an integer >= 1, got {workers!r}")
    if kind == "local":
        if scheduler:
            raise SpecError(ARGS, "scheduler", "only with the dask executor")
        return LocalExecutor(workers=workers, run_function=run_function, start_method=start_method)
    if kind == "dask":
        if scheduler is not None and "://" not in scheduler and ":" not in scheduler:
            raise SpecError(ARGS, "scheduler", f"expected an address like tcp://HOST:PORT, got {scheduler!r}")
        return DaskExecutor(scheduler=scheduler, workers=workers, run_function=run_function)
    raise SpecError(ARGS, "executor", f"expected 'local' or 'dask', got {kind!r}")
