"""`vservo` command line: run (summary / --json / --save / --plot), problems, controllers, exit codes."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from vservo.cli import main, parse_param
from vservo.metrics import Metrics

ROOT = Path(__file__).resolve().parents[1]
FAST = str(ROOT / "problems/visp/trans-x-pure.toml")  # converges in ~100 steps


def test_run_json_has_exactly_the_metrics_keys(capsys) -> None:
    assert main(["run", FAST, "--controller", "ibvs", "--param", "gain=1.5", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert list(out) == Metrics.keys()
    assert set(out) == {"problem", "controller", "params", "status", "converged", "time_to_converge_s",
                        "final_error_px", "max_retreat_m", "min_image_margin_px", "visibility_violation_px",
                        "joint_limit_violation_rad", "retreat_violation_m", "camera_path_m", "image_path_px",
                        "steps", "step_time_us", "min_perceptibility", "peak_velocity_ratio",
                        "peak_acceleration_ratio", "peak_speed_m_s", "peak_angular_speed_rad_s", "saturated_fraction",
                        "detection_error_px", "frames_missing", "peak_jerk_ratio", "peak_cartesian_ratio",
                        "clipped_fraction", "max_clip_excess", "max_view_angle_deg", "lookahead_s",
                        "final_error_reason", "path_efficiency"}
    assert out["status"] == "converged" and out["params"]["gain"] == 1.5
    assert set(out["step_time_us"]) == {"median", "p99", "max"}


def test_run_exits_0_whatever_the_status(capsys) -> None:
    # the partitioned law is slow on a pure approach: this run times out, still a completed run
    assert main(["run", str(ROOT / "problems/visp/trans-z-pure.toml"), "-c", "partitioned", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["status"] == "timeout"


def test_run_summary_save_and_plot(tmp_path: Path, capsys) -> None:
    npz, png = tmp_path / "traj.npz", tmp_path / "run.png"
    assert main(["run", FAST, "--save", str(npz), "--plot", str(png)]) == 0
    out = capsys.readouterr().out
    assert "trans-x-pure / ibvs: converged" in out and "max retreat" in out
    saved = np.load(npz)
    assert saved["pixels"].shape[1:] == (4, 2) and str(saved["status"]) == "converged"
    assert json.loads(str(saved["metrics"]))["status"] == "converged"
    assert png.stat().st_size > 1000


@pytest.mark.parametrize("args, needle", [
    (["-c", "no-such-law"], "unknown controller"),
    (["-c", "ibvs", "--param", "gian=1"], "gian"),
    (["-c", "ibvs", "--param", "interaction=wrong"], "interaction"),
    (["-c", "ibvs", "--param", "gain=-1"], "gain"),
])
def test_bad_controller_or_parameter_exits_2(args: list[str], needle: str, capsys) -> None:
    assert main(["run", FAST, *args]) == 2
    assert needle in capsys.readouterr().err


def test_bad_problem_file_exits_2_naming_file_and_key(tmp_path: Path, capsys) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text((ROOT / "problems/seed/rotz-90.toml").read_text().replace("fx = 800.0", "fx = \"800\""))
    assert main(["run", str(bad)]) == 2
    err = capsys.readouterr().err
    assert str(bad) in err and "'camera.fx'" in err and "expected a positive number" in err


def test_console_script_exit_code_for_bad_input(tmp_path: Path) -> None:
    """The installed entry point, in a fresh process: bad input -> exit 2 with the file and key."""
    bad = tmp_path / "bad.toml"
    bad.write_text((ROOT / "problems/seed/rotz-90.toml").read_text() + "\n[extra]\nkey = 1\n")
    proc = subprocess.run([sys.executable, "-m", "vservo.cli", "run", str(bad)], capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 2
    assert str(bad) in proc.stderr and "'extra'" in proc.stderr


def test_problems_and_controllers_listings(capsys) -> None:
    assert main(["problems", str(ROOT / "problems/visp")]) == 0
    out = capsys.readouterr().out
    for name in ("trans-z-pure", "trans-x-pure", "rot-z-pure", "rot-x-pure", "complex", "problem"):
        assert name in out
    assert "INVALID" not in out
    assert main(["controllers"]) == 0
    out = capsys.readouterr().out
    for text in ("ibvs:", "partitioned:", "pbvs:", "interaction = 'current'", "damping = 0.3", "gain_wz"):
        assert text in out
    assert main(["problems", str(ROOT / "no-such-dir")]) == 2


def test_param_values_are_parsed_as_toml() -> None:
    assert parse_param("horizon=10") == ("horizon", 10)
    assert parse_param("solver=\"osqp\"") == ("solver", "osqp")
    assert parse_param("solver=osqp") == ("solver", "osqp")
    assert parse_param("adaptive=true") == ("adaptive", True)
