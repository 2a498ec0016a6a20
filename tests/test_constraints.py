"""Constraint rows against the finite-difference motion of the quantity they bound, and their CasADi forms."""

from __future__ import annotations

import casadi as cs
import numpy as np
import pytest

from vservo.constraints import (
    CONSTRAINT_TYPES,
    DEFAULT_CONSTRAINTS,
    BoxConstraint,
    CameraTwistLimit,
    JointAccelerationLimit,
    JointPositionLimit,
    JointVelocityLimit,
    RetreatLimit,
    VisibilityLimit,
    constraints_for,
)
from vservo.problem import load_problem
from vservo.sensing import TargetPlane
from vservo.state import ServoContext, ServoState

DT = 1e-3  # small step: the rows are first-order predictions, exact up to O(dt^2)


@pytest.fixture(scope="module")
def panda(problems_dir):
    return load_problem(problems_dir / "arms" / "panda-rotz.toml")


@pytest.fixture(scope="module")
def free(problems_dir):
    return load_problem(problems_dir / "rotz" / "rotz-2p0.toml",
                        {"limits.v_max": 0.5, "limits.w_max": 1.0})


def observe(problem, q, view_q=None) -> ServoState:
    """The controller's state at configuration q (true projection at ``view_q``, default q; current depths)."""
    oMc = problem.robot.camera_pose(q if view_q is None else view_q)
    proj = problem.camera.project(oMc, problem.target_points)
    return ServoContext(problem).observe(problem.camera.to_pixels(proj.xy), q, proj.depth)


def moved(problem, q, u, dt):
    """(pixels, depths, q) after applying velocity u for dt on the true robot."""
    q1 = problem.robot.integrate(q, u, dt)
    proj = problem.camera.project(problem.robot.camera_pose(q1), problem.target_points)
    return problem.camera.to_pixels(proj.xy), proj.depth, q1


def random_configuration(problem, rng):
    if problem.robot.is_free:
        return problem.q0.copy()
    return problem.q0 + rng.uniform(-0.2, 0.2, problem.robot.nq)


def assert_first_order(predict, actual, dt: float) -> None:
    """predict(dt) matches actual(dt) to first order: small relative error that shrinks like dt^2."""
    e1 = np.abs(predict(dt) - actual(dt)).max()
    e2 = np.abs(predict(dt / 10) - actual(dt / 10)).max()
    scale = np.abs(actual(dt)).max()
    assert e1 <= 1e-2 * scale, (e1, scale)
    assert e2 <= e1 / 30 + 1e-12, (e1, e2)  # second-order remainder: x100 smaller for dt/10


@pytest.mark.parametrize("which", ["panda", "free"])
def test_visibility_rows_predict_the_pixel_motion(which, request):
    problem = request.getfixturevalue(which)
    rng = np.random.default_rng(1)
    con = VisibilityLimit.from_problem(problem)
    n = problem.n_points
    margin = problem.limits.image_margin_px
    hi = np.tile([problem.camera.width - margin, problem.camera.height - margin], n)
    for _ in range(5):
        q = random_configuration(problem, rng)
        state = observe(problem, q)
        G, h = con.rows(state, DT)
        assert G.shape == (4 * n, problem.robot.nv) and h.shape == (4 * n,)
        u = rng.normal(0.0, 0.3, problem.robot.nv)

        def next_uv(dt, q=q, u=u):
            return moved(problem, q, u, dt)[0].reshape(-1)

        # h - G u is the predicted margin to each border after the step (upper rows: right/bottom).
        assert_first_order(lambda dt, u=u, s=state: con.rows(s, dt)[0][: 2 * n] @ u,
                           lambda dt, s=state: next_uv(dt) - s.pixels.reshape(-1), DT)
        def slack(dt, u=u, s=state):
            G, h = con.rows(s, dt)
            return h - G @ u

        assert_first_order(lambda dt: slack(dt)[: 2 * n], lambda dt: hi - next_uv(dt), DT)
        assert_first_order(lambda dt: slack(dt)[2 * n:], lambda dt: next_uv(dt) - margin, DT)


@pytest.mark.parametrize("which", ["panda", "free"])
def test_retreat_row_predicts_the_mean_depth(which, request):
    problem = request.getfixturevalue(which)
    rng = np.random.default_rng(2)
    con = RetreatLimit.from_problem(problem)
    assert con.bound == pytest.approx(problem.retreat_reference_m + problem.limits.retreat_max_m)
    for _ in range(5):
        q = random_configuration(problem, rng)
        state = observe(problem, q)
        u = rng.normal(0.0, 0.3, problem.robot.nv)
        assert_first_order(lambda dt, u=u, s=state: con.rows(s, dt)[0] @ u,
                           lambda dt, q=q, u=u, s=state: np.array([moved(problem, q, u, dt)[1].mean()
                                                                   - s.depth.mean()]), DT)
        G, h = con.rows(state, DT)
        assert h[0] == pytest.approx(con.bound - state.depth.mean())


