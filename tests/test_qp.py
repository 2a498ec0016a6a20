"""The qp controller: every backend through one test factory, relaxations, failures, closed-loop bounds."""

from __future__ import annotations

import numpy as np
import pytest
import qpsolvers

from vservo.constraints import constraints_for
from vservo.controllers import make_controller
from vservo.controllers.qp import DEFAULT_SOLVER, NATIVE_BACKENDS, SOLVERS
from vservo.errors import ParameterError
from vservo.metrics import compute_metrics
from vservo.problem import load_problem
from vservo.simulate import simulate

# One factory: every test taking `solver` runs once per installed qpsolvers backend and native interface.
BACKENDS = [*qpsolvers.available_solvers, *NATIVE_BACKENDS]


@pytest.fixture(params=BACKENDS)
def solver(request) -> str:
    return request.param


@pytest.fixture(scope="module")
def rotz(problems_dir):
    return {a: load_problem(problems_dir / "rotz" / f"rotz-{a}.toml") for a in ("1p0", "2p0", "2p5", "3p0")}


def test_every_backend_is_a_choice_and_a_bench_row():
    assert set(qpsolvers.available_solvers) <= set(SOLVERS)
    rows = make_controller("qp").bench_variants()
    assert rows["qp"] == {}
    for s in SOLVERS:
        assert rows[f"qp-{s}"] == {"solver": s}
    assert make_controller("qp").params["solver"] == DEFAULT_SOLVER


def state_of(problem, controller, q, pixels=None):
    oMc = problem.robot.camera_pose(q)
    proj = problem.camera.project(oMc, problem.target_points)
    uv = problem.camera.to_pixels(proj.xy) if pixels is None else pixels
    return controller.ctx.observe(uv, q, proj.depth)


def test_unconstrained_step_is_damped_least_squares(solver, rotz):
    problem = rotz["1p0"]
    c = make_controller("qp", solver=solver, gain=0.7, rotation_weight=0.0)  # the task alone
    c.reset(problem)
    # Near the start no bound is close, so the QP gives the unconstrained minimiser.
    q = problem.q0.copy()
    q[:3] += [0.01, -0.02, 0.0]
    state = state_of(problem, c, q)
    u = c.compute(state)
    L = state.L
    expected = -np.linalg.solve(L.T @ L + c.params["damping"] * np.eye(6), 0.7 * L.T @ state.e)
    assert np.allclose(u, expected, rtol=0.0, atol=1e-5 * np.abs(expected).max())  # backends stop at ~1e-6
    assert not c.last_info.failed and c.last_info.active == [] and c.last_info.relaxed == {}


def test_retreat_row_is_active_on_a_large_rotation(solver, rotz):
    problem = rotz["2p5"]
    c = make_controller("qp", solver=solver)
    c.reset(problem)
    q = problem.q0.copy()
    q[2] -= problem.limits.retreat_max_m  # camera at the retreat bound (it looks along +z)
    u = c.compute(state_of(problem, c, q))
    assert "retreat" in c.last_info.active
    assert u[2] >= -1e-6  # it does not retreat further (the classic law would: v_z < 0 here)


def test_infeasible_step_gets_its_slack_and_record(solver, rotz):
    # Tight twist limits and a feature 5 px inside a 10 px margin: no admissible twist brings it back in
    # one step, so the hard problem is infeasible and the visibility rows are relaxed.
    problem = rotz["1p0"].with_overrides({"limits.v_max": 0.001, "limits.w_max": 0.001})
    c = make_controller("qp", solver=solver)
    c.reset(problem)
    pixels, _ = problem.measure(problem.q0)
    pixels[0, 0] = 5.0  # 5 px from the left border
    state = state_of(problem, c, problem.q0, pixels)
    u = c.compute(state)
    info = c.last_info
    assert not info.failed, info.message
    assert info.extra["soft_solve"] is True
    assert set(info.relaxed) == {"visibility[p0.left]"}
    # The record is the linearised excess over the bound, in px, and it matches the slack.
    vis = next(k for k in constraints_for(problem) if k.name == "visibility")
    G, h = vis.rows(state, problem.sim.dt)
    row = vis.row_names.index("visibility[p0.left]")
    excess = float(G[row] @ u - h[row])
    assert info.relaxed["visibility[p0.left]"] == pytest.approx(excess, rel=1e-3, abs=1e-6)
    assert 4.9 < excess <= 5.0 + 1e-6
    assert info.extra["slack"]["visibility"] == pytest.approx(excess, rel=1e-2, abs=1e-4)
    # The hard twist box holds, and the solver pushed the feature back as fast as it allows.
    assert np.all(np.abs(u) <= 0.001 * (1 + 1e-5) + 1e-8)
    assert G[row] @ u < 0.0


