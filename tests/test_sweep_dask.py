"""vservo sweep on a real Dask cluster on loopback: same results as the local pool; a killed worker loses nothing."""

from __future__ import annotations

import os
import signal
import socket
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import pandas as pd
import pytest

import vservo.sweep as sweep
from vservo.sweep.store import TIMING_COLUMNS, read_results

distributed = pytest.importorskip("distributed")

DATA = Path(__file__).parent / "data" / "sweep"
SMALL = DATA / "small.toml"
pytestmark = pytest.mark.slow


def compare_frames(a: pd.DataFrame, b: pd.DataFrame) -> None:
    cols = [c for c in a.columns if c not in TIMING_COLUMNS and c != "run_key"]
    a = a.set_index("run_key").sort_index()[cols]
    b = b.set_index("run_key").sort_index()[cols]
    pd.testing.assert_frame_equal(a, b, check_exact=False, rtol=1e-9, atol=0.0)


@pytest.fixture(scope="module")
def local_reference(tmp_path_factory: pytest.TempPathFactory) -> pd.DataFrame:
    return sweep.run(SMALL, tmp_path_factory.mktemp("local") / "local.sqlite", workers=2, progress=False)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture()
def cli_cluster():
    """`dask scheduler` and two `dask worker` processes (no nanny: a killed worker stays dead) on 127.0.0.1."""
    dask_cli = Path(sys.executable).parent / "dask"
    port = _free_port()
    address = f"tcp://127.0.0.1:{port}"
    env = {**os.environ, "DASK_DISTRIBUTED__SCHEDULER__ALLOWED_FAILURES": "1"}
    procs = [subprocess.Popen([str(dask_cli), "scheduler", "--host", "127.0.0.1", "--port", str(port),
                               "--no-dashboard"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env)]
    for i in range(2):
        procs.append(subprocess.Popen([str(dask_cli), "worker", address, "--nthreads", "1", "--no-nanny",
                                       "--host", "127.0.0.1", "--name", f"w{i}", "--no-dashboard"],
                                      stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env))
    client = distributed.Client(address, timeout=60)
    try:
        client.wait_for_workers(2, timeout=60)
        pids = client.run(os.getpid)  # worker address -> pid
        yield address, pids
    finally:
        client.close()
        for p in reversed(procs):
            if p.poll() is None:
                p.terminate()
        for p in procs:
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(timeout=5)


def test_local_dask_cluster_gives_the_local_results(tmp_path: Path, local_reference: pd.DataFrame) -> None:
    cluster = distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                                       dashboard_address=None)
    try:
        df = sweep.run(SMALL, tmp_path / "dask.sqlite", executor="dask", scheduler=cluster.scheduler_address,
                       progress=False)
    finally:
        cluster.close()
    assert len(df) == len(local_reference) == 24
    assert df["worker"].str.startswith("tcp://127.0.0.1:").all()
    assert df["worker"].nunique() == 2  # both workers took part
    compare_frames(local_reference, df)


def test_killed_dask_worker_loses_nothing(tmp_path: Path, local_reference: pd.DataFrame, cli_cluster) -> None:
    address, pids = cli_cluster
    killed: list[str] = []

    def kill_one(row: dict) -> None:
        # Kill the worker that just returned a run: it has already started its next one.
        if not killed and len(seen) >= 4 and row["worker"] in pids:
            killed.append(row["worker"])
            os.kill(pids[row["worker"]], signal.SIGKILL)
        seen.append(row["run_key"])

    seen: list[str] = []
    db = tmp_path / "dask.sqlite"
    t0 = time.monotonic()
    df = sweep.run(SMALL, db, executor="dask", scheduler=address, progress=False, on_result=kill_one)
    assert killed, "no worker was killed"
    assert time.monotonic() - t0 < 120
    assert len(seen) == len(set(seen)) == 24  # each result handed over once
    with sqlite3.connect(db) as conn:
        keys = [r[0] for r in conn.execute("SELECT run_key FROM runs")]
    assert len(keys) == len(set(keys)) == 24
    assert not df["status"].isin(["failed", "error"]).any()
    # The survivor did the rest, including the run the killed worker had started (results the killed
    # worker finished just before dying may still arrive: at most the one or two already sent).
    after = df.set_index("run_key").loc[seen[5:], "worker"]
    assert (after == killed[0]).sum() <= 2 and (after != killed[0]).sum() >= len(after) - 2
    compare_frames(local_reference, read_results(db))


def test_dask_retries_a_dead_worker_once_then_records_failed(tmp_path: Path) -> None:
    """The local pool's rule on Dask: a run whose worker died is retried once, then recorded as failed.

    Enough runs that the scheduler queues them (a worker holds only the batch it runs), so a death
    charges the runs of that batch and no other.
    """
    import cloudpickle

    import test_sweep
    from vservo.sweep.executors import DaskExecutor

    cloudpickle.register_pickle_by_value(test_sweep)  # the workers cannot import the tests folder
    ok = [{"key": f"ok{i}", "mode": "ok"} for i in range(10)]
    tasks = [{"key": "b", "mode": "once", "marker": str(tmp_path / "m")}, *ok, {"key": "c", "mode": "always"}]
    results: list[dict] = []
    try:
        DaskExecutor(workers=2, run_function=test_sweep.crashing_run, batch=1).run(tasks, results.append)
    finally:
        cloudpickle.unregister_pickle_by_value(test_sweep)
    by_key = {r["key"]: r for r in results}
    assert len(results) == len(tasks) and set(by_key) == {t["key"] for t in tasks}
    assert by_key["c"]["status"] == "failed" and by_key["c"]["attempts"] == 2
    assert "died" in by_key["c"]["error"]
    assert by_key["b"]["status"] == "converged" and by_key["b"]["attempts"] == 2
    assert all(by_key[t["key"]]["status"] == "converged" and by_key[t["key"]]["attempts"] == 1 for t in ok)
