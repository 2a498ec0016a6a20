"""The view angle: its definition, a planar target seen from behind is lost, the QP's bound, the metric."""

from __future__ import annotations

import dataclasses
import json
import math
import subprocess
import sys
from pathlib import Path

import casadi as cs
import numpy as np
import pinocchio as pin
import pytest

from vservo.constraints import CONSTRAINT_TYPES, ViewAngleLimit
from vservo.controllers import make_controller
from vservo.errors import ProblemError
from vservo.problem import load_problem
from vservo.robots import FreeCamera
from vservo.sensing import IdealSensor, TargetPlane
from vservo.simulate import simulate
from vservo.state import ServoState

ROOT = Path(__file__).resolve().parents[1]
ROTZ_90 = ROOT / "problems/seed/rotz-90.toml"  # a 0.2 m square in z = 0, the camera 1 m in front (z = -1)
MC = ROOT / "problems/montecarlo/free-mc-03.toml"
SQUARE = np.array([[-0.1, -0.1, 0.0], [0.1, -0.1, 0.0], [0.1, 0.1, 0.0], [-0.1, 0.1, 0.0]])


def test_view_angle_definition() -> None:
    plane = TargetPlane.of(SQUARE, toward=np.array([0.0, 0.0, -1.0]))
    assert plane.planar
    np.testing.assert_allclose(plane.normal, [0.0, 0.0, -1.0])  # toward the goal camera's side
    assert plane.view_angle_deg(np.array([0.3, -0.2, -2.0])) == pytest.approx(
        math.degrees(math.atan2(math.hypot(0.3, 0.2), 2.0)))  # from the centroid, whatever the camera looks at
    assert plane.view_angle_deg(np.array([1.0, 0.0, -1.0])) == pytest.approx(45.0)
    assert plane.view_angle_deg(np.array([1.0, 0.0, 0.0])) == pytest.approx(90.0)
    assert plane.view_angle_deg(np.array([0.0, 0.0, 1.0])) == pytest.approx(180.0)
    assert not plane.visible_from(np.array([0.0, 0.0, 1.0])) and plane.visible_from(np.array([0.0, 0.0, -1.0]))
    cube = np.vstack([SQUARE, SQUARE + [0.0, 0.0, 0.2]])
    assert not TargetPlane.of(cube, toward=np.zeros(3)).planar  # a 3-D target is never hidden this way


def _behind(problem_path: Path) -> tuple:
    problem = load_problem(problem_path)
    back = pin.SE3(pin.rpy.rpyToMatrix(math.pi, 0.0, 0.0), np.array([0.0, 0.0, 1.0]))  # at z = 1, looking at -z
    return problem, back


def test_ideal_sensor_does_not_see_a_planar_target_from_behind() -> None:
    problem, back = _behind(ROTZ_90)
    sensor = IdealSensor(problem)
    meas = sensor.measure(back, np.zeros(6))
    assert np.all(np.isfinite(meas.true_pixels))  # the points are in front of the camera...
    assert np.all(np.isnan(meas.pixels))  # ...but it sees the target's back
    front = sensor.measure(problem.start_pose, np.zeros(6))
    assert np.all(np.isfinite(front.pixels))


def test_a_run_that_starts_behind_the_target_ends_feature_lost() -> None:
    behind = {"start.camera": {"xyz": [0.0, 0.0, 1.0], "rpy": [math.pi, 0.0, 0.0]}}
    with pytest.raises(ProblemError, match="mirror image"):  # a file asking for it is refused at load time
        load_problem(ROTZ_90, behind)
    front = load_problem(ROTZ_90)
    # the camera carried behind the target (as a run that crosses the plane would): lost, not servoed
    problem = dataclasses.replace(front, q0=FreeCamera.configuration(pin.SE3(pin.rpy.rpyToMatrix(math.pi, 0.0, 0.0),
                                                                              np.array([0.0, 0.0, 1.0]))))
    traj = simulate(problem, make_controller("ibvs"))
    assert traj.metrics.status == "feature_lost"
    assert traj.metrics.steps == problem.sim.max_missing_frames
    assert traj.metrics.max_view_angle_deg == pytest.approx(180.0)


def test_view_angle_bound_must_leave_the_target_visible() -> None:
    with pytest.raises(ProblemError, match="limits.view_angle_max_deg"):
        load_problem(ROTZ_90, {"limits.view_angle_max_deg": 90.0})


def test_row_and_expression_agree_with_finite_differences() -> None:
    problem = load_problem(MC, {"limits.view_angle_max_deg": 30.0})
    con = ViewAngleLimit.from_problem(problem)
    assert "view_angle" in CONSTRAINT_TYPES and con.soft
    rng = np.random.default_rng(1)
    oMc = problem.start_pose * pin.SE3(pin.exp3(0.2 * rng.normal(size=3)), 0.2 * rng.normal(size=3))
    cos, _ = con.cosine_gradient(oMc.translation)
    # the row: -dt g.R v <= gain (cos - cos_max); first order in dt along the twist u (free camera: J = I)
    state = ServoState(pixels=np.zeros((4, 2)), xy=np.zeros((4, 2)), depth=np.ones(4), q=np.zeros(7), oMc=oMc,
                       J=np.eye(6), L=np.zeros((8, 6)), e=np.zeros(8), t=0.0, index=np.arange(4))
    dt, u = 1e-5, rng.normal(size=6)
    G, h = con.rows(state, dt)
    assert h[0] == pytest.approx(cos - con.cos_max)
    moved = oMc * pin.exp6(pin.Motion(dt * u))
    cos_next = float(TargetPlane.from_problem(problem).cos_view_angle(moved.translation))
    assert cos_next - cos == pytest.approx(-(G[0] @ u), rel=1e-4, abs=1e-12)
    # the MPC's expression from the projected points: the same cosine
    pc = (problem.target_points - oMc.translation) @ oMc.rotation
    xy, z = cs.SX.sym("xy", 2 * len(pc)), cs.SX.sym("z", len(pc))
    g, lo, hi = con.expr(None, None, {"xy": xy, "depth": z})
    value = float(cs.Function("g", [xy, z], [g])((pc[:, :2] / pc[:, 2:]).ravel(), pc[:, 2]))
    assert value == pytest.approx(cos, abs=1e-12)
    assert lo[0] == pytest.approx(math.cos(math.radians(30.0))) and hi[0] == np.inf


