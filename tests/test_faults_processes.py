"""Faults a user causes with processes (issue 26, cases 1, 6, 7): two compares into one folder, a sweep
whose parent is killed, Ctrl-C on a long run or compare. Real processes in a temporary folder."""

from __future__ import annotations

import json
import os
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

SRC = Path(__file__).resolve().parents[1] / "src"
SLOW = """
[camera]
width = 640
height = 480
fx = 800.0
fy = 800.0
[robot]
type = "free"
[target]
points = [[-0.25, -0.25, 0.0], [0.25, -0.25, 0.0], [0.25, 0.25, 0.0], [-0.25, 0.25, 0.0]]
[start]
camera = {{ xyz = [0.0, 0.0, -2.0], rpy = [0.0, 0.0, 0.0] }}
[goal]
camera = {{ xyz = [0.0, 0.0, -2.0], rpy = [0.0, 0.0, 0.5] }}
[sim]
dt = 0.01
t_max = {t_max}
"""
SLOW_GAIN = "0.001"  # converges in hours of simulated time: the run lasts its whole t_max


def _problem(folder: Path, t_max: float, name: str = "slow") -> Path:
    path = folder / f"{name}.toml"
    path.write_text(SLOW.format(t_max=t_max))
    return path


def _vservo(*args: str, cwd: Path, **kw) -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": str(SRC)}
    return subprocess.Popen([sys.executable, "-m", "vservo.cli", *args], cwd=cwd, env=env, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, **kw)


def _wait_for(cond, timeout: float, what: str) -> None:
    t0 = time.monotonic()
    while not cond():
        if time.monotonic() - t0 > timeout:
            raise AssertionError(f"timed out after {timeout} s waiting for {what}")
        time.sleep(0.2)


def _rows(db: Path, table: str = "runs") -> int:
    try:
        with sqlite3.connect(db, timeout=5) as conn:
            return int(conn.execute(f"SELECT COUNT(*) FROM {table}").fetchone()[0])
    except sqlite3.Error:
        return 0


def _descendants(pid: int) -> set[int]:
    """Every process below ``pid`` (Linux /proc)."""
    found: set[int] = set()
    todo = [pid]
    while todo:
        p = todo.pop()
        try:
            tasks = os.listdir(f"/proc/{p}/task")
        except OSError:
            continue
        for tid in tasks:
            try:
                kids = {int(x) for x in Path(f"/proc/{p}/task/{tid}/children").read_text().split()}
            except OSError:
                continue
            todo.extend(kids - found)
            found |= kids
    return found


