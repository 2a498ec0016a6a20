"""Issue 11: every bad input exits 2 naming the file/key/argument, no run can hang, strict JSON out."""

from __future__ import annotations

import copy
import json
import math
import sqlite3
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest

from vservo import load_problem, make_controller, simulate
from vservo.cli import main
from vservo.errors import ProblemError
from vservo.metrics import compute_metrics
from vservo.problem import MAX_STEPS, problem_from_dict
from vservo.safety import dumps, json_safe

ROOT = Path(__file__).resolve().parents[1]
ROTZ = ROOT / "problems/seed/rotz-90.toml"
FAST = str(ROOT / "problems/visp/trans-x-pure.toml")
FREE = tomllib.loads(ROTZ.read_text())
ARM = {
    "camera": {"width": 640, "height": 480, "fx": 800.0, "fy": 800.0},
    "robot": {"type": "example-robot-data", "name": "panda", "camera_frame": "panda_hand_tcp",
              "q0": [0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.8], "locked_joints": ["panda_finger_joint1",
                                                                           "panda_finger_joint2"]},
    "target": {"points": [[0.45, -0.05, 0.0], [0.55, -0.05, 0.0], [0.55, 0.05, 0.0], [0.45, 0.05, 0.0]]},
    "goal": {"q": [0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 1.0]},
}
PANDA = [f"panda_joint{i}" for i in range(1, 8)]


def _edit(base: dict, section: str, **values) -> dict:
    d = copy.deepcopy(base)
    d.setdefault(section, {}).update(values)
    return d


# --- 11.1 files ----------------------------------------------------------------------------------
def test_latin1_byte_is_reported_with_its_position(tmp_path: Path) -> None:
    path = tmp_path / "latin1.toml"
    path.write_bytes(ROTZ.read_bytes().replace(b"\n", "\n# caf\u00e9\n".encode("latin-1"), 1))
    with pytest.raises(ProblemError, match=r"not UTF-8: byte 0xe9 at line 2, column 6") as info:
        load_problem(path)
    assert info.value.file == str(path)
    assert main(["run", str(path)]) == 2


def test_utf8_with_a_byte_order_mark_loads(tmp_path: Path) -> None:
    path = tmp_path / "bom.toml"
    path.write_bytes(b"\xef\xbb\xbf" + ROTZ.read_bytes())
    assert load_problem(path).n_points == 4


# --- 11.2 values that passed and crashed later ---------------------------------------------------
FREE_CASES = {
    "negative seed": (_edit(FREE, "sim", seed=-1), "sim.seed"),
    "margin of half the image": (_edit(FREE, "limits", image_margin_px=240.0), "limits.image_margin_px"),
    "principal point far outside": (_edit(FREE, "camera", cx=1e308), "camera.cx"),
    "principal point outside the image": (_edit(FREE, "camera", cy=481.0), "camera.cy"),
    "absurd focal error": (_edit(FREE, "sim", focal_error=1e300), "sim.focal_error"),
    "principal error beyond the image": (_edit(FREE, "sim", principal_error_px=[0.0, 1e6]), "sim.principal_error_px"),
    "points at 1e200": (_edit(FREE, "target", points=[[1e200, 0.0, 0.0], [-1e200, 0.0, 0.0], [0.0, 1e200, 0.0]]),
                        "target.points"),
    "tiny dt": (_edit(FREE, "sim", dt=1e-12), "sim.dt"),
    "huge t_max": (_edit(FREE, "sim", t_max=1e9), "sim.t_max"),
    "steps beyond the cap": (_edit(FREE, "sim", t_max=(MAX_STEPS + 10) * 0.01), "sim.t_max"),
    "too many substeps": (_edit(_edit(FREE, "sim", t_max=1000.0), "plant", substeps=1000), "plant.substeps"),
    "nan noise": (_edit(FREE, "sim", noise_px=math.nan), "sim.noise_px"),
    "inf noise": (_edit(FREE, "sim", noise_px=math.inf), "sim.noise_px"),
}
ARM_CASES = {
    "joint margin beyond a half-range": (_edit(ARM, "limits", joint_margin_rad=3.0), "limits.joint_margin_rad"),
    "infinite joint margin": (_edit(ARM, "limits", joint_margin_rad=math.inf), "limits.joint_margin_rad"),
    "v_max on an arm": (_edit(ARM, "limits", v_max=0.5), "limits.v_max"),
    "w_max on an arm": (_edit(ARM, "limits", w_max=0.5), "limits.w_max"),
    "every joint locked": (_edit(_edit(ARM, "robot", locked_joints=PANDA + ["panda_finger_joint1",
                                                                          "panda_finger_joint2"], q0=[]),
                                 "goal", q=[]), "robot.locked_joints"),
    "duplicate locked joint": (_edit(ARM, "robot", locked_joints=["panda_finger_joint1", "panda_finger_joint1"]),
                               "robot.locked_joints"),
    "nan in velocity_max": (_edit(ARM, "robot", velocity_max=[math.nan] * 7), "robot.velocity_max"),
}


def test_arm_base_is_valid() -> None:
    p = problem_from_dict(copy.deepcopy(ARM))
    assert p.robot.nv == 7


@pytest.mark.parametrize("case", sorted(FREE_CASES) + sorted(ARM_CASES))
def test_value_out_of_range_is_refused_at_load_time(tmp_path: Path, case: str) -> None:
    data, key = FREE_CASES.get(case) or ARM_CASES[case]
    with pytest.raises(ProblemError) as info:
        problem_from_dict(data, tmp_path / "p.toml")
    assert info.value.key == key, str(info.value)
    assert "expected" in info.value.detail or "only for" in info.value.detail or "locks" in info.value.detail