def test_failed_solver_stops_the_robot_and_ends_the_run(rotz):
    """A backend that raises: its exception becomes a typed failure, the step a safe stop (qpsolve registry)."""
    from vservo import qpsolve

    class Broken(qpsolve.Backend):
        name = "broken"

        def _solve(self, qp):
            raise RuntimeError("backend exploded")

    qpsolve.register_backend("broken", lambda warm: Broken())
    try:
        _run_broken(rotz)
    finally:
        qpsolve.unregister_backend("broken")


def _run_broken(rotz):
    problem = rotz["1p0"]
    c = make_controller("qp", solver="broken")
    c.reset(problem)
    u = c.compute(state_of(problem, c, problem.q0))
    assert np.array_equal(u, np.zeros(6)) and c.last_info.failed
    assert "backend exploded" in c.last_info.message
    traj = simulate(problem, c, max_failures=3)
    assert traj.status == "solver_failed" and traj.steps == 3
    assert np.all(traj.qdot == 0.0)
    assert all(i["failed"] for i in traj.step_info)


def test_bad_parameters_are_named():
    with pytest.raises(ParameterError, match="solver.*nope.*not installed"):
        make_controller("qp", solver="nope").reset(load_problem_default())
    c = make_controller("qp", constraints="visibility,teleport")
    with pytest.raises(ParameterError, match="constraints.*teleport"):
        c.reset(load_problem_default())
    c = make_controller("qp", joint_gain=2.0)
    with pytest.raises(ParameterError, match="joint_gain"):
        c.reset(load_problem_default())


def load_problem_default():
    from pathlib import Path

    return load_problem(Path(__file__).resolve().parents[1] / "problems" / "rotz" / "rotz-1p0.toml")


# -- closed loop ------------------------------------------------------------------------------------

def run(problem, name="qp", **params):
    traj = simulate(problem, make_controller(name, **params))
    return traj, compute_metrics(traj)


@pytest.mark.slow
@pytest.mark.parametrize("angle", ["1p0", "2p0", "2p5", "3p0"])
def test_rotation_about_the_optical_axis_within_the_retreat_bound(angle, rotz):
    # in front of the planar target, which is not seen from behind (3p0: qp's orbit passes 90 deg)
    problem = rotz[angle].with_overrides({"limits.view_angle_max_deg": 85.0})
    _, qp = run(problem)
    _, classic = run(problem, "ibvs")
    assert qp.status == "converged" and qp.converged
    assert qp.retreat_violation_m <= 1e-3
    assert qp.visibility_violation_px <= 1e-6  # px: a margin kept, not the last bits
    # The classic law reaches the goal by retreating far beyond the bound (metres for >= 2 rad).
    assert classic.max_retreat_m > problem.limits.retreat_max_m + 0.15
    if angle != "1p0":
        assert classic.max_retreat_m > 1.0
    assert classic.max_retreat_m > 2.5 * qp.max_retreat_m


@pytest.mark.slow
def test_every_backend_servoes_the_same_rotation(solver, rotz):
    _, m = run(rotz["2p5"], solver=solver)
    assert m.converged and m.retreat_violation_m <= 1e-3 and m.visibility_violation_px <= 1e-6


