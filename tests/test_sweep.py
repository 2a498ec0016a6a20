"""vservo sweep: spec expansion and validation, the results store, resume after SIGKILL, summary and export."""

from __future__ import annotations

import json
import os
import shutil
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

import vservo.sweep as sweep
from vservo.cli import main as vservo_main
from vservo.metrics import Metrics
from vservo.sweep.executors import LocalExecutor, execute_run
from vservo.sweep.spec import SpecError, expand, grid_points, parse_spec, random_samples
from vservo.sweep.store import METRIC_COLUMNS, STAT_METRICS, TIMING_COLUMNS, ResultsStore, read_results

DATA = Path(__file__).parent / "data" / "sweep"
SMALL = DATA / "small.toml"


def spec_dict(**sections) -> dict:
    base = {"sweep": {"name": "t", "problems": ["free-*.toml"], "controllers": ["ibvs"]}}
    for k, v in sections.items():
        if k == "sweep":
            base["sweep"].update(v)
        else:
            base[k] = v
    return base


def compare_frames(a: pd.DataFrame, b: pd.DataFrame) -> None:
    """Same runs and the same metrics, timing columns excluded."""
    cols = [c for c in a.columns if c not in TIMING_COLUMNS]
    a = a.set_index("run_key").sort_index()[[c for c in cols if c != "run_key"]]
    b = b.set_index("run_key").sort_index()[[c for c in cols if c != "run_key"]]
    pd.testing.assert_frame_equal(a, b, check_exact=False, rtol=1e-9, atol=0.0)


# --- expansion ----------------------------------------------------------------------------------
def test_grid_expansion_is_a_cartesian_product_with_stable_keys() -> None:
    spec = parse_spec(spec_dict(
        sweep={"controllers": ["ibvs", "partitioned"]},
        grid={"controller.gain": [0.5, 1], "controller.gain_z": [1.0, 2.0],
              "sim.noise_px": {"linspace": [0.0, 1.0, 3]}, "limits.retreat_max_m": {"logspace": [0.01, 1.0, 3]}}),
        base_dir=DATA)
    pts = grid_points(spec)
    assert len(pts) == 2 * 2 * 3 * 3
    assert sorted({p["sim.noise_px"] for p in pts}) == [0.0, 0.5, 1.0]
    np.testing.assert_allclose(sorted({p["limits.retreat_max_m"] for p in pts}), [0.01, 0.1, 1.0])
    runs = expand(spec)
    n_problems = len(spec.problems)
    assert n_problems == 2
    # partitioned has gain_z: every grid point is a run; ibvs has not: gain_z's two values are one run.
    per_problem = {"partitioned": 36, "ibvs": 18}
    for c, n in per_problem.items():
        assert sum(r.controller == c for r in runs) == n * n_problems
    assert len({r.key for r in runs}) == len(runs)
    ibvs = [r for r in runs if r.controller == "ibvs"]
    assert all("controller.gain_z" not in r.varied and r.params["gain"] in (0.5, 1.0) for r in ibvs)
    assert all(isinstance(r.params["gain"], float) for r in runs)  # coerced by Param
    assert {r.key for r in expand(spec)} == {r.key for r in runs}  # stable
    # The key depends on the problem's content, not on how a value was written.
    same = parse_spec(spec_dict(grid={"controller.gain": [1.0]}), base_dir=DATA)
    as_int = parse_spec(spec_dict(grid={"controller.gain": [1]}), base_dir=DATA)
    assert {r.key for r in expand(same)} == {r.key for r in expand(as_int)}
    noisy = parse_spec(spec_dict(grid={"sim.noise_px": [0.25]}), base_dir=DATA)
    assert not {r.key for r in expand(noisy)} & {r.key for r in expand(same)}


