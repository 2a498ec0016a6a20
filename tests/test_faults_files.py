"""Faults a user causes with files and arguments (issue 26, cases 2, 3, 4, 5, 8, 12): unwritable output
folders, bad .npz files, corrupt or empty results databases, a huge grid, a wrong Dask address. Every
file is made for real in a temporary folder; every command runs as a user runs it (a subprocess)."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from vservo.errors import InputError
from vservo.sweep.spec import SpecError, parse_spec
from vservo.sweep.store import ResultsStore
from vservo.trajectory import Trajectory, TrajectoryFileError

SRC = Path(__file__).resolve().parents[1] / "src"
QUICK = """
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
camera = { xyz = [0.0, 0.0, -2.0], rpy = [0.0, 0.0, 0.0] }
[goal]
camera = { xyz = [0.0, 0.0, -2.0], rpy = [0.0, 0.0, 0.3] }
[sim]
dt = 0.01
t_max = 2.0
"""


def vservo(*args: str, cwd: Path, timeout: float = 300) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(SRC)}
    return subprocess.run([sys.executable, "-m", "vservo.cli", *args], cwd=cwd, env=env, text=True,
                          capture_output=True, timeout=timeout)


def one_line_error(res: subprocess.CompletedProcess, *needles: str) -> None:
    """Exit 2, no traceback, one error line naming what it must."""
    assert res.returncode == 2, (res.returncode, res.stderr)
    assert "Traceback" not in res.stderr
    errors = [ln for ln in res.stderr.splitlines() if ln.startswith("vservo: error:")]
    assert len(errors) == 1, res.stderr
    for n in needles:
        assert n in errors[0], (n, errors[0])


@pytest.fixture
def problem(tmp_path: Path) -> Path:
    path = tmp_path / "quick.toml"
    path.write_text(QUICK)
    return path


@pytest.fixture
def unwritable(tmp_path: Path):
    """A folder nobody may write into: read-only bits, and for root (who ignores them) the immutable flag."""
    folder = tmp_path / "locked"
    folder.mkdir()
    folder.chmod(0o555)
    immutable = False
    if os.geteuid() == 0:
        immutable = subprocess.run(["chattr", "+i", str(folder)], capture_output=True).returncode == 0 \
            if shutil.which("chattr") else False
        if not immutable:
            folder.chmod(0o755)
            pytest.skip("running as root without chattr: no folder is unwritable")
    yield folder
    if immutable:
        subprocess.run(["chattr", "-i", str(folder)], check=True)
    folder.chmod(0o755)


# --- case 2: output paths checked before the work ---------------------------------------------------
def test_unwritable_outputs_fail_before_any_simulation(tmp_path, problem, unwritable):
    res = vservo("run", "quick.toml", "--save", str(unwritable / "run.npz"), cwd=tmp_path)
    one_line_error(res, "--save", "locked", "writable")
    assert res.stdout == ""  # nothing was simulated (the summary would be printed)
    res = vservo("compare", "quick.toml", "--controllers", "ibvs", "--out", str(unwritable / "rep"), cwd=tmp_path)
    one_line_error(res, "--out", "locked")
    (tmp_path / "s.toml").write_text('[sweep]\nproblems = ["quick.toml"]\ncontrollers = ["ibvs"]\n')
    res = vservo("sweep", "run", "s.toml", "--out", str(unwritable / "r.sqlite"), cwd=tmp_path)
    one_line_error(res, "--out", "r.sqlite", "writable")
    assert not list(unwritable.iterdir())


# --- cases 3 and 12: bad .npz files -------------------------------------------------------------
def _bad_npz(folder: Path) -> dict[str, Path]:
    files = {name: folder / f"{name}.npz" for name in ("empty", "random", "missing", "pickled", "truncated")}
    files["empty"].write_bytes(b"")
    files["random"].write_bytes(np.random.default_rng(0).bytes(4096))
    np.savez(files["missing"], t=np.zeros(3))
    np.savez(files["pickled"], t=np.zeros(3), q=np.zeros((3, 6)), oMc=np.zeros((3, 4, 4)),
             problem_data=np.array([{"a": 1}], dtype=object))
    good = folder / "good.npz"
    np.savez_compressed(good, t=np.zeros(3), q=np.zeros((3, 6)), oMc=np.zeros((3, 4, 4)), big=np.arange(10000.0))
    files["truncated"].write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    return files


def test_replay_of_bad_npz_files_exits_2_naming_the_file(tmp_path):
    for name, path in _bad_npz(tmp_path).items():
        res = vservo("replay", str(path), "--out", str(tmp_path / f"{name}.html"), cwd=tmp_path)
        one_line_error(res, f"{name}.npz")
        assert "allow_pickle" not in res.stderr  # never suggest unpickling a file vservo did not write
        assert not (tmp_path / f"{name}.html").exists()
    res = vservo("replay", str(tmp_path / "pickled.npz"), cwd=tmp_path)
    one_line_error(res, "problem_data", "pickled")


def test_trajectory_load_raises_vservo_errors_with_the_file_name(tmp_path, problem):
    from vservo import load_problem, make_controller, simulate

    for name, path in _bad_npz(tmp_path).items():
        with pytest.raises(TrajectoryFileError) as info:
            Trajectory.load(path)
        assert isinstance(info.value, InputError)
        assert f"{name}.npz" in str(info.value) and "allow_pickle" not in str(info.value)
    with pytest.raises(TrajectoryFileError, match="no such file"):
        Trajectory.load(tmp_path / "absent.npz")
    # and a good file round-trips (written atomically: no temporary file is left)
    traj = simulate(load_problem(problem), make_controller("ibvs"))
    traj.save(tmp_path / "run.npz")
    back = Trajectory.load(tmp_path / "run.npz")
    assert back.status == traj.status and back.steps == traj.steps
    np.testing.assert_allclose(back.pixels, traj.pixels, atol=1e-12)
    assert back.metrics.to_dict()["final_error_px"] == pytest.approx(traj.metrics.to_dict()["final_error_px"])
    assert not list(tmp_path.glob("*.tmp*"))
    # an .npz whose problem is not a table
    a = dict(np.load(tmp_path / "run.npz"))
    a["problem_data"] = np.array('"text"')
    np.savez(tmp_path / "odd.npz", **a)
    with pytest.raises(TrajectoryFileError, match="problem_data"):
        Trajectory.load(tmp_path / "odd.npz")


# --- case 4: corrupt and empty results databases -----------------------------------------------------
def _store_with_rows(path: Path, n: int = 300) -> None:
    with ResultsStore(path) as store:
        for i in range(n):
            store.add({"run_key": f"k{i}", "status": "timeout", "problem": "p", "controller": "ibvs",
                       "message": "x" * 200})


def test_corrupt_results_database_exits_2(tmp_path):
    db = tmp_path / "r.sqlite"
    _store_with_rows(db)
    with db.open("r+b") as f:  # overwrite pages inside the runs table
        f.seek(4096 * 3)
        f.write(np.random.default_rng(1).bytes(4096 * 4))
    res = vservo("sweep", "summary", str(db), "--out", str(tmp_path / "sum"), cwd=tmp_path)
    one_line_error(res, "r.sqlite", "corrupt")
    assert not (tmp_path / "sum").exists()
    res = vservo("sweep", "export", str(db), "-f", "csv", "-o", str(tmp_path / "r.csv"), cwd=tmp_path)
    one_line_error(res, "r.sqlite")
    assert not (tmp_path / "r.csv").exists()
    text = tmp_path / "notes.sqlite"
    text.write_text("these are my notes, not a database\n" * 200)
    res = vservo("sweep", "summary", str(text), cwd=tmp_path)
    one_line_error(res, "notes.sqlite", "not an SQLite database")
    assert text.read_text().startswith("these are my notes")


def test_summary_of_an_empty_file_leaves_it_empty(tmp_path):
    empty = tmp_path / "oops.sqlite"
    empty.write_bytes(b"")
    res = vservo("sweep", "summary", str(empty), cwd=tmp_path)
    one_line_error(res, "oops.sqlite", "empty file")
    assert empty.stat().st_size == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["oops.sqlite"]  # no -wal, -shm, no summary folder


# --- case 5: a huge grid --------------------------------------------------------------------------
def test_huge_grid_is_refused_before_it_is_expanded(tmp_path, problem):
    spec = tmp_path / "huge.toml"
    spec.write_text('[sweep]\nproblems = ["quick.toml"]\ncontrollers = ["ibvs", "qp"]\n[grid]\n'
                    '"controller.gain" = { linspace = [0.1, 5.0, 1000] }\n'
                    '"sim.noise_px" = { linspace = [0.0, 1.0, 1000] }\n')
    res = vservo("sweep", "run", str(spec), "--out", str(tmp_path / "r.sqlite"), cwd=tmp_path, timeout=120)
    one_line_error(res, "huge.toml", "2,000,000 runs", "--max-runs 2000000")
    assert not (tmp_path / "r.sqlite").exists()


def test_max_runs_lifts_the_limit(tmp_path, problem):
    spec = tmp_path / "small.toml"
    spec.write_text('[sweep]\nproblems = ["quick.toml"]\ncontrollers = ["ibvs"]\n[grid]\n'
                    '"controller.gain" = [0.5, 1.0, 2.0]\n')
    one_line_error(vservo("sweep", "run", str(spec), "--out", "r.sqlite", "--max-runs", "2", "--dry-run",
                          cwd=tmp_path), "3 runs", "--max-runs 3")
    res = vservo("sweep", "run", str(spec), "--out", "r.sqlite", "--max-runs", "3", "--dry-run", cwd=tmp_path)
    assert res.returncode == 0 and "3 runs" in res.stdout, res.stderr
    with pytest.raises(SpecError, match="max_runs=3"):
        parse_spec({"sweep": {"problems": ["quick.toml"], "controllers": ["ibvs"]},
                    "grid": {"controller.gain": [0.5, 1.0, 2.0]}}, base_dir=tmp_path, max_runs=2)


# --- case 8: a wrong Dask scheduler address ----------------------------------------------------------
def test_wrong_dask_scheduler_exits_2_naming_the_address(tmp_path, problem):
    pytest.importorskip("distributed")
    (tmp_path / "s.toml").write_text('[sweep]\nproblems = ["quick.toml"]\ncontrollers = ["ibvs"]\n')
    res = vservo("sweep", "run", "s.toml", "--out", "r.sqlite", "--executor", "dask", "--scheduler",
                 "tcp://127.0.0.1:9", "--no-progress", cwd=tmp_path, timeout=120)
    one_line_error(res, "--scheduler", "tcp://127.0.0.1:9", "within 5 s")
    assert "connecting to the Dask scheduler at tcp://127.0.0.1:9 (timeout 5 s)" in res.stderr
