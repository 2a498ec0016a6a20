"""Where each controller breaks (issue 24): the axes of difficulty, how the hardest successful setting is
read from an axis' runs, and the report's tables."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from vservo.problem import load_problem
from vservo.report.breaking import (
    AXES,
    BORDER_RADIUS_PX,
    HALF_HEIGHT_PX,
    MARGIN_PX,
    Axis,
    axis_spec,
    breaking_tables,
    holds_up_to,
    outcome,
    run_axes,
)
from vservo.sweep.spec import expand

ROOT = Path(__file__).resolve().parents[1]
PROBLEMS = ROOT / "problems"
AXIS = Axis("toy", "u", "seed/rotz-90.toml", "sim.noise_px", (0.0, 1.0, 2.0, 3.0), ("0", "1", "2", "3"), "toy")


def _recs(controller: str, outcomes: list[tuple[str, bool]]) -> list[dict]:
    return [{"controller": controller, "status": s, "converged": ok, "setting": i}
            for i, (s, ok) in enumerate(outcomes)]


def test_holds_up_to_reads_the_unbroken_run_of_successes():
    recs = _recs("a", [("converged", True), ("converged", True), ("timeout", False), ("converged", True)])
    h = holds_up_to(AXIS, recs, "a")
    assert h == {"last": 1, "first_fail": (2, "timeout"), "later": [3]}
    recs = _recs("b", [("converged", False), ("converged", True), ("converged", True), ("converged", True)])
    h = holds_up_to(AXIS, recs, "b")
    assert h["last"] is None and h["first_fail"] == (0, "bound violated") and h["later"] == [1, 2, 3]
    recs = _recs("c", [("converged", True)] * 4)
    assert holds_up_to(AXIS, recs, "c") == {"last": 3, "first_fail": None, "later": []}
    assert holds_up_to(AXIS, recs[:2], "c")["first_fail"] == (2, "not run")
    assert outcome(None) == "not run" and outcome({"status": "joint_limit", "converged": False}) == "joint_limit"


def test_breaking_tables_say_the_hardest_setting_and_how_it_first_fails():
    results = {"toy": [*_recs("a", [("converged", True), ("converged", True), ("feature_lost", False),
                                    ("feature_lost", False)]),
                       *_recs("b", [("converged", True)] * 4)]}
    summary, detail = breaking_tables(results, ["a", "b"], axes=[AXIS])
    assert summary.columns == ["controller", "toy (u)"]
    assert summary.rows == [["a", "up to 1 (fails at 2: feature_lost)"], ["b", "up to 3 (every setting)"]]
    assert detail.columns == ["controller", "0", "1", "2", "3"]
    assert detail.rows[0] == ["a", "ok", "ok", "feature_lost", "feature_lost"]


@pytest.mark.parametrize("axis", AXES, ids=lambda a: a.name)
def test_every_axis_loads_at_every_setting_under_the_standard_limits(axis):
    spec = axis_spec(axis, ["ibvs", "qp"], root=PROBLEMS)  # validate() builds the problem at every value
    runs = expand(spec)
    assert len(runs) == 2 * len(axis.values) == 2 * len(axis.labels)
    assert len({r.problem_hash for r in runs}) == len(axis.values)  # every setting is a different problem
    if load_problem(PROBLEMS / axis.problem).robot.is_free:
        assert all(r.overrides.get("plant.actuator") == "clip" for r in runs)


def test_border_axis_puts_the_corners_where_its_labels_say():
    axis = next(a for a in AXES if a.name == "image border")
    for value, label, radius in zip(axis.values, axis.labels, BORDER_RADIUS_PX, strict=True):
        p = load_problem(PROBLEMS / axis.problem, {axis.key: value})
        cam = p.camera
        uv = cam.to_pixels(cam.project(p.goal_pose, p.target_points).xy)
        r = np.linalg.norm(uv - [cam.cx, cam.cy], axis=1)
        assert r == pytest.approx(np.full(4, radius), abs=0.01)
        assert float(label) == pytest.approx(HALF_HEIGHT_PX - MARGIN_PX - radius, abs=0.5)
        start = cam.margins_px(cam.to_pixels(cam.project(p.start_pose, p.target_points).xy))
        assert np.min(start) >= p.limits.image_margin_px  # every setting starts inside the margin
    # the axis runs past what backing straight off allows under the retreat bound, up to the start's limit
    bound = load_problem(PROBLEMS / axis.problem).limits.retreat_max_m
    assert BORDER_RADIUS_PX[-1] / (HALF_HEIGHT_PX - MARGIN_PX) - 1 > bound
    last = load_problem(PROBLEMS / axis.problem, {axis.key: axis.values[-1]})
    cam = last.camera
    start = cam.margins_px(cam.to_pixels(cam.project(last.start_pose, last.target_points).xy))
    assert np.min(start) - last.limits.image_margin_px < 1.0


def test_rotation_axis_turns_the_goal_about_the_optical_axis():
    axis = next(a for a in AXES if a.name == "rotation")
    for value, label in zip(axis.values, axis.labels, strict=True):
        p = load_problem(PROBLEMS / axis.problem, {axis.key: value})
        rel = p.start_pose.inverse() * p.goal_pose
        assert np.linalg.norm(rel.translation) < 1e-12
        angle = math.degrees(math.atan2(rel.rotation[1, 0], rel.rotation[0, 0])) % 360.0
        assert angle == pytest.approx(float(label), abs=1e-6) or float(label) == pytest.approx(180.0)


@pytest.mark.slow
def test_run_axes_end_to_end(tmp_path):
    axis = next(a for a in AXES if a.name == "rotation")
    small = Axis(axis.name, axis.unit, axis.problem, axis.key, axis.values[:2] + axis.values[-1:],
                 axis.labels[:2] + axis.labels[-1:], axis.meaning)
    results = run_axes(tmp_path, ["ibvs", "pbvs"], jobs=1, progress=False, root=PROBLEMS, axes=[small])
    recs = results["rotation"]
    assert sorted((r["controller"], r["setting"]) for r in recs) == sorted(
        (c, i) for c in ("ibvs", "pbvs") for i in range(3))
    h = holds_up_to(small, recs, "pbvs")
    assert h["last"] == 2  # pbvs turns in place: every turn, up to 180 deg
    ibvs = holds_up_to(small, recs, "ibvs")
    assert ibvs["last"] == 0 and ibvs["first_fail"] == (1, "bound violated")  # 60 deg: retreat past 0.1 m
    again = run_axes(tmp_path, ["ibvs", "pbvs"], jobs=1, progress=False, root=PROBLEMS, axes=[small])
    assert again == results  # resumed from OUT/breaking.sqlite
