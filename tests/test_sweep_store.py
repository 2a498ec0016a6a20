"""The shared run machinery: code-aware run keys, retries of harness failures, claims (leases) for
concurrent sweeps, output paths, and the plant/perception metric columns."""

from __future__ import annotations

import csv
import io
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

import vservo.sweep as sweep
from vservo.cli import main as vservo_main
from vservo.metrics import Metrics
from vservo.report import csv_columns
from vservo.report.compare import frame_records
from vservo.report.tables import runs_table, summary_tables
from vservo.sweep import spec as spec_mod
from vservo.sweep.spec import expand, parse_spec
from vservo.sweep.store import ResultsStore, metrics_row, read_results

DATA = Path(__file__).parent / "data" / "sweep"


def _spec(**grid) -> sweep.SweepSpec:
    return parse_spec({"sweep": {"name": "t", "problems": ["free-rotz.toml"], "controllers": ["ibvs"]},
                       "grid": grid or {"controller.gain": [1.0, 2.0]}}, base_dir=DATA)


def test_run_keys_name_the_code_so_a_resumed_sweep_never_reuses_older_results(tmp_path, monkeypatch) -> None:
    db = tmp_path / "r.sqlite"
    first = sweep.run(_spec(), db, workers=1, progress=False)
    assert first.attrs["sweep"]["ran"] == 2 and set(first["code"]) == {spec_mod.code_fingerprint()}
    assert sweep.run(_spec(), db, workers=1, progress=False).attrs["sweep"]["ran"] == 0
    # Another version of the code: every run is new, and the old rows are not returned as its results.
    monkeypatch.setattr(spec_mod, "code_fingerprint", lambda: "other-code")
    keys = {r.key for r in expand(_spec())}
    assert not keys & set(first["run_key"])
    again = sweep.run(_spec(), db, workers=1, progress=False)
    assert again.attrs["sweep"]["ran"] == 2 and set(again["run_key"]) == keys
    assert len(read_results(db)) == 4


def dying_run(task: dict) -> dict:
    """Test run function: the worker dies (every attempt) unless the marker file exists."""
    if not Path(task["marker"]).exists():
        os._exit(5)
    from vservo.sweep.executors import execute_run

    return execute_run(task)


def test_a_plain_rerun_retries_runs_the_harness_failed_but_keeps_runs_that_raised(tmp_path) -> None:
    db, marker = tmp_path / "r.sqlite", tmp_path / "ok"
    spec = _spec()
    df = sweep.run(spec, db, workers=1, progress=False, run_function=dying_run, task_extra={"marker": str(marker)},
                   start_method="fork")
    assert (df["status"] == "failed").all() and (df["attempts"] == 2).all()
    assert df["error"].str.contains("exit code 5").all()
    marker.write_text("")
    again = sweep.run(spec, db, workers=1, progress=False, run_function=dying_run,
                      task_extra={"marker": str(marker)}, start_method="fork")
    assert again.attrs["sweep"]["ran"] == 2 and again["status"].isin(["converged", "timeout"]).all()
    assert len(read_results(db)) == 2  # replaced, not duplicated


def test_claims_let_one_process_take_a_run_and_expire_or_die_with_their_owner(tmp_path) -> None:
    db = tmp_path / "r.sqlite"
    with ResultsStore(db) as a, ResultsStore(db) as b:
        assert a.claim("k1") and a.claim("k1")  # its own claim
        assert not b.claim("k1")
        assert b.claimed_elsewhere(["k1", "k2"]) == {"k1": a.owner}
        assert a.claim("k2", lease_s=-1.0)  # already expired: another process may take it
        assert b.claim("k2")
        a.release_claims()
        assert b.claim("k1")
        assert not a.claim("k1")
    # A claim whose owner process is gone (SIGKILL) is stale at once, whatever its lease.
    proc = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    with ResultsStore(db) as c:
        host = c.owner.split(":")[0]
        c.conn.execute("INSERT OR REPLACE INTO claims VALUES ('k3', ?, ?)",
                       (f"{host}:{proc.stdout.strip()}:dead", time.time() + 1e6))
        assert c.claim("k3")


def test_a_second_sweep_process_skips_the_runs_another_one_holds(tmp_path) -> None:
    db = tmp_path / "r.sqlite"
    spec = _spec()
    runs = expand(spec)
    with ResultsStore(db) as other:  # another live process (this one, as another owner) holds the first run
        assert other.claim(runs[0].key)
        df = sweep.run(spec, db, workers=1, progress=False)
        assert df.attrs["sweep"]["claimed_elsewhere"] == 1 and df.attrs["sweep"]["ran"] == 1
        assert list(df["run_key"]) == [runs[1].key]
        with ResultsStore(db) as mine:
            assert not mine.claimed_elsewhere([runs[1].key])  # the finished run's claim was released
    # Once that process is gone (its claims released or expired), a rerun does the rest.
    with ResultsStore(db) as other:
        other.conn.execute("DELETE FROM claims")
    assert sweep.run(spec, db, workers=1, progress=False).attrs["sweep"]["ran"] == 1


