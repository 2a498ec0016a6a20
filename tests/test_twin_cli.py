"""`vservo run` on twin problems: the [plant] model = "mujoco" path end to end, and its bad input (exit 2).

The twin's own loop is tested in test_twin_loop.py.
"""

from __future__ import annotations

import json
import sys

import pytest

from test_twin_support import ROOT
from vservo.cli import main

pytestmark = pytest.mark.slow
PROBLEM = ROOT / "problems" / "twin" / "ur5-approach.toml"


@pytest.mark.usefixtures("offscreen_gl")
def test_run_drives_the_twin_and_reports_the_rendered_metrics(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["run", str(PROBLEM), "--controller", "ibvs", "--param", "gain=2.0", "--json"]) == 0
    m = json.loads(capsys.readouterr().out)
    assert m["status"] == "converged"
    assert m["frames_missing"] == 0
    assert m["detection_error_px"]["max"] < 0.5


def test_without_mujoco_run_exits_2_and_says_how_to_install(monkeypatch: pytest.MonkeyPatch,
                                                            capsys: pytest.CaptureFixture[str]) -> None:
    import vservo.twin.model as model

    monkeypatch.setattr(model, "mujoco", None)
    assert main(["run", str(PROBLEM)]) == 2
    err = capsys.readouterr().err
    assert "plant.model" in err and "pip install mujoco" in err


def test_non_planar_rendered_target_exits_2(tmp_path, capsys: pytest.CaptureFixture[str]) -> None:
    text = PROBLEM.read_text().replace("[0.3996, 0.0591, 0.0091]", "[0.3996, 0.0591, 0.05]", 1)
    bad = tmp_path / "bent.toml"
    bad.write_text(text)
    assert main(["run", str(bad)]) == 2
    assert "target.points" in capsys.readouterr().err


def test_mujoco_missing_entirely_exits_2(tmp_path) -> None:
    # a fresh interpreter in which `import mujoco` fails, as on a machine without the package
    import subprocess

    code = ("import sys; sys.modules['mujoco'] = None\n"
            "from vservo.cli import main\n"
            f"sys.exit(main(['run', {str(PROBLEM)!r}]))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                         env={"PYTHONPATH": str(ROOT / "src"), "PATH": "/usr/bin:/bin"})
    assert out.returncode == 2, out.stderr[-2000:]
    assert "pip install 'vservo[twin]'" in out.stderr


def test_run_plant_override_switches_to_the_kinematic_plant(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["run", str(PROBLEM), "--plant", "kinematic", "--perception", "ideal", "--json"]) == 0
    m = json.loads(capsys.readouterr().out)
    assert m["status"] == "converged" and m["detection_error_px"]["max"] == 0.0  # ideal: no pixel noise here


def test_run_plant_override_to_mujoco_needs_the_package(tmp_path, monkeypatch: pytest.MonkeyPatch,
                                                        capsys: pytest.CaptureFixture[str]) -> None:
    import vservo.twin.model as model

    kinematic = tmp_path / "kin.toml"  # the same problem on the kinematic plant; --plant mujoco brings the twin back
    kinematic.write_text(PROBLEM.read_text().replace('model = "mujoco"', 'model = "kinematic"'))
    monkeypatch.setattr(model, "mujoco", None)
    assert main(["run", str(kinematic), "--plant", "mujoco"]) == 2
    err = capsys.readouterr().err
    assert "plant.model" in err and "pip install mujoco" in err


def test_run_plant_override_rejects_an_unknown_model(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["run", str(PROBLEM), "--plant", "gazebo"])
    assert exc.value.code == 2 and "--plant" in capsys.readouterr().err


def test_twin_report_bad_input_exits_2(tmp_path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["twin-report", "--suite", "no-such-suite", "--out", str(tmp_path)]) == 2
    assert "--suite" in capsys.readouterr().err
    assert main(["twin-report", str(PROBLEM), "--controllers", "nope", "--out", str(tmp_path)]) == 2
    assert "nope" in capsys.readouterr().err
    assert not (tmp_path / "index.html").exists()
