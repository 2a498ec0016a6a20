"""The QP backend layer: every installed backend through one test factory, typed failures, duals, slack."""

from __future__ import annotations

import numpy as np
import pytest

from vservo import qpsolve
from vservo.errors import SolverError

BACKENDS = qpsolve.available_backends()


def small_qp() -> qpsolve.QP:
    """min ½|x − (2, −3, 0.5)|² s.t. x0 + x1 in [−0.5, 0.5], x2 <= 0.2 (rows), |x| <= 1.5 (boxes).

    By hand: x = (1.5, −1.5, 0.2); the gradient there, (−0.5, 1.5, −0.3), is balanced by the upper box
    of x0 (multiplier 0.5), the lower box of x1 (−1.5) and the upper side of the second row (0.3); the
    first row (x0 + x1 = 0) is inactive."""
    H = np.eye(3)
    f = -np.array([2.0, -3.0, 0.5])
    A = np.array([[1.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    return qpsolve.QP(H, f, A, np.array([-0.5, -qpsolve.BIG]), np.array([0.5, 0.2]), np.full(3, -1.5),
                      np.full(3, 1.5))


@pytest.mark.parametrize("name", BACKENDS)
def test_every_backend_solves_the_same_qp(name):
    qp = small_qp()
    sol = qpsolve.make_backend(name).solve(qp)
    np.testing.assert_allclose(sol.x, [1.5, -1.5, 0.2], atol=1e-4)
    # KKT: H x + f + Aᵀ λ_rows + λ_box = 0 with the sign convention (> 0 upper, < 0 lower).
    if sol.has_duals:
        r = qp.H @ sol.x + qp.f + qp.A.T @ sol.lam_rows + sol.lam_box
        np.testing.assert_allclose(r, 0.0, atol=1e-3)
        box, rows = sol.active(1e-6)
        assert rows.tolist() == [0, 1] and box.tolist() == [1, -1, 0]


@pytest.mark.parametrize("name", BACKENDS)
def test_an_infeasible_qp_raises_a_typed_error(name):
    qp = small_qp()
    qp.lo[0], qp.hi[0] = 5.0, 6.0  # x0 + x1 >= 5 with |x| <= 1.5: infeasible
    with pytest.raises(SolverError) as err:
        qpsolve.make_backend(name).solve(qp)
    assert isinstance(err.value, qpsolve.QPInfeasible | qpsolve.QPFailed)
    if name.endswith("-native"):
        assert isinstance(err.value, qpsolve.QPInfeasible)


def test_a_backend_exception_never_leaks():
    class Exploding(qpsolve.Backend):
        name = "exploding"

        def _solve(self, qp):
            raise ZeroDivisionError("inside the backend")

    with pytest.raises(qpsolve.QPFailed, match="ZeroDivisionError: inside the backend") as err:
        Exploding().solve(small_qp())
    assert isinstance(err.value.__cause__, ZeroDivisionError)


def test_unknown_backends_say_how_to_install_them():
    if "quadprog" not in BACKENDS:
        with pytest.raises(qpsolve.UnknownBackend, match="not installed: install it with `pip install quadprog`"):
            qpsolve.make_backend("quadprog")
    with pytest.raises(qpsolve.UnknownBackend, match="not a QP backend vservo knows.*installed: .*daqp-native"):
        qpsolve.make_backend("no-such-solver")


def test_registered_backends_are_made_by_name():
    class Constant(qpsolve.Backend):
        name = "constant"

        def _solve(self, qp):
            return qpsolve.QPSolution(np.zeros(qp.f.size))

    qpsolve.register_backend("constant", lambda warm: Constant())
    try:
        assert "constant" in qpsolve.available_backends()
        assert np.array_equal(qpsolve.make_backend("constant").solve(small_qp()).x, np.zeros(3))
    finally:
        qpsolve.unregister_backend("constant")
    assert "constant" not in qpsolve.available_backends()


@pytest.mark.parametrize("name", [b for b in BACKENDS if b in ("daqp-native", "osqp-native", "proxqp")])
def test_the_slack_relaxes_a_soft_row_by_the_least_amount(name):
    """x0 + x1 in [5, 6] is soft (unit 2): with |x| <= 1.5 the best is x0 + x1 = 3, a slack of (5 − 3)/2 = 1."""
    qp = small_qp()
    qp.lo[0], qp.hi[0] = 5.0, 6.0
    relaxed = qpsolve.with_slack(qp, np.array([0, -1]), np.array([2.0, 1.0]), 1, weight=1e4)
    x = qpsolve.make_backend(name).solve(relaxed).x
    np.testing.assert_allclose(x[:2], [1.5, 1.5], atol=1e-3)
    assert x[3] == pytest.approx(1.0, abs=1e-3)
    assert x[2] <= 0.2 + 1e-6  # the hard row holds