@pytest.mark.parametrize("argv, fragment", [
    (["sweep", "run", str(DATA / "small.toml"), "--out", "{tmp}"], "is a folder; expected a file name"),
    (["sweep", "summary", "{db}", "--out", "{file}/sub"], "is a file, not a folder"),
    (["sweep", "export", "{db}", "-f", "csv", "-o", "{file}/x.csv"], "is a file, not a folder"),
    (["sweep", "export", "{db}", "-f", "parquet", "-o", "{tmp}/missing/dir/x.parquet"], "does not exist"),
    (["compare", str(DATA / "free-rotz.toml"), "-c", "ibvs", "--out", "{file}/report"], "is a file, not a folder"),
    (["compare", str(DATA / "free-rotz.toml"), "-c", "ibvs", "--out", "{file}"], "is a file; expected a folder"),
])
def test_bad_output_paths_exit_2_with_one_clear_line(argv, fragment, tmp_path, capsys) -> None:
    db = tmp_path / "r.sqlite"
    with ResultsStore(db):
        pass
    (tmp_path / "afile").write_text("x")
    fill = {"tmp": str(tmp_path), "db": str(db), "file": str(tmp_path / "afile")}
    assert vservo_main([a.format(**fill) for a in argv]) == 2
    err = capsys.readouterr().err.strip()
    assert fragment in err and len(err.splitlines()) == 1 and "Traceback" not in err
    assert not (tmp_path / "missing").exists()  # export never creates a missing folder


# --- plant and perception metrics in the tables (own fixtures: the columns work before the plant's) ----
PLANT = {"peak_velocity_ratio": 1.7, "peak_acceleration_ratio": 0.4, "peak_speed_m_s": 0.25,
         "peak_angular_speed_rad_s": 0.9, "saturated_fraction": 0.125,
         "detection_error_px": {"median": 0.2, "p99": 0.8, "max": 1.1}, "frames_missing": 3}


def _metrics(**extra) -> dict:
    m = {k: None for k in Metrics.keys()}
    m.update(problem="p", controller="ibvs", params={}, status="converged", converged=False, time_to_converge_s=1.5,
             final_error_px=0.3, max_retreat_m=0.2, min_image_margin_px=20.0, visibility_violation_px=0.0,
             joint_limit_violation_rad=0.0, retreat_violation_m=0.1, camera_path_m=0.5, image_path_px=100.0,
             steps=150, step_time_us={"median": 30.0, "p99": 60.0, "max": 90.0}, min_perceptibility=1e-5)
    m.update(extra)
    return m


def test_plant_metrics_reach_the_store_the_tables_and_the_csv(tmp_path) -> None:
    from vservo.report import csv_text

    spec = _spec(**{"controller.gain": [1.0]})
    run = expand(spec)[0]
    with ResultsStore(tmp_path / "r.sqlite") as store:
        for key, extra in (("with", PLANT), ("without", {})):
            row = sweep.result_row(run, {"status": "converged", "metrics": _metrics(**extra), "t_max": 5.0}, "t", "x")
            store.add({**row, "run_key": key})
        df = store.dataframe(keys=["with", "without"])
    assert metrics_row(_metrics(**PLANT))["detection_error_px_p99"] == 0.8
    assert df["frames_missing"].tolist()[0] == 3 and df["peak_speed_m_s"].isna().tolist() == [False, True]
    records = frame_records(df)
    table = runs_table(records)
    row = dict(zip(table.columns, table.rows[0], strict=True))
    assert (row["peak velocity / limit"], row["saturated steps (%)"], row["detection error p99 (px)"],
            row["frames missing"]) == ("1.70", "12.5", "0.80", "3")
    assert dict(zip(table.columns, table.rows[1], strict=True))["peak speed (m/s)"] == "—"
    summary = summary_tables(df, ["ibvs"])[0]
    srow = dict(zip(summary.columns, summary.rows[0], strict=True))
    assert srow["peak velocity / limit, max"] == "1.70" and srow["frames missing, total"] == "3"
    assert srow["success"] == "0/2"  # converged with a retreat violation: not a success
    rows = list(csv.DictReader(io.StringIO(csv_text(records))))
    cols = list(rows[0])
    assert cols == csv_columns() and cols.index("success") == cols.index("converged") - 1
    first = rows[0]
    assert (first["converged"], first["success"], first["detection_error_px_p99"]) == ("true", "false", "0.8")


def test_a_lease_keeper_renews_its_owners_claims(tmp_path) -> None:
    from vservo.sweep.store import LeaseKeeper

    db = tmp_path / "r.sqlite"
    with ResultsStore(db) as a, ResultsStore(db) as b:
        assert a.claim("k", lease_s=0.3)
        with LeaseKeeper(db, a.owner, lease_s=60.0, interval_s=0.05):
            deadline = time.monotonic() + 10
            while time.monotonic() < deadline:
                (expires,) = a.conn.execute("SELECT expires FROM claims WHERE run_key = 'k'").fetchone()
                if expires > time.time() + 30:
                    break
                time.sleep(0.05)
        time.sleep(0.5)  # past the first lease: only the renewal keeps the run
        assert not b.claim("k")


@pytest.mark.slow
def test_two_sweep_processes_on_one_file_share_the_runs(tmp_path) -> None:
    db = tmp_path / "r.sqlite"
    with ResultsStore(db):  # created first, so both processes open the same schema
        pass
    cmd = [sys.executable, "-m", "vservo.cli", "sweep", "run", str(DATA / "small.toml"), "--out", str(db),
           "--workers", "1", "--no-progress"]
    procs = [subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for _ in range(2)]
    outs = [p.communicate(timeout=600) for p in procs]
    assert all(p.returncode == 0 for p in procs), outs
    ran = [int(o.split(" ran ")[1].split()[0]) for o, _ in outs]
    df = read_results(db)
    assert len(df) == df["run_key"].nunique() == 24
    assert sum(ran) == 24  # every run done once, by one of them (without claims: 24 each)
