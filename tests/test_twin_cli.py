"""`vservo run` on twin problems: the [plant] model = "mujoco" path end to end, and its bad input (exit 2).

These run once the plant stream's loop (``vservo.plant.make_body``, simulate with a Body and a
Sensor) is in the tree; the twin's own loop is tested in test_twin_loop.py.
"""

from __future__ import annotations

import json
import sys

import pytest

import vservo.plant
from test_twin_support import ROOT
from vservo.cli import main

pytestmark = [pytest.mark.slow, pytest.mark.skipif(not hasattr(vservo.plant, "make_body"),
                                                   reason="needs the plant stream's body factory and loop")]
PROBLEM = ROOT / "problems" / "twin" / "ur5-approach.toml"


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
    assert "pip install mujoco" in out.stderr