@pytest.mark.slow
# ur5-elbow-fold left out since the D435 mount: the blind classic law converges there without a joint limit
# (measured; the arms problems' results before and after the mount are in the README)
@pytest.mark.parametrize("name", ["panda-rotz", "panda-wrist-limit"])
def test_arm_joint_limit_problems(name, problems_dir):
    problem = load_problem(problems_dir / "arms" / f"{name}.toml")
    # The classic law, blind to the limits (ideal plant, no saturation), drives a joint into its limit;
    # saturated to the robot's velocity and acceleration limits it still never reaches the goal.
    raw, _ = run(problem.with_overrides({"plant.actuator": "ideal"}), "ibvs", saturate=False)
    assert raw.status == "joint_limit"
    _, classic = run(problem, "ibvs")
    assert not classic.converged
    traj, m = run(problem)
    assert m.status == "converged" and m.converged
    assert m.joint_limit_violation_rad <= 1e-6  # rad
    assert m.retreat_violation_m <= 1e-3 and m.visibility_violation_px <= 1e-6
    # Hard velocity limits hold on every step.
    assert np.all(np.abs(traj.qdot) <= problem.robot.velocity_limit * (1 + 1e-9))


def check_relaxations_recorded(controller):
    """Wrap compute(): after each step, every soft row the command exceeds must be in info.relaxed."""
    original = controller.compute
    seen = {"relaxed_steps": 0, "steps": 0}

    def compute(state):
        u = original(state)
        info = controller.last_info
        seen["steps"] += 1
        if info.failed:
            return u
        for con in constraints_for(controller.problem):
            G, h = con.rows(state, controller.problem.sim.dt)
            excess = G @ u - h
            over = excess > 1e-5 * (1.0 + np.abs(h))
            if con.soft:
                for name, e in zip(np.array(con.row_names)[over], excess[over], strict=True):
                    assert info.relaxed.get(name) == pytest.approx(e, rel=1e-3, abs=1e-6), (name, info.relaxed)
            else:  # hard rows are never exceeded, noise or not
                assert not over.any(), (con.name, excess.max())
        seen["relaxed_steps"] += bool(info.relaxed)
        return u

    controller.compute = compute
    return seen


@pytest.mark.slow
def test_pixel_noise_never_breaks_a_hard_limit_and_every_relaxation_is_recorded(problems_dir, rotz):
    # Arm with noise: joint limits are hard.
    panda = load_problem(problems_dir / "arms" / "panda-rotz.toml", {"sim.noise_px": 1.0})
    c = make_controller("qp")
    seen = check_relaxations_recorded(c)
    traj = simulate(panda, c)
    m = compute_metrics(traj)
    assert seen["steps"] == traj.steps and m.joint_limit_violation_rad <= 1e-9
    assert np.all(np.abs(traj.qdot) <= panda.robot.velocity_limit * (1 + 1e-9))
    # Free camera, features started 1 px inside a wide margin and a slow camera: the noise pushes the
    # measured features past the margin faster than the camera may bring them back, so steps get relaxed.
    tight = rotz["1p0"].with_overrides({"sim.noise_px": 1.0, "limits.image_margin_px": 139.0,
                                        "limits.v_max": 0.002, "limits.w_max": 0.002, "sim.t_max": 1.0})
    c = make_controller("qp")
    seen = check_relaxations_recorded(c)
    traj = simulate(tight, c)
    assert seen["relaxed_steps"] > 5
    assert not any(i["failed"] for i in traj.step_info)
    assert np.all(np.abs(traj.twist) <= 0.002 * (1 + 1e-6))


