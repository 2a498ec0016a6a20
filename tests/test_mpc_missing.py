"""The MPC on the features it has (issue 12 item 3, docs/perception.md): a NaN pixel row weighs nothing in its cost.

The panda's first commands are compared with its acceleration and jerk limits lifted and at the former 0.1 s
look-ahead (one control period per stage), where three points give the four points' command to 0.1 %. At the 1 s
default they differ more (measured with a point missing: 6-8 % for the global model, 35 % for the local one,
26 % for ipopt; the sparse form's piqp reports that first QP infeasible): over a long horizon three points leave
the redundant arm a different compromise, and the local model's frozen L J a different one again."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from conftest import free_rotation_problem
from vservo.controllers import make_controller
from vservo.controllers.mpc.controller import rigid_fit
from vservo.metrics import compute_metrics
from vservo.problem import load_problem
from vservo.sensing import IdealSensor, Measurement
from vservo.simulate import simulate


def _free():
    """The free camera off-centre and slightly tilted, the goal turned by 0.6 rad: no symmetry among the points."""
    return free_rotation_problem(0.6, 8.0).with_overrides(
        {"start.camera": {"xyz": [0.1, -0.05, -2.2], "rpy": [0.05, -0.04, 0.0]}})


def _panda(problems_dir):
    return load_problem(problems_dir / "arms" / "panda-wrist-limit.toml")


def _panda_free_to_start(problems_dir):
    """panda-wrist-limit (the finger-camera version, tests/data, where these were measured; with the D435 mount
    the sparse form's twist with point 0 missing is 39 % off) with its acceleration and jerk limits lifted.
    From rest the data sheet's limits hold the
    first command at the acceleration and jerk rows (a few hundredths of a rad/s per joint, the jerk at the
    robot's 1 kHz), and which of them bind, not the image, then decides its direction: measured 5-18 % apart
    with a point missing at either look-ahead, against 0.1 % (0.1 s) and 6-8 % (1 s) with the limits lifted."""
    finger = load_problem(Path(__file__).parent / "data" / "panda-wrist-limit-finger-camera.toml")
    return finger.with_overrides({"robot.acceleration_max": [1e3] * 7, "robot.jerk_max": [1e6] * 7})


def _first_twist(problem, missing=None, **params):
    """The camera twist (J u) of the MPC's first command, with the target point ``missing`` not found."""
    meas = IdealSensor(problem).measure(problem.robot.camera_pose(problem.q0), np.zeros(6))
    pixels = meas.pixels.copy()
    if missing is not None:
        pixels[missing] = np.nan
    if not problem.robot.is_free:  # the panda's first commands at the 0.1 s look-ahead (module docstring)
        params = {"horizon_s": 0.1, **params}
    c = make_controller("mpc", **params)
    c.reset(problem)
    u = c.step(pixels, problem.q0, meas.depth)
    _, J = problem.controller_robot.pose_and_jacobian(problem.q0)
    return J @ u, c


def test_rigid_fit_recovers_a_rotation_and_translation():
    rng = np.random.default_rng(3)
    X = rng.normal(size=(3, 3))
    import pinocchio as pin

    M = pin.exp6(pin.Motion(np.array([0.1, -0.2, 0.3, 0.4, -0.1, 0.2])))
    R, t = rigid_fit(X, X @ M.rotation.T + M.translation)
    assert np.allclose(R, M.rotation) and np.allclose(t, M.translation)


@pytest.mark.parametrize("robot", ["free", "panda"])
@pytest.mark.parametrize("model", ["global", "local"])
def test_a_missing_feature_gives_a_command_close_to_the_full_frame(robot, model, problems_dir):
    """Three of four points fix the camera's motion: the command moves the camera much as with all four
    (measured: within 3-7 % of the full frame's twist on both); the missing point still has its rows."""
    p = _free() if robot == "free" else _panda_free_to_start(problems_dir)
    full, c = _first_twist(p, model=model)
    assert not c.last_info.failed
    for missing in range(4):
        tw, c = _first_twist(p, missing, model=model)
        assert not c.last_info.failed and not c.last_info.unusable, c.last_info.message
        assert np.all(np.isfinite(tw))
        assert np.linalg.norm(tw - full) <= 0.12 * np.linalg.norm(full), (missing, tw, full)
        # the missing point is predicted (from the pose fitted to the others) and weighs nothing in the cost
        state, mask = c.complete(c.last_state)
        assert state.index.tolist() == [0, 1, 2, 3]
        assert mask.tolist() == [0.0 if i // 2 == missing else 1.0 for i in range(8)]
        assert np.allclose(c.weights(c.last_state, mask).terminal[2 * missing:2 * missing + 2], 0.0)


def test_a_full_frame_is_its_own_completion():
    c = make_controller("mpc")
    p = _free()
    c.reset(p)
    meas = IdealSensor(p).measure(p.robot.camera_pose(p.q0), np.zeros(6))
    state = c.ctx.observe(meas.pixels, p.q0, meas.depth)
    full, mask = c.complete(state)
    assert full is state and np.all(mask == 1.0)


def test_the_completed_point_is_where_the_camera_sees_it():
    """With exact depths the pose fitted to three points puts the fourth where it is."""
    p = _free()
    c = make_controller("mpc")
    c.reset(p)
    meas = IdealSensor(p).measure(p.robot.camera_pose(p.q0), np.zeros(6))
    px = meas.pixels.copy()
    px[1] = np.nan
    full, _ = c.complete(c.ctx.observe(px, p.q0, meas.depth))
    assert np.allclose(full.pixels[1], meas.pixels[1], atol=1e-6)
    assert full.depth[1] == pytest.approx(meas.depth[1], abs=1e-9)


class _Hiding:
    """The ideal sensor with the target point ``point`` not found (NaN) on frames ``first`` … ``last``."""

    def __init__(self, problem, point, first, last):
        self.inner, self.point, self.first, self.last = IdealSensor(problem), point, first, last
        self.frame = 0

    def reset(self):
        self.inner.reset()
        self.frame = 0

    def measure(self, oMc, twist):
        m = self.inner.measure(oMc, twist)
        if self.first <= self.frame <= self.last:
            pixels = m.pixels.copy()
            pixels[self.point] = np.nan
            m = Measurement(pixels=pixels, true_pixels=m.true_pixels, depth=m.depth, time_us=m.time_us)
        self.frame += 1
        return m


@pytest.mark.slow
@pytest.mark.parametrize("robot", ["free", "panda"])
@pytest.mark.parametrize("params", [{}, {"model": "local"}])
def test_a_feature_hidden_for_a_while_the_run_still_converges(robot, params, problems_dir):
    p = _free() if robot == "free" else _panda(problems_dir)
    sensor = _Hiding(p, 2, 10, 80)
    traj = simulate(p, make_controller("mpc", **params), sensor=sensor)
    m = compute_metrics(traj)
    assert sensor.frame > 81  # the point was hidden for all 71 frames
    assert m.status == "converged", traj.message
    assert not any(i.get("failed") for i in traj.step_info)
    hidden = np.isnan(traj.measured_pixels[10:81, 2]).all() if traj.measured_pixels is not None else True
    assert hidden


@pytest.mark.parametrize("params", [{"solver": "ipopt"}, {"solver": "sqpmethod"}, {"qp_form": "sparse"}])
def test_the_other_solvers_weigh_a_missing_feature_by_zero_too(params, problems_dir):
    """The nlpsol paths (a parameter of their NLP) and the sparse stage form (its stage weights) on the panda:
    measured within 4-7 % of the full frame's twist. (On the free camera without any limit, three points
    leave other minima far away, P3P's other poses, which ipopt and the sparse form can reach.)"""
    p = _panda_free_to_start(problems_dir)
    full, _ = _first_twist(p, **params)
    for missing in range(4):
        tw, c = _first_twist(p, missing, **params)
        assert not c.last_info.failed, c.last_info.message
        assert np.linalg.norm(tw - full) <= 0.12 * np.linalg.norm(full), (missing, tw, full)


def test_an_unusable_frame_counts_as_a_stop_among_the_commands_sent():
    """Below three features the robot stops for the frame: the rate rows start from that zero command."""
    p = _free()
    c = make_controller("mpc")
    c.reset(p)
    meas = IdealSensor(p).measure(p.robot.camera_pose(p.q0), np.zeros(6))
    u = c.step(meas.pixels, p.q0, meas.depth)
    assert np.linalg.norm(u) > 0 and np.allclose(c.sent[-1], u)
    px = meas.pixels.copy()
    px[:2] = np.nan
    u2 = c.step(px, p.q0, meas.depth)
    assert c.last_info.unusable and np.all(u2 == 0.0)
    assert np.all(c.sent[-1] == 0.0) and np.allclose(c.sent[-2], u)
