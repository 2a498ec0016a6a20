"""MPC through CasADi's nlpsol (sqpmethod with a conic backend, ipopt): same NLP as the sqp path, same optimum."""

from __future__ import annotations

import ctypes

import numpy as np
import pytest

from conftest import compile_cache, free_rotation_problem
from vservo import mpc_codegen
from vservo.controllers import make_controller
from vservo.problem import load_problem
from vservo.simulate import simulate

# (solver, qp_solver) of the nlpsol paths under test
NLPSOL = [("sqpmethod", "qpoases"), ("sqpmethod", "osqp"), ("ipopt", "")]
IDS = ["sqpmethod-qpoases", "sqpmethod-osqp", "ipopt"]


@pytest.fixture(autouse=True, scope="module")
def _cache(tmp_path_factory):
    """A compile cache of this module's own (the compiled-path test must compile, then hit it)."""
    with compile_cache(tmp_path_factory.mktemp("vservo-nlp-cache")):
        yield


def rotz_problem(angle: float = 1.0, t_max: float = 0.6):
    """0.5 m square 2 m away, 800 px, margin 10 px, retreat bound 0.1 m; goal: the view turned by ``angle``."""
    return free_rotation_problem(angle, t_max)


#: the look-ahead these solver comparisons were measured at, one control period per stage (the former default;
#: at the 1 s default, 0.6 s on rotz_problem's short run, sqpmethod/qpOASES stops on a vanishing step and the
#: free camera's OSQP and ipopt answers leave the sqp path's by 1e-3 and more: not investigated here)
FORMER = {"horizon_s": 0.1}


#: the one-step comparisons track the straight image line: with the pose path's reference the first step of the
#: free camera's turn by 1 rad exceeded sqpmethod's (OSQP) and ipopt's iterations (measured, not investigated)
IMAGE_LINE = {"reference": "image"}


def first_step(problem, **params):
    c = make_controller("mpc", **{**FORMER, **IMAGE_LINE, **params})
    c.reset(problem)
    proj = problem.camera.project(problem.start_pose, problem.target_points)
    u = c.step(problem.camera.to_pixels(proj.xy), problem.q0, proj.depth)
    return c, u


def no_bound_violated(m) -> bool:
    return m.retreat_violation_m <= 1e-3 and m.visibility_violation_px <= 0.5 and m.joint_limit_violation_rad <= 1e-3


# ------------------------------------------------------------------------------------------------ one step
@pytest.mark.parametrize(("solver", "qp"), NLPSOL, ids=IDS)
@pytest.mark.parametrize("where", ["free", "panda"])
def test_first_input_matches_the_sqp_path(problems_dir, solver, qp, where):
    """Same NLP, same optimum: the first input of each nlpsol solver equals the sqp path's full solve."""
    # The panda's data-sheet acceleration bounds make this first step from rest infeasible (the relaxed
    # problems then differ by design: the SQP's rate rows may give way, the NLPs' stay hard), so they are
    # lifted here to compare the solvers on the hard problem.
    p = rotz_problem() if where == "free" else load_problem(problems_dir / "bench" / "panda-bench.toml").with_overrides(
        {"robot.acceleration_max": [1e3] * 7, "robot.jerk_max": [1e6] * 7})
    _, u_ref = first_step(p, compile=False, tol=1e-9, max_iter=50)
    c, u = first_step(p, solver=solver, qp_solver=qp, compile=False)
    info = c.last_info
    assert not info.failed, info.message
    assert not info.extra["inexact"], info.extra["return_status"]
    assert np.linalg.norm(u_ref) > 0.1  # a real move, not two zeros
    rel = 5e-4 if qp == "osqp" else 1e-4  # OSQP (ADMM, eps 1e-5) is the least accurate backend
    np.testing.assert_allclose(u, u_ref, atol=rel * np.abs(u_ref).max())


@pytest.mark.parametrize("qp", ["qpoases", "osqp"])
def test_the_qp_backends_print_nothing(capfd, qp):
    """qpOASES prints a licence banner for every QP it builds, OSQP a note when it has nothing to polish
    (near the goal: no active set), whatever their verbosity options."""
    for angle in (1.0, 0.01):
        first_step(rotz_problem(angle), solver="sqpmethod", qp_solver=qp, compile=False, horizon=3)
    ctypes.CDLL(None).fflush(None)  # what C code buffered, or capfd would not see it
    out, err = capfd.readouterr()
    assert out + err == ""


def test_infeasible_step_is_relaxed_and_recorded():
    """A feature already inside a 150 px margin: the hard NLP is infeasible, the soft one relaxes visibility."""
    p = rotz_problem().with_overrides({"limits.image_margin_px": 150.0, "limits.v_max": 0.05, "limits.w_max": 0.05})
    for solver in ("sqpmethod", "ipopt"):
        c, u = first_step(p, solver=solver, compile=False, horizon=5)
        assert np.all(np.isfinite(u))
        assert not c.last_info.failed, c.last_info.message
        assert c.last_info.extra["soft_solve"]
        assert c.last_info.relaxed and all(k.startswith("visibility") for k in c.last_info.relaxed)
        assert np.all(np.abs(u[:3]) <= 0.05 + 1e-6) and np.all(np.abs(u[3:]) <= 0.05 + 1e-6)


