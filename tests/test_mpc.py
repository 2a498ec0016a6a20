"""MPC controller: prediction against the simulator, code-generation cache, closed-loop behaviour."""

from __future__ import annotations

import numpy as np
import pytest

from conftest import compile_cache, free_rotation_problem
from vservo import mpc_codegen
from vservo.controllers import make_controller
from vservo.errors import ParameterError
from vservo.problem import load_problem
from vservo.simulate import simulate

ROTATIONS = (1.0, 2.0, 2.5, 3.1)


@pytest.fixture(autouse=True, scope="module")
def _cache(tmp_path_factory):
    """One compile cache for this module (so the cache-hit test sees the libraries compiled here)."""
    with compile_cache(tmp_path_factory.mktemp("vservo-cache")):
        yield


def rotz_problem(angle: float, t_max: float = 3.0):
    """0.5 m square at 2 m, 800 px, margin 10 px, retreat bound 0.1 m; goal: the view turned by ``angle``."""
    return free_rotation_problem(angle, t_max)


def radius_spread(traj) -> float:
    """Largest relative spread (max − min) / mean of a feature's distance to the image centre: 0 on a circle."""
    c = np.array([traj.problem.camera.cx, traj.problem.camera.cy])
    r = np.linalg.norm(traj.pixels - c, axis=2)
    return float(np.max((r.max(axis=0) - r.min(axis=0)) / r.mean(axis=0)))


def no_bound_violated(m) -> bool:
    return m.retreat_violation_m <= 1e-3 and m.visibility_violation_px <= 0.5 and m.joint_limit_violation_rad <= 1e-3


# ------------------------------------------------------------------------------------------------ unit
@pytest.mark.parametrize("model", ["global", "local"])
def test_prediction_matches_the_simulated_motion(problems_dir, model):
    """Stage 1 of the prediction equals one simulated step (global: exactly; local: to first order)."""
    p = load_problem(problems_dir / "bench" / "panda-bench.toml")
    c = make_controller("mpc", model=model, horizon=3, horizon_s=0.03)  # one control period per stage
    c.reset(p)
    q = p.q0
    proj = p.camera.project(p.robot.camera_pose(q), p.target_points)
    state = c.ctx.observe(p.camera.to_pixels(proj.xy), q, proj.depth)
    rng = np.random.default_rng(1)
    U = 0.2 * rng.standard_normal((3, p.robot.nv))
    xy, Jx, g, Jg = c.predict(state, U)
    qk = q.copy()
    for k in range(3):
        qk = p.robot.integrate(qk, U[k], c.Tp)
        true = p.camera.project(p.robot.camera_pose(qk), p.target_points).xy.ravel()
        tol = 1e-9 if model == "global" else 2e-3 * (k + 1) ** 2
        assert np.max(np.abs(xy[k] - true)) < tol
    # Jacobians against central finite differences.
    eps = 1e-6
    for j in rng.choice(U.size, 5, replace=False):
        dU = np.zeros(U.size)
        dU[j] = eps
        xp, _, gp, _ = c.predict(state, U + dU.reshape(U.shape))
        xm, _, gm, _ = c.predict(state, U - dU.reshape(U.shape))
        np.testing.assert_allclose((xp - xm).ravel() / (2 * eps), Jx[:, j], atol=1e-6)
        np.testing.assert_allclose((gp - gm) / (2 * eps), Jg[:, j], atol=1e-4 * (1 + np.abs(Jg[:, j]).max()))


@pytest.mark.parametrize("free_inputs", ["twists", "chart"])
def test_free_camera_prediction_and_jacobian(free_inputs):
    """twists: stage k is the camera moved by each twist in turn; chart: by Exp(Tp Σ_(j<=k) u_j) from the pose
    now (mpc.free_chart), so that stage 1 is the first twist's screw motion in both."""
    import pinocchio as pin

    p = rotz_problem(1.0)
    c = make_controller("mpc", horizon=4, free_inputs=free_inputs)
    c.reset(p)
    proj = p.camera.project(p.start_pose, p.target_points)
    state = c.ctx.observe(p.camera.to_pixels(proj.xy), p.q0, proj.depth)
    U = np.array([[0.1, -0.2, 0.3, 0.5, -0.4, 1.2], [0.0] * 6, [0.2, 0.1, 0.0, 0.0, 0.3, -0.7],
                  [0.0, 0.0, 0.0, 1e-9, 0.0, 0.0]])
    xy, Jx, g, Jg = c.predict(state, U)
    q = p.q0
    for k in range(4):
        if free_inputs == "twists":
            pose = p.robot.camera_pose(q := p.robot.integrate(q, U[k], c.Tp))
        else:
            pose = p.start_pose * pin.exp6(pin.Motion(c.Tp * U[:k + 1].sum(axis=0)))
        true = p.camera.project(pose, p.target_points).xy.ravel()
        assert np.max(np.abs(xy[k] - true)) < 1e-10
    first = p.camera.project(p.robot.camera_pose(p.robot.integrate(p.q0, U[0], c.Tp)), p.target_points).xy.ravel()
    assert np.max(np.abs(xy[0] - first)) < 1e-10
    eps = 1e-6
    for j in range(U.size):
        dU = np.zeros(U.size)
        dU[j] = eps
        xp = c.predict(state, U + dU.reshape(U.shape))[0]
        xm = c.predict(state, U - dU.reshape(U.shape))[0]
        np.testing.assert_allclose((xp - xm).ravel() / (2 * eps), Jx[:, j], atol=1e-6)