def test_random_samples_are_seeded_and_crossed_with_the_grid() -> None:
    rnd = {"count": 7, "seed": 3, "sim.noise_px": {"uniform": [0.2, 0.8]},
           "controller.interaction": {"choice": ["current", "desired", "mean"]}}
    spec = parse_spec(spec_dict(grid={"controller.gain": [1.0, 2.0]}, random=rnd), base_dir=DATA)
    draws = random_samples(spec)
    assert len(draws) == 7
    assert all(0.2 <= d["sim.noise_px"] <= 0.8 for d in draws)
    assert {d["controller.interaction"] for d in draws} <= {"current", "desired", "mean"}
    assert draws == random_samples(parse_spec(spec_dict(grid={"controller.gain": [1.0, 2.0]}, random=rnd),
                                              base_dir=DATA))
    other = random_samples(parse_spec(spec_dict(random={**rnd, "seed": 4}), base_dir=DATA))
    assert other != draws
    runs = expand(spec)
    assert len(runs) == 2 * 7 * 2  # grid x draws x problems
    for gain in (1.0, 2.0):  # every grid point sees the same draws
        seen = [r.varied["sim.noise_px"] for r in runs if r.params["gain"] == gain and r.problem == "free-rotz"]
        assert seen == [d["sim.noise_px"] for d in draws]


@pytest.mark.parametrize(("sections", "key", "fragment"), [
    ({"grid": {"sim.nosie_px": [0.0]}}, "grid.sim.nosie_px", "unknown key"),
    ({"grid": {"limits.retreat_max_m": ["far"]}}, "grid.limits.retreat_max_m", "expected a number >= 0"),
    ({"grid": {"sim.noise_px": [-1.0]}}, "grid.sim.noise_px", ">= 0"),
    ({"grid": {"controller.gian": [1.0]}}, "grid.controller.gian", "no listed controller (ibvs)"),
    ({"grid": {"controller.gain": ["fast"]}}, "grid.controller.gain", "expected float"),
    ({"grid": {"controller.interaction": ["sideways"]}}, "grid.controller.interaction", "expected one of"),
    ({"random": {"count": 3, "controller.gain": {"uniform": [-2.0, -1.0]}}}, "random.controller.gain", ">= 0.0"),
    ({"random": {"count": 3, "sim.noise_px": {"normal": [0, 1]}}}, "random.sim.noise_px", "uniform"),
    ({"random": {"sim.noise_px": {"uniform": [0, 1]}}}, "random.count", "integer >= 1"),
    ({"grid": {"sim.noise_px": {"linspace": [0.0, 1.0]}}}, "grid.sim.noise_px", "[a, b, n]"),
    ({"grid": {"sim.dt": [2.0]}}, "sim.dt", "dt <= t_max"),
    ({"sweep": {"controllers": ["ibvs", "nope"]}}, "sweep.controllers", "unknown controller 'nope'"),
    ({"sweep": {"problems": ["no-such-*.toml"]}}, "sweep.problems", "matches no problem file"),
    ({"sweep": {"workers": 2}}, "sweep.workers", "unknown key"),
    ({"grdi": {}}, "grdi", "unknown section"),
])
def test_bad_specs_are_rejected_naming_the_key(sections: dict, key: str, fragment: str) -> None:
    with pytest.raises(SpecError) as info:
        parse_spec(spec_dict(**sections), "bad.toml", base_dir=DATA)
    assert info.value.key == key
    assert fragment in str(info.value)
    assert "bad.toml" in str(info.value)


def test_controller_key_names_the_controllers_that_lack_it() -> None:
    # gain_z exists for partitioned only: accepted with [ibvs, partitioned], rejected with [ibvs, pbvs].
    parse_spec(spec_dict(sweep={"controllers": ["ibvs", "partitioned"]}, grid={"controller.gain_z": [1.0]}),
               base_dir=DATA)
    with pytest.raises(SpecError, match=r"no listed controller \(ibvs, pbvs\) has a parameter 'gain_z'"):
        parse_spec(spec_dict(sweep={"controllers": ["ibvs", "pbvs"]}, grid={"controller.gain_z": [1.0]}),
                   base_dir=DATA)