def test_joint_position_rows_keep_the_next_configuration_inside(panda):
    rng = np.random.default_rng(3)
    con = JointPositionLimit.from_problem(panda)
    con.ramp_periods = 1  # the command held over the period, as `moved` integrates it
    m = panda.limits.joint_margin_rad
    lo, hi = panda.robot.position_lower[con.iq] + m, panda.robot.position_upper[con.iq] - m
    for _ in range(5):
        q = random_configuration(panda, rng)
        state = observe(panda, q)
        G, h = con.rows(state, DT)
        u = rng.normal(0.0, 1.0, panda.robot.nv)
        _, _, q1 = moved(panda, q, u, DT)
        k = con.index.size
        assert np.allclose(G[:k] @ u, (q1 - q)[con.iq], atol=1e-12)
        assert np.allclose(h[:k] - G[:k] @ u, hi - q1[con.iq], atol=1e-12)
        assert np.allclose(h[k:] - G[k:] @ u, q1[con.iq] - lo, atol=1e-12)
        # The box form: the largest admissible rate lands exactly on the bound.
        lb, ub = con.box(state, DT)
        _, _, q_up = moved(panda, q, ub, DT)
        assert np.allclose(q_up[con.iq], hi, atol=1e-12)


def test_joint_position_beyond_margin_asks_back_within_velocity_limits(panda):
    con = JointPositionLimit.from_problem(panda, gain=0.5)
    q = panda.q0.copy()
    q[3] = panda.robot.position_upper[3] - 0.001  # inside the model's limit, beyond the 0.05 rad margin
    # (the target is behind the camera there: the features are those seen from q0, only q matters here)
    lo, hi = con.bounds(observe(panda, q, view_q=panda.q0), 0.01)
    vlim = panda.robot.velocity_limit
    assert hi[3] < 0.0 and hi[3] >= -0.5 * vlim[3]  # must come back, and can within the velocity limit
    assert lo[3] <= hi[3]


def test_velocity_and_twist_boxes(panda, free):
    jv = JointVelocityLimit.from_problem(panda, scale=0.5)
    lb, ub = jv.box(observe(panda, panda.q0), 0.01)
    assert np.allclose(ub, 0.5 * panda.robot.velocity_limit) and np.allclose(lb, -ub)
    G, h = jv.rows(observe(panda, panda.q0), 0.01)
    u = 0.9 * ub
    assert np.all(G @ u <= h) and not np.all(G @ (1.1 * ub) <= h)
    ct = CameraTwistLimit.from_problem(free)
    lb, ub = ct.box(observe(free, free.q0), 0.01)
    assert np.allclose(ub, [0.5, 0.5, 0.5, 1.0, 1.0, 1.0]) and np.allclose(lb, -ub)


def test_rows_out_writes_in_place(panda):
    state = observe(panda, panda.q0)
    for con in constraints_for(panda):
        G, h = con.rows(state, 0.01)
        Go, ho = np.full_like(G, np.nan), np.full_like(h, np.nan)
        G2, h2 = con.rows(state, 0.01, out=(Go, ho))
        assert G2 is Go and h2 is ho
        assert np.array_equal(G, Go) and np.array_equal(h, ho)
        assert len(con.row_names) == len(h) == con.n_rows


def test_constraints_for_selects_what_applies(panda, free, problems_dir):
    # the panda's target is planar: qp and mpc keep its front in view (view_angle, at 85 deg without a bound)
    assert [c.name for c in constraints_for(panda)] == ["joint_position", "joint_velocity", "visibility", "retreat",
                                                        "view_angle"]
    assert [c.name for c in constraints_for(free)] == ["camera_twist", "visibility", "retreat", "view_angle"]
    seed = load_problem(problems_dir / "rotz" / "rotz-2p0.toml")  # no v_max / w_max: no twist limit
    assert [c.name for c in constraints_for(seed)] == ["visibility", "retreat", "view_angle"]
    assert [c.name for c in constraints_for(panda, ["retreat", "joint_velocity"])] == ["joint_velocity", "retreat"]
    assert [c.soft for c in constraints_for(panda)] == [False, False, True, True, True]
    with pytest.raises(ValueError, match="unknown constraint name.*'nope'"):
        constraints_for(panda, ["nope"])


def test_visibility_activation_relaxes_far_features(free):
    state = observe(free, free.q0)
    near = VisibilityLimit.from_problem(free, activation_px=50.0)  # features start ~100 px from every border
    _, h = near.rows(state, 0.01)
    assert np.all(h == VisibilityLimit.INACTIVE)
    _, h = VisibilityLimit.from_problem(free, activation_px=1e4).rows(state, 0.01)
    assert np.all(h < 1e4)