def test_codegen_cache_is_hit_on_the_second_run(problems_dir):
    p = load_problem(problems_dir / "bench" / "panda-bench.toml")
    mpc_codegen.clear_memory_cache()
    first = make_controller("mpc", horizon=7)
    first.reset(p)
    if mpc_codegen.find_compiler() is None:
        assert first.codegen["status"] == "interpreted"
        pytest.skip("no C compiler: the interpreted fallback is used")
    assert first.codegen["status"] in ("compiled", "cached")
    mpc_codegen.clear_memory_cache()  # as a new process would: only the disk cache remains
    second = make_controller("mpc", horizon=7, rti=True)
    second.reset(p)
    assert second.codegen["status"] == "cached"
    assert second.codegen["compile_time_s"] == 0.0
    assert second.codegen["key"] == first.codegen["key"]
    other = make_controller("mpc", horizon=8)  # another structure: another key
    other.reset(p)
    assert other.codegen["key"] != first.codegen["key"]


def test_interpreted_fallback_gives_the_same_step(problems_dir):
    p = load_problem(problems_dir / "bench" / "panda-bench.toml")
    proj = p.camera.project(p.start_pose, p.target_points)
    px = p.camera.to_pixels(proj.xy)
    out = []
    for compile_ in (True, False):
        c = make_controller("mpc", compile=compile_, horizon=5)
        c.reset(p)
        out.append(c.step(px, p.q0, proj.depth))
    assert make_controller("mpc", compile=False, horizon=5).params["compile"] is False
    np.testing.assert_allclose(out[0], out[1], atol=1e-9)


def test_bad_parameters_are_rejected():
    p = rotz_problem(1.0)
    with pytest.raises(ParameterError, match="horizon"):
        make_controller("mpc", horizon=0)
    with pytest.raises(ParameterError, match="solver"):
        make_controller("mpc", solver="acados")
    c = make_controller("mpc", solver="ipopt", rti=True)
    with pytest.raises(ParameterError, match="rti"):
        c.reset(p)
    c = make_controller("mpc", qp_solver="nope")
    with pytest.raises(ParameterError, match="qp_solver"):
        c.reset(p)


def test_solver_failure_stops_the_robot(problems_dir):
    """A QP backend that always fails (registered in vservo.qpsolve): the robot stops, the run ends."""
    from vservo import qpsolve

    class Failing(qpsolve.Backend):
        name = "failing"

        def _solve(self, qp):
            raise qpsolve.QPFailed(self.name, "always fails")

    qpsolve.register_backend("failing", lambda warm: Failing())
    try:
        p = load_problem(problems_dir / "bench" / "panda-bench.toml")
        c = make_controller("mpc", qp_solver="failing", qp_form="condensed")  # the backend solves every QP
        tr = simulate(p, c, t_max=0.5, max_failures=3)
    finally:
        qpsolve.unregister_backend("failing")
    assert tr.status == "solver_failed"
    assert all(info["failed"] for info in tr.step_info)
    assert "always fails" in tr.step_info[0]["message"]
    assert np.all(tr.qdot == 0.0)


def test_infeasible_step_is_relaxed_and_recorded():
    """A feature already inside the margin: the hard problem is infeasible, visibility gets a slack."""
    p = rotz_problem(1.0).with_overrides({"limits.image_margin_px": 150.0, "limits.v_max": 0.05,
                                          "limits.w_max": 0.05})
    c = make_controller("mpc", horizon=5, rti=True)
    c.reset(p)
    proj = p.camera.project(p.start_pose, p.target_points)
    u = c.step(p.camera.to_pixels(proj.xy), p.q0, proj.depth)
    assert np.all(np.isfinite(u))
    assert not c.last_info.failed
    assert c.last_info.extra["soft_solve"]
    assert c.last_info.relaxed and all(k.startswith("visibility") for k in c.last_info.relaxed)


# ------------------------------------------------------------------------------------------------ closed loop
@pytest.mark.slow
@pytest.mark.parametrize("angle", ROTATIONS)
def test_rotation_about_the_optical_axis(angle):
    """mpc converges within every bound. Its gain means what qp's does (docs/conventions.md: the error decays at
    gain while no bound is active), and on these turns both ride the retreat bound: the same time to
    converge within 10% (like for like)."""
    # the camera must stay in front of the planar target, which neither sees from behind (3.1: the orbit passes 90 deg)
    p = rotz_problem(angle, t_max=10.0).with_overrides({"limits.view_angle_max_deg": 85.0})
    tr = simulate(p, make_controller("mpc", rti=True))
    m = tr.metrics
    assert m.converged, (m.status, tr.message)
    assert no_bound_violated(m)
    qp = simulate(p, make_controller("qp")).metrics
    assert qp.converged
    assert abs(m.time_to_converge_s - qp.time_to_converge_s) <= 0.1 * qp.time_to_converge_s


