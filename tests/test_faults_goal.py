"""A goal no rigid motion can reach (issue 26, case 9): a mirrored image, or the points in another
cyclic order, is refused when the problem loads; every committed problem still loads."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from vservo.errors import ProblemError
from vservo.problem import find_problems, load_problem, problem_from_dict

ROOT = Path(__file__).resolve().parents[1]
BASE = {"camera": {"width": 640, "height": 480, "fx": 800.0, "fy": 800.0}, "robot": {"type": "free"},
        "target": {"points": [[-0.1, -0.1, 0.0], [0.1, -0.1, 0.0], [0.1, 0.1, 0.0], [-0.1, 0.1, 0.0]]},
        "start": {"camera": {"xyz": [0.0, 0.0, -1.0], "rpy": [0.0, 0.0, 0.0]}},
        "goal": {"camera": {"xyz": [0.05, 0.0, -0.9], "rpy": [0.1, 0.0, 0.3]}}}


def _goal_pixels() -> np.ndarray:
    return problem_from_dict(BASE).goal_pixels


def _with_goal(goal: dict) -> dict:
    return {**BASE, "goal": goal}


@pytest.mark.parametrize("how", ["mirror-x", "mirror-y", "reversed-order"])
def test_mirrored_goal_is_refused(how):
    px = _goal_pixels()
    if how == "mirror-x":
        px = np.column_stack([640.0 - px[:, 0], px[:, 1]])
    elif how == "mirror-y":
        px = np.column_stack([px[:, 0], 480.0 - px[:, 1]])
    else:
        px = px[[0, 3, 2, 1]]
    with pytest.raises(ProblemError) as info:
        problem_from_dict(_with_goal({"pixels": px.tolist()}), Path("mirror.toml"))
    assert info.value.key == "goal.pixels" and info.value.file == "mirror.toml"
    assert "mirror image" in str(info.value)


def test_goal_with_points_out_of_cyclic_order_is_refused():
    px = _goal_pixels()[[1, 0, 2, 3]]  # two neighbours swapped: a bow tie
    with pytest.raises(ProblemError, match="goal.pixels"):
        problem_from_dict(_with_goal({"pixels": px.tolist()}))


def test_camera_goal_behind_the_target_is_refused():
    with pytest.raises(ProblemError, match="goal.camera.*mirror image"):
        problem_from_dict(_with_goal({"camera": {"xyz": [0.0, 0.0, 1.0], "rpy": [np.pi, 0.0, 0.0]}}))


def test_reachable_goals_still_load():
    px = _goal_pixels()
    p = problem_from_dict(_with_goal({"pixels": px.tolist()}))
    np.testing.assert_allclose(p.goal_pixels, px)
    # the same points shifted one place round: a rotation of the view, reachable
    shifted = problem_from_dict(_with_goal({"pixels": px[[1, 2, 3, 0]].tolist()}))
    assert np.all(shifted.goal_depth > 0)
    # a non-planar target has no mirror to check
    cube = {**BASE, "target": {"points": [[-0.1, -0.1, 0.0], [0.1, -0.1, 0.05], [0.1, 0.1, 0.0], [-0.1, 0.1, 0.05]]}}
    problem_from_dict(cube)


def test_every_committed_problem_still_loads():
    files = find_problems(ROOT / "problems")
    assert len(files) > 50
    for f in files:
        load_problem(f)


def test_mirrored_goal_exits_2_on_the_command_line(tmp_path):
    px = _goal_pixels()
    rows = ", ".join(f"[{u:.6f}, {v:.6f}]" for u, v in px[[0, 3, 2, 1]])
    (tmp_path / "mirror.toml").write_text(
        '[camera]\nwidth = 640\nheight = 480\nfx = 800.0\nfy = 800.0\n[robot]\ntype = "free"\n[target]\n'
        'points = [[-0.1, -0.1, 0.0], [0.1, -0.1, 0.0], [0.1, 0.1, 0.0], [-0.1, 0.1, 0.0]]\n[start]\n'
        'camera = { xyz = [0.0, 0.0, -1.0], rpy = [0.0, 0.0, 0.0] }\n'
        f"[goal]\npixels = [{rows}]\n")
    res = subprocess.run([sys.executable, "-m", "vservo.cli", "run", "mirror.toml"], cwd=tmp_path, text=True,
                         capture_output=True, env={**os.environ, "PYTHONPATH": str(ROOT / "src")}, timeout=300)
    assert res.returncode == 2 and "Traceback" not in res.stderr
    assert "mirror.toml: key 'goal.pixels': unreachable goal" in res.stderr