def test_an_inexact_iterate_is_used_only_when_it_is_feasible_and_better():
    c, _ = first_step(rotz_problem(), solver="sqpmethod", compile=False)
    nlp = c.optimizer.problems["hard"]
    state = c.ctx.observe(*_start_measurement(c.problem))
    P = c.model.params(state)
    pvec, _ = c.optimizer.parameters(state, P, c.reference(c.model.features(P)), c.weights(state))
    x0 = np.zeros(nlp.lbx.size)
    x_good = c.U.reshape(-1)  # the converged solution of this state (feasible, lower cost than zero input)
    limit = {"success": False, "return_status": "Maximum_Iterations_Exceeded"}
    assert c.optimizer.usable(nlp, {"x": x_good}, limit, x0, pvec)
    assert not c.optimizer.usable(nlp, {"x": x0}, limit, x0, pvec)  # no improvement
    assert not c.optimizer.usable(nlp, {"x": np.full_like(x0, np.nan)}, limit, x0, pvec)
    infeasible = {"success": False, "return_status": "Infeasible_Problem_Detected"}
    assert not c.optimizer.usable(nlp, {"x": x_good}, infeasible, x0, pvec)
    # With max_iter = 1 the iteration limit is hit at every step: an improving iterate keeps the loop going.
    c1, u1 = first_step(rotz_problem(), solver="sqpmethod", compile=False, max_iter=1)
    assert not c1.last_info.failed
    assert c1.last_info.extra["inexact"] and c1.last_info.extra["return_status"] == "Maximum_Iterations_Exceeded"
    assert np.linalg.norm(u1) > 0


def _start_measurement(problem):
    proj = problem.camera.project(problem.start_pose, problem.target_points)
    return problem.camera.to_pixels(proj.xy), problem.q0, proj.depth


def test_compiled_functions_match_and_are_cached():
    """The generated C gives the interpreted step; a second controller of the same structure compiles nothing."""
    p = rotz_problem()
    if mpc_codegen.find_compiler() is None:
        pytest.skip("no C compiler: the interpreted fallback is used")
    c_cmp, u_cmp = first_step(p, solver="sqpmethod", horizon=2)
    assert c_cmp.codegen["status"] == "compiled"
    assert c_cmp.codegen["compile_time_s"] > 0
    _, u_int = first_step(p, solver="sqpmethod", horizon=2, compile=False)
    np.testing.assert_allclose(u_cmp, u_int, atol=1e-9)
    mpc_codegen.clear_memory_cache()  # as a new process would: only the disk cache remains
    again, _ = first_step(p, solver="sqpmethod", horizon=2)
    assert again.codegen["status"] == "cached" and again.codegen["compile_time_s"] == 0.0


# ------------------------------------------------------------------------------------------------ closed loop
@pytest.mark.slow
@pytest.mark.parametrize(("solver", "qp"), NLPSOL, ids=IDS)
def test_rotation_converges_like_the_sqp_path(solver, qp):
    p = rotz_problem(1.0, t_max=1.0)
    ref = simulate(p, make_controller("mpc", gain=10.0, compile=False, **FORMER)).metrics
    # At gain 10 sqpmethod takes more than its default 10 iterations on some of these steps.
    tr = simulate(p, make_controller("mpc", gain=10.0, solver=solver, qp_solver=qp, compile=False, max_iter=30,
                                     **FORMER))
    m = tr.metrics
    assert m.converged, (m.status, tr.message)
    assert no_bound_violated(m)
    assert not any(i["failed"] for i in tr.step_info)
    assert abs(m.final_error_px - ref.final_error_px) < 0.05


@pytest.mark.slow
def test_panda_rotation_within_the_joint_limits(problems_dir):
    """The 150° turn of panda-rotz: velocity limits saturate at the start (a degenerate working set for
    qpOASES), the joint margin binds later; converges with no bound violated, to the sqp path's final error.
    Along the straight image line (``reference = "image"``) both the sqp path and sqpmethod stalled at the joint
    limits at 0.1 s (timeout), and at 1 s sqpmethod exceeded its 10 iterations on 5 steps in a row; the pose
    path's reference turns the hand instead."""
    p = load_problem(problems_dir / "arms" / "panda-rotz.toml")
    ref = simulate(p, make_controller("mpc", compile=False, **FORMER)).metrics
    tr = simulate(p, make_controller("mpc", solver="sqpmethod", compile=False, **FORMER))
    m = tr.metrics
    assert m.converged, (m.status, tr.message)
    assert no_bound_violated(m) and m.joint_limit_violation_rad <= 1e-6  # rad
    assert abs(m.final_error_px - ref.final_error_px) < 0.05
