"""On the MuJoCo twin with rendered perception, every arm problem's wrist camera sees all its features at q0
(the D435 beside the wrist: no finger or flange in the way)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from test_twin_support import cv2, mujoco  # noqa: F401 (skips without the twin extra; picks the GL backend first)
from vservo.problem import load_problem
from vservo.suites import suite_files
from vservo.twin import MujocoBody

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[1]
PROBLEMS = ROOT / "problems"
TWIN = {"plant.model": "mujoco", "perception.mode": "rendered"}
DETECTION_TOL_PX = 1.0  # a found corner sits within this of its true projection


def _arm_files() -> list[Path]:
    constrained = [f for f in suite_files("constrained", PROBLEMS) if not f.stem.startswith("free")]
    return [*suite_files("arms", PROBLEMS), *constrained]


@pytest.mark.usefixtures("offscreen_gl")
@pytest.mark.parametrize("path", _arm_files(), ids=lambda p: f"{p.parent.name}/{p.stem}")
def test_twin_camera_sees_every_feature_at_q0(path: Path) -> None:
    problem = load_problem(path, TWIN)
    body = MujocoBody(problem)
    sensor = body.sensor()
    body.reset(problem.q0)
    sensor.reset()
    m = sensor.measure(problem.robot.camera_pose(problem.q0), np.zeros(problem.robot.nv))
    assert np.all(np.isfinite(m.pixels)), f"{path.stem}: features not found at q0: {m.pixels}"
    assert np.max(np.linalg.norm(m.pixels - m.true_pixels, axis=1)) < DETECTION_TOL_PX
