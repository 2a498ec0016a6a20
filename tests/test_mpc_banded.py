"""The condensed QP through its banded Hessian (qp_form="banded"): the factorisation, the dual active set
against DAQP, and the MPC's commands against the dense route (issue 14)."""

from __future__ import annotations

from ctypes import c_int

import numpy as np
import pytest

from vservo.bench import DEFAULT_BENCH_PROBLEM, record_states
from vservo.controllers import make_controller
from vservo.controllers.mpc import sqp
from vservo.controllers.mpc.banded import BandedHessian, StructuredFallback, solve_dual_active_set
from vservo.errors import ParameterError
from vservo.problem import load_problem
from vservo.qpsolve import QP, QPInfeasible


def _stage_blocks(rng: np.random.Generator, N: int, nv: int) -> np.ndarray:
    """PSD blocks of rank 2, as a few features' Gauss–Newton blocks are."""
    return np.array([M @ M.T for M in rng.normal(size=(N, nv, 2))])


def _dense(Hk: np.ndarray, r: float) -> np.ndarray:
    N, nv, _ = Hk.shape
    C = np.kron(np.tril(np.ones((N, N))), np.eye(nv))  # the cumulative sum over the stages
    return sum(C[k * nv:(k + 1) * nv].T @ Hk[k] @ C[k * nv:(k + 1) * nv] for k in range(N)) + r * np.eye(N * nv)


@pytest.mark.parametrize("N", [1, 2, 7])
def test_the_banded_solve_equals_the_dense_one(N):
    rng = np.random.default_rng(N)
    nv = 3
    Hk = _stage_blocks(rng, N, nv)
    H = BandedHessian(Hk, 0.05)
    B = rng.normal(size=(N * nv, 4))
    np.testing.assert_allclose(H.solve(B), np.linalg.solve(_dense(Hk, 0.05), B), rtol=1e-9, atol=1e-10)
    np.testing.assert_allclose(H.solve(B[:, 0]), np.linalg.solve(_dense(Hk, 0.05), B[:, 0]), rtol=1e-9, atol=1e-10)


def test_a_singular_hessian_hands_over():
    with pytest.raises(StructuredFallback):
        BandedHessian(np.zeros((3, 2, 2)), 0.0)


def _daqp(qp: QP, H: np.ndarray) -> tuple[np.ndarray, int, np.ndarray]:
    import daqp

    ws = np.zeros(qp.f.size + qp.lo.size, dtype=c_int)
    x, _, exitflag, info = daqp.solve(H, qp.f, qp.A, np.concatenate([qp.ub, qp.hi]), np.concatenate([qp.lb, qp.lo]),
                                      ws)
    return np.asarray(x), exitflag, np.asarray(info["lam"])


def test_the_dual_active_set_agrees_with_daqp_on_random_qps():
    rng = np.random.default_rng(0)
    N, nv = 8, 3
    n = N * nv
    solved = infeasible = 0
    for trial in range(200):
        Hk = _stage_blocks(rng, N, nv)
        Hd = _dense(Hk, 0.05)
        m = int(rng.integers(0, 30))
        A = rng.normal(size=(m, n))
        lo, hi = -np.abs(rng.normal(size=m)), np.abs(rng.normal(size=m))
        if trial % 5 == 0:  # narrow rows away from zero: often infeasible together
            lo = rng.normal(size=m)
            hi = lo + 0.01 * np.abs(rng.normal(size=m))
        lo[rng.random(m) < 0.3] = -1e20  # one-sided rows
        qp = QP(np.zeros((0, 0)), 3 * rng.normal(size=n), A, lo, hi, -2 * np.abs(rng.normal(size=n)),
                2 * np.abs(rng.normal(size=n)))
        x_ref, flag, lam_ref = _daqp(qp, Hd)
        try:
            sol = solve_dual_active_set(qp, BandedHessian(Hk, 0.05), max_iter=1000, max_active=1000)
        except QPInfeasible:
            assert flag < 1, f"trial {trial}: DAQP solved a QP called infeasible"
            infeasible += 1
            continue
        assert flag >= 1, f"trial {trial}: a solution of a QP DAQP calls infeasible"
        np.testing.assert_allclose(sol.x, x_ref, atol=1e-8)
        box, rows = sol.active(1e-9)
        ref_box, ref_rows = np.sign(lam_ref[:n]) * (np.abs(lam_ref[:n]) > 1e-9), \
            np.sign(lam_ref[n:]) * (np.abs(lam_ref[n:]) > 1e-9)
        assert np.array_equal(box, ref_box) and np.array_equal(rows, ref_rows)
        solved += 1
    assert solved > 100 and infeasible >= 5


