"""`vservo compare`: the report on a small suite, its cache, failed runs, bad input."""

from __future__ import annotations

import csv
import json
import os
import re
import shutil
import sqlite3
from pathlib import Path

import pytest

from vservo.cli import main
from vservo.controllers import _REGISTRY, register
from vservo.controllers.ibvs import IBVS
from vservo.report import compare, csv_columns
from vservo.report.tables import ALL_STATUSES, shifted_geometric_mean

ROOT = Path(__file__).resolve().parents[1]
# rotation 45 deg (ibvs converges, some retreat), panda 150 deg turn (ibvs ends in joint_limit), ur5 near a limit
SMALL = [ROOT / "problems/gans/gans-rotz-045.toml", ROOT / "problems/arms/panda-rotz.toml",
         ROOT / "problems/arms-extra/ur5-joint-limit.toml"]
CONTROLLERS = ["ibvs", "partitioned"]
ARGS = {"controllers": CONTROLLERS, "params": {"ibvs": {"gain": 2.0}}, "overrides": {"sim.t_max": 3.0},
        "progress": False, "jobs": 2}
_CACHE: dict[str, dict] = {}


def build_small_report(base: Path) -> dict:
    """The small report, built once per session (test_browser uses it too)."""
    if "small" not in _CACHE:
        out = base / "small-report"
        result = compare(SMALL, out=out, **ARGS)
        _CACHE["small"] = {"out": out, "result": result}
    return _CACHE["small"]


@pytest.fixture(scope="session")
def small_report(tmp_path_factory) -> dict:
    return build_small_report(tmp_path_factory.getbasetemp())


def _html_tables(html: str) -> dict[str, list[list[str]]]:
    """Title -> rows of cell texts, from the report's <table data-title=...> elements."""
    out = {}
    for m in re.finditer(r'<table[^>]*data-title="([^"]+)"[^>]*>(.*?)</table>', html, re.S):
        body = m.group(2).split("<tbody>", 1)[1]
        rows = [re.findall(r"<td>(.*?)</td>", r, re.S) for r in re.findall(r"<tr[^>]*>(.*?)</tr>", body, re.S)]
        out[m.group(1)] = rows
    return out


def _md_tables(md: str) -> dict[str, list[list[str]]]:
    out, title, rows = {}, None, []
    for line in md.splitlines() + [""]:
        if line.startswith("### "):
            title, rows = line[4:], []
        elif title and line.startswith("|") and not line.startswith("|---"):
            rows.append([c.strip() for c in line.strip("|").split(" | ")])
        elif title and rows and not line.startswith("|"):
            out[title] = rows[1:]  # without the header
            title = None
    return out