def test_bad_spec_runs_nothing(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    spec = tmp_path / "bad.toml"
    spec.write_text(f'[sweep]\nproblems = ["{DATA}/free-*.toml"]\ncontrollers = ["ibvs"]\n'
                    '[grid]\n"controller.gain" = [1.0, "x"]\n')
    out = tmp_path / "r.sqlite"
    assert vservo_main(["sweep", "run", str(spec), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "grid.controller.gain" in err and str(spec) in err
    assert not out.exists()
    with pytest.raises(SpecError):
        sweep.run(spec, out)
    assert not out.exists()


def test_example_specs_are_valid() -> None:
    root = Path(__file__).resolve().parents[1] / "sweeps"
    specs = sorted(root.glob("*.toml"))
    assert specs, "sweeps/ holds example specs"
    for path in specs:
        assert expand(sweep.load_spec(path)), path


# --- store, errors, worker deaths ---------------------------------------------------------------
def test_store_never_duplicates_and_keeps_contract_columns(tmp_path: Path) -> None:
    spec = parse_spec(spec_dict(grid={"controller.gain": [2.0]}), base_dir=DATA)
    r = expand(spec)[0]
    res = execute_run(r.task())
    assert set(res["metrics"]) == set(Metrics.keys())
    row = sweep.result_row(r, res, "t", "x")
    with ResultsStore(tmp_path / "s.sqlite") as store:
        assert store.add(row)
        assert not store.add({**row, "final_error_px": -1.0})  # the stored run wins
        assert store.count() == 1
    df = read_results(tmp_path / "s.sqlite")
    assert len(df) == 1 and df["final_error_px"][0] == res["metrics"]["final_error_px"]
    # statistics ({"median", "p99", "max"}) are stored as one column each: step_time_us_median, ...
    for col in (set(Metrics.keys()) - set(STAT_METRICS) - {"problem", "controller", "params"}) | set(METRIC_COLUMNS):
        assert col in df.columns, col
    assert json.loads(df["params"][0]) == r.params
    with sqlite3.connect(tmp_path / "s.sqlite") as conn:
        assert conn.execute("PRAGMA journal_mode").fetchone()[0] == "wal"


def test_a_run_that_raises_is_recorded_with_its_error(tmp_path: Path) -> None:
    for p in DATA.glob("free-*.toml"):
        shutil.copy(p, tmp_path / p.name)
    spec = parse_spec(spec_dict(grid={"controller.gain": [1.0, 2.0]}), base_dir=tmp_path)
    (tmp_path / "free-approach.toml").unlink()  # after validation: the workers cannot read it
    df = sweep.run(spec, tmp_path / "r.sqlite", workers=2, progress=False)
    assert len(df) == 4
    bad = df[df["problem"] == "free-approach"]
    assert (bad["status"] == "error").all()
    assert bad["error"].str.contains("cannot read the file").all()
    assert bad["converged"].isna().all() and bad["final_error_px"].isna().all()
    good = df[df["problem"] == "free-rotz"]
    assert good["status"].isin(["converged", "timeout"]).all() and good["error"].isna().all()
    # A rerun skips them; --retry-failed runs them again (and replaces, not duplicates, the rows).
    again = sweep.run(spec, tmp_path / "r.sqlite", progress=False)
    assert again.attrs["sweep"]["ran"] == 0 and len(again) == 4
    retried = sweep.run(spec, tmp_path / "r.sqlite", progress=False, retry_failed=True)
    assert retried.attrs["sweep"]["ran"] == 2 and len(read_results(tmp_path / "r.sqlite")) == 4


def crashing_run(task: dict) -> dict:
    """Test run function: 'always' kills its worker every time, 'once' only on its first attempt."""
    if task["mode"] == "always":
        os._exit(3)
    if task["mode"] == "once":
        marker = Path(task["marker"])
        if not marker.exists():
            marker.write_text("crashed")
            os._exit(4)
    return {"key": task["key"], "status": "converged", "metrics": None, "error": None, "worker": str(os.getpid()),
            "wall_time_s": 0.0}


def test_local_pool_retries_a_dead_worker_once_then_records_failed(tmp_path: Path) -> None:
    tasks = [{"key": "a", "mode": "ok"}, {"key": "b", "mode": "once", "marker": str(tmp_path / "m")},
             {"key": "c", "mode": "always"}, {"key": "d", "mode": "ok"}]
    results: list[dict] = []
    LocalExecutor(workers=2, run_function=crashing_run).run(tasks, results.append)
    by_key = {r["key"]: r for r in results}
    assert len(results) == 4 and set(by_key) == {"a", "b", "c", "d"}
    assert by_key["a"]["attempts"] == 1 and by_key["a"]["status"] == "converged"
    assert by_key["b"]["attempts"] == 2 and by_key["b"]["status"] == "converged"
    assert by_key["c"]["status"] == "failed" and by_key["c"]["attempts"] == 2
    assert "exit code 3" in by_key["c"]["error"]


# --- resume after SIGKILL -----------------------------------------------------------------------
@pytest.fixture(scope="module")
def reference_db(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The small sweep, uninterrupted."""
    db = tmp_path_factory.mktemp("ref") / "ref.sqlite"
    sweep.run(SMALL, db, workers=2, progress=False)
    return db


@pytest.fixture()
def reference(reference_db: Path) -> pd.DataFrame:
    return read_results(reference_db)


def _rows(db: Path) -> int:
    try:
        with sqlite3.connect(db, timeout=1.0) as conn:
            return int(conn.execute("SELECT COUNT(*) FROM runs").fetchone()[0])
    except sqlite3.OperationalError:  # not created yet
        return 0


@pytest.mark.slow
def test_sigkill_midway_then_rerun_loses_nothing(tmp_path: Path, reference: pd.DataFrame) -> None:
    db = tmp_path / "r.sqlite"
    cmd = [sys.executable, "-m", "vservo.cli", "sweep", "run", str(SMALL), "--out", str(db), "--workers", "1",
           "--no-progress"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 60
    while _rows(db) < 3 and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.01)
    assert proc.poll() is None, f"sweep ended before it could be killed: {proc.stderr.read().decode()}"
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=10)
    committed = _rows(db)
    assert 3 <= committed < len(reference), committed
    before = read_results(db)
    df = sweep.run(SMALL, db, workers=2, progress=False)
    assert df.attrs["sweep"]["skipped"] == committed and df.attrs["sweep"]["ran"] == len(reference) - committed
    with sqlite3.connect(db) as conn:
        keys = [r[0] for r in conn.execute("SELECT run_key FROM runs")]
    assert len(keys) == len(set(keys)) == len(reference)
    assert set(keys) == set(reference["run_key"])
    compare_frames(reference, read_results(db))
    # The rows committed before the kill were kept as they were.
    kept = read_results(db).set_index("run_key").loc[before["run_key"]]
    assert (kept["finished_at"].to_numpy() == before["finished_at"].to_numpy()).all()


# --- summary, export, CLI -----------------------------------------------------------------------
def test_summary_and_export(tmp_path: Path, reference_db: Path, reference: pd.DataFrame) -> None:
    db = reference_db
    out = tmp_path / "summary"
    assert vservo_main(["sweep", "summary", str(db), "--out", str(out)]) == 0
    page = (out / "index.html").read_text()
    pngs = sorted(p.name for p in out.glob("*.png"))
    assert pngs == ["heatmap-controller_gain--sim_noise_px.png", "param-controller_gain.png",
                    "param-sim_noise_px.png", "problems-controller_gain.png", "problems-sim_noise_px.png"]
    for name in pngs:
        assert f"src='{name}'" in page and (out / name).stat().st_size > 1000
    table = pd.read_csv(out / "controllers.csv", index_col=0)
    assert list(table.index) == ["ibvs", "pbvs"] and (table["runs"] == 12).all()
    for ctrl, g in reference.groupby("controller"):
        assert table.loc[ctrl, "success_rate"] == pytest.approx(g["converged"].astype(bool).mean())
    for fmt in ("csv", "parquet"):
        f = tmp_path / f"r.{fmt}"
        assert vservo_main(["sweep", "export", str(db), "--format", fmt, "-o", str(f)]) == 0
        back = pd.read_csv(f) if fmt == "csv" else pd.read_parquet(f)
        assert len(back) == len(reference) and set(back["run_key"]) == set(reference["run_key"])
        assert {"controller.gain", "sim.noise_px", "max_retreat_m", "step_time_us_p99", "error"} <= set(back.columns)
        merged = back.set_index("run_key").loc[reference["run_key"]]
        np.testing.assert_allclose(merged["final_error_px"], reference["final_error_px"], rtol=1e-9)


def test_cli_dry_run_and_missing_results(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    assert vservo_main(["sweep", "run", str(SMALL), "--out", str(tmp_path / "x.sqlite"), "--dry-run"]) == 0
    assert "24 runs" in capsys.readouterr().out
    assert not (tmp_path / "x.sqlite").exists()
    assert vservo_main(["sweep", "summary", str(tmp_path / "none.sqlite")]) == 2
    assert "no such results file" in capsys.readouterr().err
    assert vservo_main(["sweep", "run", str(SMALL), "--out", str(tmp_path / "x.sqlite"), "--workers", "0"]) == 2
    assert "workers" in capsys.readouterr().err