def _alive(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().split()[2] != "Z"
    except OSError:
        return False


# --- case 1: two compares into one --out ----------------------------------------------------------
def test_two_compares_into_one_folder_wait_and_lose_nothing(tmp_path):
    _problem(tmp_path, 3.0, "quick")
    args = ("compare", "quick.toml", "--controllers", "ibvs,pbvs", "--out", "rep", "--jobs", "1", "--no-progress")
    first = _vservo(*args, cwd=tmp_path)
    _wait_for(lambda: (tmp_path / "rep" / "results.sqlite").exists(), 120, "the first compare to start")
    second = _vservo(*args, "--rerun", cwd=tmp_path)  # --rerun: it writes every file again too
    out1, err1 = first.communicate(timeout=600)
    out2, err2 = second.communicate(timeout=600)
    assert first.returncode == 0, err1
    assert second.returncode == 0, err2
    assert "another vservo process is writing this report folder" in err2
    assert "waiting" in err2
    with sqlite3.connect(tmp_path / "rep" / "results.sqlite") as conn:
        keys = [k for (k,) in conn.execute("SELECT run_key FROM runs")]
    assert len(keys) == 2
    for k in keys:  # every stored run still has its trajectory: neither compare deleted the other's
        with np.load(tmp_path / "rep" / "runs" / f"{k}.npz") as data:
            assert len(data["t"]) > 1
    assert "</html>" in (tmp_path / "rep" / "index.html").read_text()
    assert not list((tmp_path / "rep").rglob("*.tmp*")), "a temporary file was left behind"


# --- case 6: workers die with their parent --------------------------------------------------------
@pytest.mark.parametrize("executor", ["local", "dask"])
def test_sweep_workers_die_with_a_killed_parent(tmp_path, executor):
    if executor == "dask":
        pytest.importorskip("distributed")
    _problem(tmp_path, 200.0)
    (tmp_path / "sweep.toml").write_text('[sweep]\nproblems = ["slow.toml"]\ncontrollers = ["ibvs"]\n[grid]\n'
                                         '"controller.gain" = [0.001, 0.0011, 0.0012, 0.0013]\n')
    db = tmp_path / "r.sqlite"
    p = _vservo("sweep", "run", "sweep.toml", "--out", str(db), "--workers", "2", "--executor", executor,
                "--no-progress", cwd=tmp_path)
    try:
        # The runs are claimed (and, for the local pool, sent to ready workers) before they start.
        _wait_for(lambda: _rows(db, "claims") > 0 and len(_descendants(p.pid)) >= 2, 180, "the workers to run")
        time.sleep(3.0 if executor == "dask" else 1.0)  # well inside the runs (each lasts minutes)
        workers = _descendants(p.pid)
        assert workers
    finally:
        os.kill(p.pid, signal.SIGKILL)
        p.communicate(timeout=30)
    t0 = time.monotonic()
    while any(_alive(w) for w in workers) and time.monotonic() - t0 < 15.0:
        time.sleep(0.1)
    left = [w for w in workers if _alive(w)]
    for w in left:  # do not leave them to the next test
        os.kill(w, signal.SIGKILL)
    assert not left, f"worker processes outlived their killed parent by 15 s: {left}"
    assert _rows(db) == 0  # nothing finished: nothing half-stored either


# --- case 7: Ctrl-C, --t-max, progress --------------------------------------------------------------
def test_ctrl_c_on_a_long_run_saves_it_as_interrupted(tmp_path):
    from vservo.trajectory import Trajectory

    _problem(tmp_path, 200.0)
    p = _vservo("run", "slow.toml", "-p", f"gain={SLOW_GAIN}", "--json", "--save", "run.npz", cwd=tmp_path)
    lines: list[str] = []
    # stderr is a pipe, not a terminal: the progress is a line, after 2 s of work
    line = p.stderr.readline()
    lines.append(line)
    assert "simulating slow" in line and "200 s of simulated time" in line
    p.send_signal(signal.SIGINT)
    out, err = p.communicate(timeout=120)
    assert p.returncode == 130, err
    assert "interrupted" in err and "run the same command again" in err and "run.npz" in err
    assert "Traceback" not in err
    m = json.loads(out)
    assert m["status"] == "interrupted" and m["converged"] is False
    assert 0 < m["steps"] < 20000
    traj = Trajectory.load(tmp_path / "run.npz")
    assert traj.status == "interrupted"
    assert traj.steps == m["steps"] and len(traj.t) == traj.steps + 1


def test_t_max_caps_a_run_from_the_command_line(tmp_path):
    _problem(tmp_path, 200.0)
    p = _vservo("run", "slow.toml", "-p", f"gain={SLOW_GAIN}", "--json", "--t-max", "0.5", cwd=tmp_path)
    out, err = p.communicate(timeout=120)
    assert p.returncode == 0, err
    m = json.loads(out)
    assert m["status"] == "timeout" and m["steps"] == 50
    assert "simulating" not in err  # a run under 2 s says nothing
    bad = _vservo("run", "slow.toml", "--t-max", "-1", cwd=tmp_path)
    _, err = bad.communicate(timeout=120)
    assert bad.returncode == 2 and "--t-max" in err and "Traceback" not in err


def test_ctrl_c_on_compare_keeps_finished_runs(tmp_path):
    _problem(tmp_path, 60.0)
    db = tmp_path / "rep" / "results.sqlite"
    # pbvs converges in a second of simulated time; the slow ibvs then runs its full minute
    p = _vservo("compare", "slow.toml", "--controllers", "pbvs,ibvs", "--param", f"ibvs.gain={SLOW_GAIN}",
                "--out", "rep", "--jobs", "1", cwd=tmp_path)
    try:
        _wait_for(lambda: _rows(db) >= 1, 240, "the first run to be stored")
        time.sleep(0.5)
        p.send_signal(signal.SIGINT)
        out, err = p.communicate(timeout=120)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 130, err
    assert "run the same command again to resume" in err and "Traceback" not in err
    assert _rows(db) == 1
    with sqlite3.connect(db) as conn:
        assert conn.execute("SELECT controller FROM runs").fetchone()[0] == "pbvs"