@pytest.mark.slow
@pytest.mark.parametrize("robot", ["panda", "ur5"])
def test_arm_joint_limit_problems(problems_dir, robot):
    """Converges with zero violations; the real-time iteration reaches the full solve's final error."""
    p = load_problem(problems_dir / "arms-extra" / f"{robot}-joint-limit.toml")
    finals = []
    for rti in (False, True):
        tr = simulate(p, make_controller("mpc", rti=rti))
        m = tr.metrics
        assert m.converged, (rti, m.status, tr.message)
        assert m.joint_limit_violation_rad <= 1e-6
        # far inside the tolerances (1 mm, 0.5 px): at the 1 s default ur5-joint-limit passes the retreat bound
        # by 14 um (measured), at the former 0.1 s by none
        assert m.retreat_violation_m <= 1e-4 and m.visibility_violation_px <= 1e-6
        finals.append(m.final_error_px)
    assert abs(finals[0] - finals[1]) < 0.05


@pytest.mark.slow
def test_rti_and_full_solve_agree_on_a_rotation():
    p = rotz_problem(2.0, t_max=1.5)
    full = simulate(p, make_controller("mpc", gain=10.0)).metrics
    rti = simulate(p, make_controller("mpc", gain=10.0, rti=True)).metrics
    assert full.converged and rti.converged
    assert abs(full.final_error_px - rti.final_error_px) < 0.05


@pytest.mark.parametrize("where", ["free", "panda"])
@pytest.mark.parametrize("qp_solver", ["clarabel", "piqp", "piqp-native"])
def test_the_sparse_stage_form_gives_the_condensed_step(problems_dir, where, qp_solver):
    """Same QP in another form (stage-wise, sparse): the same first step, to the interior point's accuracy."""
    if where == "free":
        p = rotz_problem(1.0)
    else:  # the hard problem (the data-sheet acceleration bounds make this start need slack)
        p = load_problem(problems_dir / "bench" / "panda-bench.toml").with_overrides(
            {"robot.acceleration_max": [1e3] * 7, "robot.jerk_max": [1e6] * 7})
    proj = p.camera.project(p.start_pose, p.target_points)
    px = p.camera.to_pixels(proj.xy)
    u = {}
    for form, solver in (("condensed", "daqp-native"), ("sparse", qp_solver)):
        # one control period per stage: at the 1 s default (6 x 0.17 s here) clarabel and piqp report the panda's
        # first QP infeasible where DAQP solves it (not investigated). Along the image line: on the panda's pose
        # reference (backing off at the margin) the optimum is flat in the arm's nearly free directions, and the
        # interior points stop 9e-3 (piqp-native) and 6e-2 rad/s (clarabel) from DAQP's step (measured), which the
        # banded route meets exactly
        c = make_controller("mpc", horizon=6, horizon_s=0.06, qp_form=form, qp_solver=solver, rti=True,
                            reference="image")
        c.reset(p)
        u[form] = c.step(px, p.q0, proj.depth)
        assert not c.last_info.failed, c.last_info.message
    np.testing.assert_allclose(u["sparse"], u["condensed"], atol=1e-3 * np.abs(u["condensed"]).max())


def test_the_sparse_form_needs_a_sparse_backend_and_the_global_model():
    p = rotz_problem(1.0)
    for params in ({"qp_form": "sparse", "qp_solver": "daqp-native"}, {"qp_form": "sparse", "model": "local"}):
        with pytest.raises(ParameterError, match="qp_"):
            make_controller("mpc", **params).reset(p)


def test_piqp_native_updates_in_place_and_follows_the_condensed_run(problems_dir, monkeypatch):
    """piqp-native sets PIQP up once and then updates it: a whole run in stage form on it follows the condensed
    QP's run (2e-6 m/s, rad/s apart over 200 steps, measured), and the solver was set up again only when the
    sparsity pattern changed. (On a pure turn the lateral directions are nearly free and the runs of any two
    routes drift apart; a general displacement is well posed.)"""
    from vservo.qpsolve import PiqpNative

    p = load_problem(problems_dir / "montecarlo" / "free-mc-00.toml", {"sim.t_max": 2.0})
    setups: list[bool] = []
    real = PiqpNative._solve

    def counting(self, qp):  # noqa: ANN001, ANN202
        before = self._solver
        out = real(self, qp)
        setups.append(self._solver is not before)
        return out

    monkeypatch.setattr(PiqpNative, "_solve", counting)
    sparse_run = simulate(p, make_controller("mpc", qp_form="sparse", qp_solver="piqp-native", rti=True))
    dense_run = simulate(p, make_controller("mpc", qp_form="condensed", rti=True))
    assert len(setups) == sparse_run.steps == dense_run.steps and sum(setups) < len(setups) / 10
    np.testing.assert_allclose(sparse_run.twist, dense_run.twist, atol=1e-4)