def test_a_warm_start_from_any_guess_reaches_daqp_s_solution():
    """The dual method started from a guessed active set (banded.active_constraints of a solution, that set
    perturbed, or constraints never active) ends at the solution DAQP finds, and from the solution's own active
    set it needs no iteration beyond the start."""
    from vservo.controllers.mpc.banded import active_constraints

    rng = np.random.default_rng(5)
    N, nv = 8, 3
    n = N * nv
    checked = 0
    for _trial in range(120):
        Hk = _stage_blocks(rng, N, nv)
        m = int(rng.integers(5, 30))
        A = rng.normal(size=(m, n))
        lo, hi = -np.abs(rng.normal(size=m)), np.abs(rng.normal(size=m))
        qp = QP(np.zeros((0, 0)), 3 * rng.normal(size=n), A, lo, hi, -2 * np.abs(rng.normal(size=n)),
                2 * np.abs(rng.normal(size=n)))
        H = BandedHessian(Hk, 0.05)
        x_ref, flag, _ = _daqp(qp, _dense(Hk, 0.05))
        if flag < 1:
            continue
        cold = solve_dual_active_set(qp, H, max_iter=1000, max_active=1000)
        exact = active_constraints(cold)
        wrong = [(0, int(i), int(rng.choice([-1, 1]))) for i in rng.choice(m, 4, replace=False)] \
            + [(1, int(i), -1) for i in rng.choice(n, 3, replace=False)]
        for guess in (exact, exact[: len(exact) // 2] + wrong, wrong):
            sol = solve_dual_active_set(qp, H, max_iter=1000, max_active=1000, warm=guess)
            np.testing.assert_allclose(sol.x, x_ref, atol=1e-8)
        if exact:  # no iteration at all from the solution's own active set
            np.testing.assert_allclose(solve_dual_active_set(qp, H, max_iter=0, warm=exact).x, x_ref, atol=1e-8)
            checked += 1
    assert checked > 50


def test_a_warm_guess_with_dependent_normals_starts_cold():
    rng = np.random.default_rng(2)
    Hk = _stage_blocks(rng, 4, 2)
    A = np.vstack([np.eye(8)[0], np.eye(8)[0]])  # the same row twice
    qp = QP(np.zeros((0, 0)), np.full(8, 5.0), A, np.full(2, -0.1), np.full(2, 0.1), np.full(8, -1.0),
            np.full(8, 1.0))
    H = BandedHessian(Hk, 0.1)
    cold = solve_dual_active_set(qp, H)
    warm = solve_dual_active_set(qp, H, warm=[(0, 0, 1), (0, 1, 1)])
    np.testing.assert_allclose(warm.x, cold.x, atol=1e-10)


def test_the_active_set_cap_hands_over():
    rng = np.random.default_rng(1)
    Hk = _stage_blocks(rng, 4, 2)
    qp = QP(np.zeros((0, 0)), np.full(8, 5.0), np.zeros((0, 8)), np.zeros(0), np.zeros(0), np.full(8, -0.1),
            np.full(8, 0.1))  # every box is met: 8 active constraints
    assert solve_dual_active_set(qp, BandedHessian(Hk, 0.1)).active()[0].tolist() == [-1] * 8
    with pytest.raises(StructuredFallback):
        solve_dual_active_set(qp, BandedHessian(Hk, 0.1), max_active=3)


@pytest.fixture(scope="module")
def bench_states():
    problem = load_problem(DEFAULT_BENCH_PROBLEM)
    return problem, record_states(problem, 40)


def _commands(problem, states, **params) -> tuple[np.ndarray, object]:
    c = make_controller("mpc", horizon=12, **params)
    c.reset(problem)
    return np.array([c.step(px, q, d) for px, q, d in states]), c


@pytest.mark.parametrize("rti", [False, True])
def test_the_banded_route_gives_the_dense_routes_commands(bench_states, rti):
    problem, states = bench_states
    dense, _ = _commands(problem, states, rti=rti, qp_form="condensed")
    band, c = _commands(problem, states, rti=rti)
    np.testing.assert_allclose(band, dense, atol=1e-7)
    assert c.optimizer.banded


@pytest.fixture(scope="module")
def free_turn_states():
    """A free-camera turn at the image border of the constrained suite (its limits), states 1-1.4 s of the MPC's own
    run: there its QPs have active rows (before, accelerating from rest, more than the banded route takes on)."""
    from vservo.suites import load_suite

    problem = next(p for p in load_suite("constrained") if p.name == "free-border-turn-100")
    return problem, record_states(problem, 140, "mpc")[100:]


@pytest.mark.parametrize("rti", [False, True])
def test_the_free_camera_in_its_chart_takes_the_banded_route(free_turn_states, rti, monkeypatch):
    """free_inputs = "chart" (the default) gives the free camera an arm's stage form: the banded route solves most
    of its QPs and gives the condensed route's commands."""
    problem, states = free_turn_states
    dense, _ = _commands(problem, states, rti=rti, qp_form="condensed")
    solved: list[bool] = []  # per banded solve: whether a constraint was active at its solution

    def counting(*args, **kwargs):
        out = solve_dual_active_set(*args, **kwargs)
        solved.append(bool(np.any(out.lam_rows) or np.any(out.lam_box)))
        return out

    monkeypatch.setattr(sqp, "solve_dual_active_set", counting)
    band, c = _commands(problem, states, rti=rti)
    assert c.params["free_inputs"] == "chart" and c.optimizer.banded
    assert len(solved) > len(states) / 2 and sum(solved) > 5
    np.testing.assert_allclose(band, dense, atol=1e-6)


def test_the_chart_and_the_chained_twists_agree_from_a_zero_warm_start(free_turn_states):
    """At U = 0 both parametrisations have the same linearisation (stage k's points are the points now, and
    d Exp(q) at q = 0 is the twist's), so a fresh controller's first real-time iteration commands the same twist."""
    problem, states = free_turn_states
    first = {fi: _commands(problem, states[:1], rti=True, qp_form="condensed", free_inputs=fi)[0][0]
             for fi in ("chart", "twists")}
    np.testing.assert_allclose(first["chart"], first["twists"], atol=1e-9)
    assert np.abs(first["chart"]).max() > 1e-3


def test_a_hand_over_falls_back_to_the_dense_backend(bench_states, monkeypatch):
    problem, states = bench_states
    dense, _ = _commands(problem, states[:10], qp_form="condensed")

    def refuse(qp, H, *args, **kwargs):
        raise StructuredFallback("refused by the test")

    monkeypatch.setattr(sqp, "solve_dual_active_set", refuse)
    band, c = _commands(problem, states[:10])
    np.testing.assert_allclose(band, dense, atol=1e-9)
    assert c.optimizer.banded_fallbacks >= 10


def test_banded_is_the_default_and_a_bad_form_is_refused():
    c = make_controller("mpc")
    c.reset(load_problem(DEFAULT_BENCH_PROBLEM))
    assert c.params["qp_form"] == "banded" and c.optimizer.banded
    with pytest.raises(ParameterError, match="qp_form"):
        make_controller("mpc", qp_form="tridiagonal")




def test_the_rows_kept_in_stage_form_equal_the_damped_dense_ones(bench_states):
    from vservo.controllers.mpc.banded import CondensedRows

    problem, states = bench_states
    c = make_controller("mpc", horizon=6)
    c.reset(problem)
    px, q, d = states[3]
    c.step(px, q, d)
    model, damper = c.model, c.optimizer.damper
    assert damper is not None  # the bench problem has acceleration limits: its soft rows are damped
    U = np.random.default_rng(2).normal(0, 0.1, (6, problem.robot.nv))
    P = model.params(c.ctx.observe(px, q, d))
    pred = model.evaluate(U, P)
    lin = model.linearise(U, P)
    extra = np.random.default_rng(3).normal(size=(5, U.size))
    for dmp, (g_ref, J_ref) in (((damper.tau, damper.cols), damper.apply(pred.g, pred.Jg)),
                                (None, (pred.g, pred.Jg))):
        rows = CondensedRows(lin.g, model.Tp * lin.Cg, lin.Dg, dmp, extra)
        np.testing.assert_allclose(rows.g, g_ref, rtol=1e-12, atol=1e-12)
        out = np.full_like(J_ref, np.nan)
        np.testing.assert_allclose(rows.dense(out), J_ref, rtol=1e-12, atol=1e-12)
        full = np.vstack([J_ref, extra])
        x = np.random.default_rng(4).normal(size=U.size)
        np.testing.assert_allclose(rows.matvec(x), full @ x, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(rows.norms(), np.linalg.norm(full, axis=1), rtol=1e-10)
        for i in (0, 7, 15, 30, 38, 135, full.shape[0] - 7, full.shape[0] - 1):  # 15, 38, 135: damped rows
            np.testing.assert_allclose(rows.row(i), full[i], rtol=1e-12, atol=1e-12)
        picked = np.array([0, 7, 15, 30, 38, 135, full.shape[0] - 7, full.shape[0] - 1])
        np.testing.assert_allclose(rows.rows(picked), full[picked], rtol=1e-12, atol=1e-12)  # the warm start's
        np.testing.assert_allclose(rows.rows(np.arange(full.shape[0])), full, rtol=1e-12, atol=1e-12)


def test_after_a_hand_over_the_warm_start_rests(problems_dir, monkeypatch):
    """Along the image line at N = 40 every QP has some 40 active rows: the banded route takes them only
    warm-started. Where it hands over, it is not tried again for sqp.WARM_COOLDOWN QPs (each try would cost a
    failed solve before the dense one)."""
    problem = load_problem(problems_dir / "seed" / "rotz-90.toml")
    params = {"reference": "image", "horizon": 40, "rti": True}
    states = record_states(problem, 30, "mpc", params)
    tries: list[int] = []

    def refuse(qp, H, *args, **kwargs):
        tries.append(1)
        raise StructuredFallback("refused by the test")

    monkeypatch.setattr(sqp, "solve_dual_active_set", refuse)
    c = make_controller("mpc", **params)
    c.reset(problem)
    for px, q, d in states:
        c.step(px, q, d)
    assert c.optimizer._last_active > sqp.BANDED_ACTIVE_LIMIT  # the premise: many active rows
    assert 1 <= len(tries) <= 1 + len(states) // sqp.WARM_COOLDOWN + 1