def test_casadi_expressions_evaluate_the_bounded_quantities(panda):
    n, nq, nv = panda.n_points, panda.robot.nq, panda.robot.nv
    q, u = cs.SX.sym("q", nq), cs.SX.sym("u", nv)
    xy, depth = cs.SX.sym("xy", 2 * n), cs.SX.sym("depth", n)
    pred = {"xy": xy, "depth": depth}
    state = observe(panda, panda.q0)
    values = {"q": panda.q0, "u": np.linspace(-1, 1, nv), "xy": state.xy.reshape(-1), "depth": state.depth}
    m = panda.limits.joint_margin_rad
    for con in constraints_for(panda):
        g, lower, upper = con.expr(q, u, pred)
        assert g.shape == (len(lower), 1) and len(upper) == len(lower) == len(con.expr_names)
        val = np.array(cs.Function("g", [q, u, xy, depth], [g])(
            values["q"], values["u"], values["xy"], values["depth"])).ravel()
        if con.name == "joint_position":
            k = con.index.size
            qj, rec = panda.q0[con.iq], 0.5 * panda.robot.velocity_limit[con.index]
            uu = values["u"][con.index]
            dt = panda.sim.dt
            assert np.allclose(val[:k], np.minimum((qj - (panda.robot.position_upper[con.iq] - m)) / dt, uu + rec))
            assert np.allclose(val[k:], np.maximum((qj - (panda.robot.position_lower[con.iq] + m)) / dt, uu - rec))
            assert np.all(upper[:k] == 0.0) and np.all(lower[k:] == 0.0)
        elif con.name == "joint_velocity":
            assert np.allclose(val, values["u"][con.index]) and np.allclose(upper, panda.robot.velocity_limit)
        elif con.name == "visibility":
            assert np.allclose(val, state.pixels.reshape(-1))
            assert np.allclose(lower, 10.0) and np.allclose(upper, np.tile([630.0, 470.0], n))
        elif con.name == "view_angle":  # the panda's planar target kept in front at the implied 85 deg
            cos = TargetPlane.from_problem(panda).cos_view_angle(state.oMc.translation)
            assert val == pytest.approx([cos], rel=1e-9)
            assert lower == pytest.approx([np.cos(np.radians(85.0))]) and upper[0] == np.inf
        else:
            assert con.name == "retreat"
            assert val == pytest.approx([state.depth.mean()])
            assert upper == pytest.approx([panda.retreat_reference_m + 0.1]) and lower[0] == -np.inf


def test_constraint_construction_errors(panda):
    with pytest.raises(ValueError, match="gain must be in"):
        JointPositionLimit.from_problem(panda, gain=1.5)
    with pytest.raises(ValueError, match="leaves no room"):
        VisibilityLimit(panda.camera, 4, 7, margin_px=300.0)
    with pytest.raises(ValueError, match="retreat_max_m must be finite"):
        RetreatLimit(1.0, np.inf, 7)


def _expr_function(con, problem):
    q, u = cs.SX.sym("q", problem.robot.nq), cs.SX.sym("u", problem.robot.nv)
    up = cs.SX.sym("u_prev", problem.robot.nv)
    g, lower, upper = con.expr(q, u, {"u_prev": up, "dt": 0.01})
    f = cs.Function("g", [q, u, up], [g])
    return (lambda qv, uv, pv: np.array(f(qv, uv, pv)).ravel()), lower, upper


def test_joint_position_rows_and_expressions_mean_the_same(panda):
    """At gain 1, u passes the QP bounds at q exactly when the stage it ends (q + dt u) passes the MPC form."""
    con = JointPositionLimit.from_problem(panda)
    con.ramp_periods = 1  # the MPC's stages hold their command over the period
    g, lower, upper = _expr_function(con, panda)
    rng = np.random.default_rng(5)
    dt, agree = 0.01, 0
    for _ in range(400):
        q = panda.q0.copy()
        # joint 6 (the wrist) near, at, or beyond its upper margin, inside the model's limit
        q[6] = panda.robot.position_upper[6] - panda.limits.joint_margin_rad + rng.uniform(-0.02, 0.045)
        u = rng.normal(0.0, 1.5, panda.robot.nv)
        lo, hi = con.bounds(observe(panda, q), dt)
        qp_ok = bool(np.all(u[con.index] <= hi + 1e-12) and np.all(u[con.index] >= lo - 1e-12))
        val = g(panda.robot.integrate(q, u, dt), u, np.zeros_like(u))
        mpc_ok = bool(np.all(val >= lower - 1e-12) and np.all(val <= upper + 1e-12))
        assert qp_ok == mpc_ok
        agree += qp_ok
    assert 50 < agree < 350  # both outcomes were exercised


