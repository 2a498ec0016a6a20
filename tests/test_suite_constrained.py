"""The constrained suite (issue 24): what each problem tests, the rebalanced standard suite, the wrist
camera mounts and the path_efficiency metric."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

import vservo.suites as suites
from vservo.metrics import path_efficiency
from vservo.problem import load_problem
from vservo.suites import suite_files

ROOT = Path(__file__).resolve().parents[1]
PROBLEMS = ROOT / "problems"
ROTATION_ONLY_DEG = 1.0  # a start within this of the goal's position counts as a pure turn


def _constrained() -> list[Path]:
    return suite_files("constrained", PROBLEMS)


def test_constrained_suite_has_16_problems_on_the_free_camera_and_three_arms():
    files = _constrained()
    assert len(files) >= 16
    robots = {load_problem(f).data["robot"].get("name", "free") for f in files}
    assert robots == {"free", "panda", "ur5", "xarm7"}
    assert suites.CONSTRAINED == ("constrained/*.toml",) and "constrained" in suites.SUITES


@pytest.mark.parametrize("path", _constrained(), ids=lambda p: p.stem)
def test_every_constrained_problem_says_which_bound_it_tests(path):
    p = load_problem(path)
    bounds = {"visibility", "retreat", "joint-limit", "velocity"}
    assert "constrained" in p.tags and bounds & set(p.tags), p.tags
    words = ("visibility", "retreat", "joint", "velocity")
    assert any(w in p.description.lower() for w in words)
    assert "classic" in p.description.lower()  # and why a classic law fails there


def _pure_turn(path: Path) -> bool:
    """Start and goal camera share their position and optical axis (a turn about the optical axis)."""
    p = load_problem(path)
    a, b = p.start_pose, p.goal_pose
    same_place = np.linalg.norm(a.translation - b.translation) < 1e-3
    axis_cos = float(a.rotation[:, 2] @ b.rotation[:, 2])
    return bool(same_place and axis_cos > math.cos(math.radians(ROTATION_ONLY_DEG)))


def test_standard_suite_is_rebalanced():
    files = suite_files("standard", PROBLEMS)
    rel = [f.relative_to(PROBLEMS).as_posix() for f in files]
    assert 15 <= len(files) <= 20
    assert {"seed/rotz-90.toml", "seed/rotz-180.toml"} <= set(rel)
    assert sum(r.startswith("constrained/") for r in rel) >= 3
    assert sum(_pure_turn(f) for f in files) <= 4
    assert _pure_turn(PROBLEMS / "seed/rotz-90.toml")  # the check does see a pure turn
    assert not _pure_turn(PROBLEMS / "visp/trans-x-pure.toml")


def test_constrained_suite_runs_under_the_physical_limits():
    extra = suites.suite_overrides("constrained", PROBLEMS)
    free = PROBLEMS / "constrained/free-border-turn-080.toml"
    assert extra[free]["plant.actuator"] == "clip" and "robot.velocity_max" in extra[free]
    # a file's own limits win: the velocity cases keep theirs
    assert "robot.velocity_max" not in extra.get(PROBLEMS / "constrained/free-velocity-0.toml", {})


def _arm_files() -> list[Path]:
    return [*suite_files("arms", PROBLEMS), *(f for f in _constrained() if "free" not in f.stem)]


@pytest.mark.parametrize("path", _arm_files(), ids=lambda p: f"{p.parent.name}/{p.stem}")
def test_arms_carry_a_d435_beside_the_wrist(path):
    p = load_problem(path)
    assert (p.camera.width, p.camera.height) == (640, 480)
    assert p.camera.fx == pytest.approx(625.0) and p.camera.fy == pytest.approx(625.0)
    offset = np.linalg.norm(p.robot.eMc.translation[:2])
    assert 0.05 <= offset <= 0.1  # off the flange axis: the fingers and the tool stay out of view


def test_path_efficiency_is_straight_over_travelled():
    line = np.linspace([0.0, 0.0, 0.0], [0.3, 0.0, 0.4], 11)
    assert path_efficiency(line) == pytest.approx(1.0, abs=1e-12)
    detour = np.array([[0.0, 0.0, 0.0], [1.0, 1.0, 0.0], [2.0, 0.0, 0.0]])
    assert path_efficiency(detour) == pytest.approx(2.0 / (2 * math.sqrt(2.0)), rel=1e-9)
    still = np.zeros((5, 3))
    assert path_efficiency(still) is None  # a turn in place: the camera did not move
    assert path_efficiency(np.array([[0.0, 0.0, 0.0], [np.nan, 0.0, 0.0]])) is None
    back = np.array([[0.0, 0.0, 0.0], [0.1, 0.0, 0.0], [0.0, 0.0, 0.0]])
    assert path_efficiency(back) == pytest.approx(0.0, abs=1e-12)


def test_run_metrics_carry_path_efficiency():
    from vservo.controllers import make_controller
    from vservo.simulate import simulate

    p = load_problem(PROBLEMS / "visp/trans-x-pure.toml", {"sim.t_max": 0.5})
    m = simulate(p, make_controller("ibvs")).metrics.to_dict()
    assert 0.9 < m["path_efficiency"] <= 1.0  # a translation: nearly straight
    turn = load_problem(PROBLEMS / "seed/rotz-90.toml", {"sim.t_max": 0.3})
    m = simulate(turn, make_controller("pbvs")).metrics.to_dict()
    assert m["path_efficiency"] is None or m["camera_path_m"] < 1e-3


def test_path_efficiency_reaches_the_store_and_results_csv():
    import csv
    import io

    from vservo.controllers import make_controller
    from vservo.report import csv_columns, csv_text
    from vservo.report.html import html_table
    from vservo.report.tables import runs_table
    from vservo.simulate import simulate
    from vservo.sweep.store import metrics_row

    p = load_problem(PROBLEMS / "visp/trans-x-pure.toml", {"sim.t_max": 0.5})
    metrics = simulate(p, make_controller("ibvs")).metrics.to_dict()
    row = metrics_row(metrics)
    assert row["path_efficiency"] == pytest.approx(metrics["path_efficiency"])
    assert "path_efficiency" in csv_columns()
    rec = {**metrics, **row, "status": metrics["status"]}
    first = next(csv.DictReader(io.StringIO(csv_text([rec]))))
    assert float(first["path_efficiency"]) == pytest.approx(metrics["path_efficiency"])
    table = runs_table([rec])
    cells = dict(zip(table.columns, table.rows[0], strict=True))
    assert cells["max view angle (deg)"] == f"{metrics['max_view_angle_deg']:.1f}"
    html_table(table)  # the group header covers every column (it raises otherwise)


def test_constrained_twin_suite_runs_the_constrained_arm_problems_on_the_twin():
    twin = suite_files("constrained-twin", PROBLEMS)
    arms = [f for f in _constrained() if not load_problem(f).robot.is_free]
    assert twin == sorted(arms) and len(twin) >= 7
    extra = suites.suite_overrides("constrained-twin", PROBLEMS)
    for f in twin:
        p = load_problem(f, extra[f])
        assert (p.plant.model, p.perception.mode, p.plant.actuator) == ("mujoco", "rendered", "clip")
    assert suites.suite_overrides("constrained", PROBLEMS)[twin[0]] == {"plant.actuator": "clip"}