@pytest.mark.slow
def test_small_report_files_tables_and_figures(small_report):
    out, result = small_report["out"], small_report["result"]
    assert len(result.records) == len(SMALL) * len(CONTROLLERS) == len(result.ran)
    html = (out / "index.html").read_text()
    md = (out / "README.md").read_text()
    # Every figure file exists and is referenced by both reports; every reference points to a file.
    pngs = sorted(p.relative_to(out).as_posix() for p in (out / "figures").rglob("*.png"))
    refs = sorted(set(re.findall(r'<img src="([^"]+)"', html)))
    assert pngs == refs
    assert sorted(set(re.findall(r"!\[[^\]]*\]\(([^)]+)\)", md))) == pngs
    # 4 figures per free-camera problem, 5 (with joints) per arm problem.
    assert len(pngs) == 4 + 5 + 5
    assert all((out / p).stat().st_size > 5000 for p in pngs)
    for kind in ("image", "error", "camera", "velocity", "joints"):
        assert f"figures/panda-rotz/{kind}.png" in pngs

    cells = {(r["problem"], r["controller"]) for r in result.records}
    assert len(cells) == 6
    tables = _html_tables(html)
    runs = tables["Runs: one row per problem and controller"]
    assert {(r[0], r[1]) for r in runs} == cells and len(runs) == 6
    for name in ("gans-rotz-045", "panda-rotz", "ur5-joint-limit"):
        assert sorted(r[1] for r in tables[f"Runs of {name}"]) == sorted(CONTROLLERS)
    assert [r[0] for r in tables["Summary per controller"]] == CONTROLLERS
    assert [r[0] for r in tables["Run status counts per controller"]] == CONTROLLERS
    md_tables = _md_tables(md)
    assert {(r[0], r[1]) for r in md_tables["Runs: one row per problem and controller"]} == cells
    assert [r[0] for r in md_tables["Summary per controller"]] == CONTROLLERS
    for section in ("## Known limitations", "## How to read this report", "## Metadata"):
        assert section in md
    for key in ("vservo", "date (UTC)", "CPU", "Python", "packages"):
        assert f"<td>{key}</td>" in html

    # The run that does not succeed (ibvs on panda-rotz) is shown with its status.
    by_cell = {(r["problem"], r["controller"]): r for r in result.records}
    failed = by_cell[("panda-rotz", "ibvs")]
    # Saturated to the panda's velocity and acceleration limits the classic law no longer drives the wrist
    # into its limit; it stalls short of the goal until t_max (not a "failed run" of that table).
    assert failed["status"] == "timeout"
    row = next(r for r in runs if r[0] == "panda-rotz" and r[1] == "ibvs")
    assert row[2] == "timeout" and row[3] == "no"
    assert re.search(r'<tr class="fail"><td>panda-rotz</td><td>ibvs</td><td>timeout</td>', html)
    assert not any(r[:2] == ["panda-rotz", "ibvs"] for r in tables.get("Failed runs and their messages", []))
    # Status counts add up to the runs of each controller.
    for r in tables["Run status counts per controller"]:
        assert sum(int(x) for x in r[1:]) == len(SMALL)