def test_acceleration_box_bounds_the_change_of_the_command(panda):
    con = JointAccelerationLimit.from_problem(panda)
    a = panda.actuator_limits.acceleration
    state = observe(panda, panda.q0)
    prev = np.linspace(-0.5, 0.5, panda.robot.nv)
    con.set_previous(prev)
    lb, ub = con.box(state, 0.01)
    np.testing.assert_allclose(ub, prev + a * 0.01)
    np.testing.assert_allclose(lb, prev - a * 0.01)
    G, h = con.rows(state, 0.01)
    assert np.all(G @ prev <= h) and not np.all(G @ (prev + 1.01 * a * 0.01) <= h)
    g, lower, upper = _expr_function(con, panda)
    u = prev + 0.5 * a * 0.01
    np.testing.assert_allclose(g(panda.q0, u, prev), u - prev)
    np.testing.assert_allclose(upper, a * 0.01) and np.testing.assert_allclose(lower, -a * 0.01)
    # a previous command beyond the velocity box: the acceleration box still reaches the velocity box
    v = panda.actuator_limits.velocity
    con.set_previous(v + 1.0)
    lb, _ = con.box(state, 0.01)
    assert np.all(lb <= v)


def test_hard_boxes_stay_feasible_together_beyond_the_margin(panda):
    """Joint beyond its margin, robot moving the wrong way at speed: position, velocity and acceleration
    boxes still intersect (the recovery asks back no faster than the acceleration limit allows)."""
    names = ["joint_position", "joint_velocity", "joint_acceleration"]
    cons = constraints_for(panda, names, options={"joint_position": {"brake": True}})
    rng = np.random.default_rng(2)
    v = panda.actuator_limits.velocity
    for _ in range(200):
        q = panda.q0 + rng.uniform(-0.3, 0.3, panda.robot.nq)
        j = int(rng.integers(panda.robot.nq))
        q[j] = panda.robot.position_upper[j] - rng.uniform(0.0, 0.05)  # within the margin band or beyond
        prev = rng.uniform(-v, v)
        lb, ub = np.full(panda.robot.nv, -np.inf), np.full(panda.robot.nv, np.inf)
        state = observe(panda, q, view_q=panda.q0)  # joint boxes do not read the features
        for c in cons:
            c.set_previous(prev)
            lo, hi = c.box(state, 0.01)
            lb, ub = np.maximum(lb, lo), np.minimum(ub, hi)
        assert np.all(lb <= ub + 1e-12)


def test_braking_keeps_the_joint_inside_under_the_acceleration_limit(panda):
    """Driving a joint at full speed toward its limit: braking rows stop it at the margin within a."""
    con = JointPositionLimit.from_problem(panda, brake=True)
    acc = JointAccelerationLimit.from_problem(panda)
    upper = panda.robot.position_upper[3] - panda.limits.joint_margin_rad
    q = panda.q0.copy()
    q[3] = upper - 0.3
    u = np.zeros(panda.robot.nv)
    a = panda.actuator_limits.acceleration[3]
    for _ in range(300):
        state = observe(panda, q, view_q=panda.q0)  # joint boxes do not read the features
        con.set_previous(u)
        acc.set_previous(u)
        lo1, hi1 = con.box(state, 0.01)
        lo2, hi2 = acc.box(state, 0.01)
        new = u.copy()
        new[3] = min(2.0, hi1[3], hi2[3])  # as fast as allowed toward the limit
        assert new[3] >= max(lo1[3], lo2[3]) - 1e-12
        assert abs(new[3] - u[3]) <= a * 0.01 + 1e-12
        u = new
        q = panda.robot.integrate(q, u, 0.01)
        assert q[3] <= upper + 1e-9


def test_registry_kinds_and_defaults():
    assert all(issubclass(c, BoxConstraint) == (c.name not in ("visibility", "retreat", "view_angle"))
               for c in CONSTRAINT_TYPES.values())
    assert "joint_acceleration" in CONSTRAINT_TYPES and "joint_acceleration" not in DEFAULT_CONSTRAINTS
    from vservo.controllers.qp import CONSTRAINT_CHOICES

    assert CONSTRAINT_CHOICES == tuple(CONSTRAINT_TYPES)


def test_labels_come_from_the_robot(panda, free):
    assert JointVelocityLimit.from_problem(panda).labels == panda.robot.velocity_labels()
    assert JointPositionLimit.from_problem(panda).labels == [f"panda_joint{i}" for i in range(1, 8)]
    p = free.with_overrides({"robot.acceleration_max": [2.0, 2.0, 2.0, 6.0, 6.0, 6.0]})
    assert JointAccelerationLimit.from_problem(p).labels == ["vx", "vy", "vz", "wx", "wy", "wz"]