#: the image line alone: with their defaults (rotation rows, pose path) qp and mpc never pass this run's start angle
IMAGE_LINE = {"qp": {"rotation_weight": 0.0}, "mpc": {"reference": "image"}}


def test_qp_keeps_the_view_angle_bound() -> None:
    free = simulate(load_problem(MC), make_controller("qp", **IMAGE_LINE["qp"])).metrics
    assert free.max_view_angle_deg > 12.0  # without the bound qp swings the camera out to about 14.6 deg
    bounded = simulate(load_problem(MC, {"limits.view_angle_max_deg": 10.0}),
                       make_controller("qp", **IMAGE_LINE["qp"])).metrics
    assert bounded.status == "converged" and bounded.converged
    assert bounded.max_view_angle_deg <= 10.0 + 0.05  # the linearised row over one step: 0.05 deg


def test_mpc_keeps_the_view_angle_bound() -> None:  # the constraint's CasADi expression in the MPC's stages
    free = simulate(load_problem(MC), make_controller("mpc", **IMAGE_LINE["mpc"])).metrics
    assert free.max_view_angle_deg > 8.0  # about 8.9 deg without the bound
    m = simulate(load_problem(MC, {"limits.view_angle_max_deg": 7.5}),
                 make_controller("mpc", **IMAGE_LINE["mpc"])).metrics
    assert m.status == "converged" and m.converged
    assert m.max_view_angle_deg <= 7.5 + 0.05


def test_run_json_reports_max_view_angle(tmp_path: Path) -> None:
    out = subprocess.run([sys.executable, "-m", "vservo.cli", "run", str(ROOT / "problems/visp/complex.toml"),
                          "-c", "ibvs", "--json"], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    record = json.loads(out.stdout)
    problem = load_problem(ROOT / "problems/visp/complex.toml")
    goal = float(TargetPlane.from_problem(problem).view_angle_deg(problem.goal_pose.translation))
    assert goal == pytest.approx(45.5, abs=0.1)
    assert record["max_view_angle_deg"] == pytest.approx(goal, abs=0.5)  # it ends at the goal's, its largest


def test_max_view_angle_reaches_the_store_and_the_runs_table() -> None:
    from vservo.report.tables import runs_table
    from vservo.sweep.store import metrics_row

    metrics = simulate(load_problem(ROOT / "problems/visp/complex.toml"), make_controller("qp")).metrics.to_dict()
    row = metrics_row(metrics)
    assert row["max_view_angle_deg"] == pytest.approx(metrics["max_view_angle_deg"])
    table = runs_table([{**metrics, **row}])
    cell = dict(zip(table.columns, table.rows[0], strict=True))["max view angle (deg)"]
    assert cell == f"{metrics['max_view_angle_deg']:.1f}"


def test_a_target_with_rounded_coordinates_is_planar() -> None:
    """Coordinates rounded to 10 µm leave this 10 cm square 1.35e-5 of its size off its plane: still planar, so it
    is not seen from behind (it was taken for a solid target below a 1e-6 tolerance)."""
    problem = load_problem(ROOT / "problems/arms/ur5-elbow-fold.toml")
    assert TargetPlane.from_problem(problem).planar


def test_qp_and_mpc_keep_a_planar_target_in_front_without_a_bound() -> None:
    from vservo.constraints import constraints_for
    from vservo.constraints.view import VISIBLE_VIEW_ANGLE_DEG

    problem = load_problem(ROOT / "problems/seed/rotz-180.toml")
    assert not np.isfinite(problem.limits.view_angle_max_deg)
    view = [c for c in constraints_for(problem) if isinstance(c, ViewAngleLimit)]
    assert len(view) == 1 and view[0].max_deg == VISIBLE_VIEW_ANGLE_DEG
    solid = load_problem(ROOT / "problems/seed/rotz-180.toml",
                         {"target.points": [[-0.1, -0.1, 0.0], [0.1, -0.1, 0.05], [0.1, 0.1, 0.0], [-0.1, 0.1, 0.1]]})
    assert not any(isinstance(c, ViewAngleLimit) for c in constraints_for(solid))


@pytest.mark.slow
def test_qp_no_longer_orbits_to_the_target_s_back_on_the_standard_rotz_180() -> None:
    """On the points the one-step law cannot leave the pi turn's saddle (it times out short of the goal), but it
    no longer ends seen from behind (93 deg before the implied bound)."""
    from vservo.suites import suite_files, suite_overrides

    path = next(p for p in suite_files("standard") if p.stem == "rotz-180")
    m = simulate(load_problem(path, suite_overrides("standard").get(path)), make_controller("qp")).metrics
    assert m.status != "feature_lost" and m.max_view_angle_deg <= 85.5