@pytest.mark.slow
def test_results_csv_has_a_row_per_run_with_the_metrics_columns(small_report):
    out, result = small_report["out"], small_report["result"]
    with open(out / "results.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert list(rows[0].keys()) == csv_columns()
    assert {"step_time_us_median", "step_time_us_p99", "step_time_us_max", "min_perceptibility"} <= set(rows[0])
    assert [(r["problem"], r["controller"]) for r in rows] == [(r["problem"], r["controller"])
                                                                for r in result.records]
    ibvs = next(r for r in rows if r["controller"] == "ibvs")
    assert json.loads(ibvs["params"])["gain"] == 2.0
    for r in rows:
        assert r["status"] in ALL_STATUSES
        assert float(r["step_time_us_p99"]) >= float(r["step_time_us_median"]) > 0
        # Each column holds what it is named for: converged = the status, success = converged within the bounds.
        assert r["converged"] == str(r["status"] == "converged").lower()
        rec = next(x for x in result.records if x["key"] == r["key"])
        assert r["success"] == str(bool(rec["converged"])).lower()
        assert r["success"] == "false" or r["converged"] == "true"
        # The single-process timing pass: a median within the range of its passes' medians.
        assert float(r["bench_step_us_min"]) <= float(r["bench_step_us_median"]) <= float(r["bench_step_us_max"])


@pytest.mark.slow
def test_second_compare_runs_nothing_and_rerun_runs_all(small_report, tmp_path, capsys):
    out = tmp_path / "cached"
    shutil.copytree(small_report["out"], out)
    args = ["compare", *map(str, SMALL), "--controllers", ",".join(CONTROLLERS), "--param", "ibvs.gain=2.0",
            "--t-max", "3", "--out", str(out), "--no-progress"]
    runs_before = {p.name: p.stat().st_mtime_ns for p in (out / "runs").iterdir()}
    timings_before = _timings(out)
    assert main(args) == 0
    assert "6 runs (0 run now, 6 reused)" in capsys.readouterr().err
    assert {p.name: p.stat().st_mtime_ns for p in (out / "runs").iterdir()} == runs_before
    assert _timings(out) == timings_before  # the step-time pass is reused too
    # A changed parameter is a new cell: only those runs.
    assert main([*args, "--param", "partitioned.gain=0.5"]) == 0
    assert "6 runs (3 run now, 3 reused)" in capsys.readouterr().err
    assert main([*args, "--rerun"]) == 0
    assert "6 runs (6 run now, 0 reused)" in capsys.readouterr().err


def test_compare_removes_the_run_files_of_older_code(small_report, tmp_path, capsys):
    """Runs of older code are never reused (their key carries the code): their trajectory and replay
    files go, and so do files of no stored run; the current runs' files stay untouched."""
    out = tmp_path / "stale"
    shutil.copytree(small_report["out"], out)
    with sqlite3.connect(out / "results.sqlite") as conn:
        cols = [r[1] for r in conn.execute("PRAGMA table_info(runs)")]
        row = list(conn.execute("SELECT * FROM runs LIMIT 1").fetchone())
        row[cols.index("run_key")], row[cols.index("code")] = "0ld0ld0ld0ld0ld0ld0ld0ld", "000000000000"
        conn.execute(f"INSERT INTO runs VALUES ({', '.join('?' * len(row))})", row)
    for name in ("0ld0ld0ld0ld0ld0ld0ld0ld.npz", "0ld0ld0ld0ld0ld0ld0ld0ld.html", "nobody.npz"):
        (out / "runs" / name).write_bytes(b"x")
    current = {p.name: p.stat().st_mtime_ns for p in (out / "runs").iterdir() if p.stem[:3] not in ("0ld", "nob")}
    args = ["compare", *map(str, SMALL), "--controllers", ",".join(CONTROLLERS), "--param", "ibvs.gain=2.0",
            "--t-max", "3", "--out", str(out), "--no-progress"]
    assert main(args) == 0
    err = capsys.readouterr().err
    assert "6 runs (0 run now, 6 reused)" in err and "removed 3 file(s)" in err
    assert {p.name: p.stat().st_mtime_ns for p in (out / "runs").iterdir()} == current


def _timings(out: Path) -> dict:
    with sqlite3.connect(out / "results.sqlite") as conn:
        return {r[0]: r[1:] for r in conn.execute("SELECT run_key, median_us, measured_at FROM step_timings")}


class _Exploding(IBVS):
    """A controller whose setup raises: the run must be recorded as an error, not lost."""

    name = "test-exploding"
    summary = "raises in setup (test only)"

    def setup(self) -> None:
        raise RuntimeError("boom in setup")


def test_a_run_that_raises_is_recorded_as_error(tmp_path):
    register(_Exploding)
    try:
        res = compare(SMALL[:1], controllers=["ibvs", "test-exploding"], out=tmp_path, jobs=1, progress=False,
                      overrides={"sim.t_max": 0.5})
    finally:
        _REGISTRY.pop("test-exploding", None)
    rec = next(r for r in res.records if r["controller"] == "test-exploding")
    assert rec["status"] == "error" and "boom in setup" in rec["message"]
    html = (tmp_path / "index.html").read_text()
    assert re.search(r'<tr class="fail"><td>gans-rotz-045</td><td>test-exploding</td><td>error</td>', html)
    assert "RuntimeError: boom in setup" in html
    # The figures still exist for the problem (with the run that worked).
    assert (tmp_path / "figures/gans-rotz-045/image.png").is_file()
    with open(tmp_path / "results.csv", newline="") as f:
        rows = {r["controller"]: r for r in csv.DictReader(f)}
    assert rows["test-exploding"]["status"] == "error" and rows["test-exploding"]["final_error_px"] == ""


def test_a_parameter_that_makes_a_controller_fail_shows_its_status(tmp_path):
    # gain * dt = 3: the discrete loop overshoots and blows up.
    res = compare(SMALL[:1], controllers=["ibvs"], params={"ibvs": {"gain": 300.0}}, out=tmp_path, jobs=1,
                  progress=False, overrides={"sim.t_max": 2.0})
    (rec,) = res.records
    assert rec["status"] == "diverged" and not rec["converged"]
    md = (tmp_path / "README.md").read_text()
    assert "| gans-rotz-045 | ibvs | diverged | no |" in md
    assert "| gans-rotz-045 | ibvs | diverged | non-finite or exploding command |" in md
    counts = _md_tables(md)["Run status counts per controller"]
    header = next(line for line in md.splitlines() if line.startswith("| controller | converged"))
    cols = [c.strip() for c in header.strip("|").split(" | ")]
    assert dict(zip(cols, counts[0], strict=True)) == {**{c: "0" for c in cols}, "controller": "ibvs", "diverged": "1"}


@pytest.mark.parametrize("argv, fragment", [
    (["compare"], "expected --suite NAME or one or more problem files"),
    (["compare", "--suite", "nope"], "unknown suite 'nope'"),
    (["compare", "--suite", "seed", "problems/seed/rotz-90.toml"], "not both"),
    (["compare", "problems/seed/rotz-90.toml", "-c", "ibvs,nope"], "controller 'nope': unknown controller"),
    (["compare", "problems/seed/rotz-90.toml", "-c", "ibvs", "--param", "gain=2"], "controller.key=value"),
    (["compare", "problems/seed/rotz-90.toml", "-c", "ibvs", "--param", "pbvs.gain=2"], "not compared"),
    (["compare", "problems/seed/rotz-90.toml", "-c", "ibvs", "--param", "ibvs.nokey=2"], "nokey"),
    (["compare", "no/such/file.toml"], "no such file or folder"),
    (["compare", "problems/seed/rotz-90.toml", "--t-max", "-1"], "--t-max"),
])
def test_bad_input_exits_2_with_a_clear_message(argv, fragment, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(ROOT)
    assert main([*argv, "--out", str(tmp_path)]) == 2
    assert fragment in capsys.readouterr().err
    assert not (tmp_path / "runs").exists()


def test_shifted_geometric_mean():
    assert shifted_geometric_mean([1.0, 1.0], 1.0) == pytest.approx(1.0)
    assert shifted_geometric_mean([0.0, 3.0], 1.0) == pytest.approx(1.0)  # sqrt(1 * 4) - 1
    assert shifted_geometric_mean([2.0, 8.0], 0.0) == pytest.approx(4.0)


class _DiesUnlessMarked(IBVS):
    """A controller whose worker process dies in setup until the marker file exists (a transient crash)."""

    name = "test-dies"
    summary = "kills its worker (test only)"

    def setup(self) -> None:
        if not Path(os.environ["VSERVO_TEST_MARKER"]).exists():
            os._exit(9)
        super().setup()


def test_runs_lost_by_the_harness_are_retried_by_a_plain_rerun(tmp_path, monkeypatch, capsys):
    marker = tmp_path / "marker"
    monkeypatch.setenv("VSERVO_TEST_MARKER", str(marker))
    register(_DiesUnlessMarked)
    args = ["compare", str(SMALL[0]), "-c", "ibvs,test-dies", "--t-max", "0.5", "--out", str(tmp_path / "r"),
            "--no-progress", "-j", "1"]
    try:
        assert main(args) == 0
        err = capsys.readouterr().err
        assert "2 runs (2 run now, 0 reused)" in err and "1 run(s) lost by the harness" in err
        with open(tmp_path / "r/results.csv", newline="") as f:
            rows = {r["controller"]: r for r in csv.DictReader(f)}
        assert rows["test-dies"]["status"] == "failed" and "exit code 9" in rows["test-dies"]["message"]
        assert rows["ibvs"]["status"] != "failed"
        marker.write_text("")
        assert main(args) == 0  # no --rerun: the lost run is run again, the finished one is kept
        assert "2 runs (1 run now, 1 reused)" in capsys.readouterr().err
        with open(tmp_path / "r/results.csv", newline="") as f:
            rows = {r["controller"]: r for r in csv.DictReader(f)}
        assert rows["test-dies"]["status"] in ("converged", "timeout")
    finally:
        _REGISTRY.pop("test-dies", None)


def test_figure_drawing_resumes_folder_by_folder(small_report, tmp_path, capsys):
    from vservo.report.draw import STAMP, draw_all

    out = tmp_path / "copy"
    shutil.copytree(small_report["out"], out)
    folders = sorted(d for d in (out / "figures").iterdir())
    (folders[1] / STAMP).unlink()  # as if killed while drawing this folder: its figures cannot be trusted
    before = {p: p.stat().st_mtime_ns for p in (out / "figures").rglob("*.png")}
    args = ["compare", *map(str, SMALL), "--controllers", ",".join(CONTROLLERS), "--param", "ibvs.gain=2.0",
            "--t-max", "3", "--out", str(out), "--no-progress"]
    assert main(args) == 0
    assert "0 run now" in capsys.readouterr().err
    redrawn = {p for p, t in before.items() if p.stat().st_mtime_ns != t}
    assert redrawn == set(folders[1].glob("*.png")) and (folders[1] / STAMP).is_file()
    # A folder that cannot be drawn does not cost the others their stamp (each is stamped when done).
    rec = next(r for r in small_report["result"].records if r["problem"] == "gans-rotz-045")
    good = {"key": "good", "problem_path": str(SMALL[0]), "overrides": {"sim.t_max": 3.0},
            "runs": [(rec["controller"], "C0", rec["status"], rec["key"])], "out": str(out),
            "folder": str(tmp_path / "good")}
    bad = {**good, "key": "bad", "problem_path": str(tmp_path / "missing.toml"), "folder": str(tmp_path / "bad")}
    figures, errors = draw_all([bad, good], jobs=1)
    assert set(figures) == {"good"} and "missing.toml" in errors["bad"]
    assert (tmp_path / "good" / STAMP).is_file() and not (tmp_path / "bad" / STAMP).exists()


def test_a_suite_carries_its_problems_overrides(tmp_path, monkeypatch):
    import vservo.suites as suites
    from vservo.sweep.spec import expand, parse_spec

    target = SMALL[0].resolve()
    monkeypatch.setitem(suites.SUITES, "tiny", ("gans/gans-rotz-045.toml",))
    monkeypatch.setattr(suites, "suite_overrides", lambda name: {target: {"sim.t_max": 0.4}} if name == "tiny"
                        else {}, raising=False)
    monkeypatch.chdir(ROOT)
    assert main(["compare", "--suite", "tiny", "-c", "ibvs", "--out", str(tmp_path), "--no-progress", "-j", "1"]) == 0
    with open(tmp_path / "results.csv", newline="") as f:
        (row,) = list(csv.DictReader(f))
    assert int(row["steps"]) <= 41  # t_max 0.4 s at dt 0.01 s, not the file's own t_max
    # The same suite in a sweep spec: its runs carry the suite's overrides, under the varied keys.
    spec = parse_spec({"sweep": {"problems": ["tiny"], "controllers": ["ibvs"]}, "grid": {"sim.noise_px": [0.5]}})
    (run,) = expand(spec)
    assert run.overrides == {"sim.t_max": 0.4, "sim.noise_px": 0.5}


def test_step_time_pass_reports_the_machine_load(small_report):
    from vservo.report.timing import LOADED_CORES, LoadMeter, TimingPass

    with LoadMeter() as meter:
        sum(i * i for i in range(200_000))
    assert meter.others_cores >= 0.0 and meter.wall_s > 0
    busy = TimingPass(timed=1, others_cores=LOADED_CORES + 0.5)
    assert busy.loaded and "the machine was loaded" in busy.describe()
    assert "the machine was idle" in TimingPass(timed=1, others_cores=0.0).describe()
    md = (small_report["out"] / "README.md").read_text()
    assert "| step times | single-process pass after the runs, 3 passes" in md


def test_the_runs_table_headers_cover_its_columns():
    """The grouped HTML header of the runs table: one short header per column and groups that span them all
    (a column added to RUN_COLUMNS alone made every HTML report raise)."""
    from vservo.report.tables import RUN_COLUMNS, RUN_GROUPS, RUN_SHORT, run_row

    assert len(RUN_SHORT) == len(RUN_COLUMNS) == sum(n for _, n in RUN_GROUPS)
    rec = {"problem": "p", "controller": "mpc", "status": "converged", "lookahead_s": 1.0, "max_view_angle_deg": 12.0}
    row = run_row(rec)
    assert len(row) == len(RUN_COLUMNS)
    assert row[RUN_COLUMNS.index("look-ahead (s)")] == "1.00"
    assert row[RUN_COLUMNS.index("max view angle (deg)")] == "12.0"