@pytest.mark.slow
def test_without_constraints_the_qp_is_the_classic_law(rotz):
    # Like for like: with no bound to respect, the QP step is the least-squares IBVS step.
    problem = rotz["1p0"]
    # No v_max/w_max here, so "camera_twist" leaves no constraint at all; L has full rank: no damping needed.
    traj_qp, m_qp = run(problem, constraints="camera_twist", damping=0.0, rotation_weight=0.0)
    traj_ibvs, m_ibvs = run(problem, "ibvs")
    assert m_qp.status == m_ibvs.status == "converged" and m_qp.steps == m_ibvs.steps
    assert np.allclose(traj_qp.twist, traj_ibvs.twist, atol=1e-4)
    assert m_qp.max_retreat_m == pytest.approx(m_ibvs.max_retreat_m, rel=1e-4)


def test_warm_start_does_not_change_the_steps(solver, problems_dir):
    # Joint and retreat rows become active in the first second of this run. Replaying its states, a
    # warm-started solve (previous solution, or previous active set for DAQP) reaches the same optimum as a
    # cold one: same objective and same image-space motion (the arm's null-space motion, weighted by the
    # damping only, is left to the backend's tolerance).
    problem = load_problem(problems_dir / "arms" / "panda-rotz.toml")
    traj = simulate(problem, make_controller("qp", solver=solver, warm_start=False), t_max=1.0)
    assert any(i["active"] for i in traj.step_info)
    warm = make_controller("qp", solver=solver, warm_start=True)
    cold = make_controller("qp", solver=solver, warm_start=False)
    warm.reset(problem)
    cold.reset(problem)
    # OSQP (first order) stops at eps 1e-6 on residuals, ProxQP at its own eps_abs (4e-5 relative seen here)
    rel = 1e-3 if solver.startswith("osqp") else 2e-4 if solver == "proxqp" else 1e-5
    for k in range(traj.steps):
        args = (traj.measured_pixels[k], traj.q[k], traj.depth[k])
        # the command sent before this step (the acceleration rows are relative to it)
        warm.last_command = cold.last_command = traj.qdot[k - 1] if k else np.zeros(problem.robot.nv)
        sw, sc = warm.ctx.observe(*args), cold.ctx.observe(*args)
        uw, uc = warm.compute(sw), cold.compute(sc)
        # OSQP and ProxQP stop up to ~1e-6 inside a bound the projection keeps 1e-6 inside: their active rows
        # there are a matter of the backend's tolerance
        assert warm.last_info.active == cold.last_info.active or solver in ("osqp", "osqp-native", "proxqp")

        def objective(u, st=sc):
            r = st.L @ st.J @ u + st.e
            return 0.5 * r @ r + 0.5 * cold.params["damping"] * u @ u

        assert objective(uw) == pytest.approx(objective(uc), rel=rel, abs=1e-10)
        Lw, Lc = sc.L @ sc.J @ uw, sc.L @ sc.J @ uc
        assert np.allclose(Lw, Lc, atol=1e-3 * np.abs(Lc).max() + 1e-9)


def _wrist_beyond_margin(problems_dir):
    """panda-wrist-limit with the wrist 0.045 rad beyond its 0.05 rad margin (inside the model's limit)."""
    p = load_problem(problems_dir / "arms" / "panda-wrist-limit.toml")
    q0 = p.q0.copy()
    q0[6] = p.robot.position_upper[6] - p.limits.joint_margin_rad + 0.045
    return p.with_overrides({"robot.q0": q0.tolist()})


@pytest.mark.slow
@pytest.mark.parametrize("name", ["qp", "mpc"])
def test_a_joint_beyond_its_margin_comes_back_and_the_run_converges(name, problems_dir):
    """The same recovery cap in the QP rows and the MPC's expressions (issue 9.3): neither fails."""
    p = _wrist_beyond_margin(problems_dir)
    traj, m = run(p, name)
    assert m.status == "converged", traj.message
    upper = p.robot.position_upper[6] - p.limits.joint_margin_rad
    assert traj.q[-1, 6] <= upper + 1e-9  # back inside the margin
    assert np.max(traj.q[:, 6]) <= p.q0[6] + 1e-12  # never further out than it started
    assert m.joint_limit_violation_rad == pytest.approx(0.045)  # the start's own excess, nothing more