def test_cap_message_names_dt_and_t_max() -> None:
    with pytest.raises(ProblemError) as info:
        problem_from_dict(_edit(FREE, "sim", t_max=1e9))
    assert "sim.dt" in str(info.value) and "sim.t_max" in str(info.value)


def test_problem_from_python_with_numpy_floats_still_loads() -> None:
    d = _edit(FREE, "sim", dt=np.float64(0.02))
    assert problem_from_dict(d).sim.dt == 0.02


# --- 11.4 strict JSON out --------------------------------------------------------------------------
def test_json_safe_turns_every_non_finite_value_into_null() -> None:
    obj = {"a": math.nan, "b": [1.0, math.inf, -math.inf], "c": np.float64("nan"), "d": np.array([1.0, np.nan]),
           "e": (np.int64(3), True, None, "x"), 4: {"f": np.float32(2.5)}}
    out = json_safe(obj)
    assert out == {"a": None, "b": [1.0, None, None], "c": None, "d": [1.0, None], "e": [3, True, None, "x"],
                   "4": {"f": 2.5}}
    json.loads(dumps(obj), parse_constant=lambda c: pytest.fail(c))


def test_final_error_is_null_with_a_reason_when_nothing_is_measurable() -> None:
    p = load_problem(FAST)
    traj = simulate(p, make_controller("ibvs"))
    traj.pixels[-1] = np.nan  # every feature lost in the last frame
    m = compute_metrics(traj)
    assert m.final_error_px is None and "no feature" in m.final_error_reason
    d = m.to_dict()
    assert d["final_error_px"] is None
    json.loads(json.dumps(d, allow_nan=False))


def test_run_json_is_strict_json(capsys) -> None:
    assert main(["run", FAST, "--json"]) == 0
    out = json.loads(capsys.readouterr().out, parse_constant=lambda c: pytest.fail(c))
    assert out["final_error_px"] is not None and out["final_error_reason"] is None


@pytest.mark.parametrize("param", ["gain=nan", "gain=inf", "gain=-inf", "smooth_start=nan"])
def test_non_finite_parameters_exit_2(param: str, capsys) -> None:
    assert main(["run", FAST, "-p", param]) == 2
    assert "expected float (finite" in capsys.readouterr().err


@pytest.mark.parametrize(("controller", "param"), [("partitioned", "gain_z"), ("qp", "visibility_activation_px"),
                                                   ("mpc", "tol")])
def test_non_finite_parameters_of_each_controller_are_refused(controller: str, param: str) -> None:
    from vservo.errors import ParameterError

    for bad in (math.nan, math.inf):
        with pytest.raises(ParameterError, match=param):
            make_controller(controller, **{param: bad})


def test_sweep_grid_with_a_nan_gain_is_refused() -> None:
    from vservo.sweep.spec import SpecError, parse_spec

    spec = {"sweep": {"name": "t", "problems": ["free-*.toml"], "controllers": ["ibvs"]},
            "grid": {"controller.gain": [math.nan]}}
    with pytest.raises(SpecError, match="finite"):
        parse_spec(spec, "bad.toml", base_dir=ROOT / "tests/data/sweep")


# --- 11.5 / 11.6 command line edges ----------------------------------------------------------------
@pytest.mark.parametrize(("args", "needle"), [
    (["run", FAST, "--save", "/nonexistent/dir/t.npz"], "--save: no such directory"),
    (["run", FAST, "--plot", "/nonexistent/dir/t.png"], "--plot: no such directory"),
    (["bench", "--steps", "0"], "--steps: expected an integer >= 1"),
    (["bench", "--repeat", "-1"], "--repeat: expected an integer >= 1"),
    (["bench", "--controllers", "nope"], "--controllers: unknown row(s) nope"),
    (["compare", "--suite", "nope"], "vservo: error: --suite: unknown suite 'nope'"),
    (["run", FAST, "-p", "gain"], "--param: expected key=value"),
])
def test_cli_edges_exit_2_with_one_clear_line(args: list[str], needle: str, capsys) -> None:
    assert main(args) == 2
    err = capsys.readouterr().err
    assert needle in err and "Traceback" not in err and len(err.strip().splitlines()) == 1


def test_run_into_a_path_under_a_file_or_a_directory(tmp_path: Path, capsys) -> None:
    (tmp_path / "f").write_text("")
    assert main(["run", FAST, "--save", str(tmp_path / "f" / "t.npz")]) == 2
    assert main(["run", FAST, "--plot", str(tmp_path)]) == 2
    assert "is a directory" in capsys.readouterr().err
    assert not (tmp_path / "nonexistent").exists()


def test_corrupt_results_file_exits_2(tmp_path: Path, capsys) -> None:
    bad = tmp_path / "results.sqlite"
    bad.write_bytes(b"this is not a database" * 50)
    assert main(["sweep", "summary", str(bad), "--out", str(tmp_path / "s")]) == 2
    assert str(bad) in capsys.readouterr().err
    with pytest.raises(sqlite3.DatabaseError):
        sqlite3.connect(bad).execute("select 1 from sqlite_master").fetchall()


def test_problems_into_a_closed_pipe_exits_quietly() -> None:
    proc = subprocess.run(f"'{sys.executable}' -m vservo.cli problems '{ROOT / 'problems'}' | head -1", shell=True,
                          capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert proc.stdout.count("\n") == 1
    assert "Traceback" not in proc.stderr and "BrokenPipe" not in proc.stderr, proc.stderr
