"""A joint beyond its margin under the MPC's rate rows: the recovery bounds per stage (issue 9.3, 10)."""

from __future__ import annotations

import numpy as np
import pytest

from vservo.constraints import constraints_for
from vservo.constraints.joints import JointPositionLimit
from vservo.controllers import make_controller
from vservo.controllers.mpc.rates import InputRates
from vservo.problem import load_problem


@pytest.mark.parametrize("period", [1, 3])
@pytest.mark.parametrize("jerk", [np.inf, 40.0])
def test_the_extreme_sequences_keep_every_rate_row(period, jerk):
    dt, N = 0.01, 12
    acc = np.array([20.0, 5.0, np.inf])
    rates = InputRates(N, 3, dt, period * dt, acc, np.full(3, jerk), ["a", "b", "c"])
    u1, u2 = np.array([0.3, -0.1, 0.0]), np.array([0.25, -0.1, 0.0])
    lo, hi = rates.bounds(u1, u2)
    down, up = rates.extremes(u1, u2, np.array([1.0, 0.5, 2.0]))
    for seq, level in ((down, -1.0), (up, 1.0)):
        DU = rates.D @ seq.reshape(-1)
        assert np.all(DU <= hi + 1e-12) and np.all(DU >= lo - 1e-12)
        if np.isinf(jerk):
            assert seq[-1, 0] == pytest.approx(level)  # reached, and held
    if np.isinf(jerk):
        assert down[0, 0] == pytest.approx(0.3 - 20.0 * dt)  # as fast as the acceleration allows
        assert np.all(np.diff(down[:, 0]) <= 1e-12)  # monotone towards the level
    else:  # the jerk turns the last change round slowly: the first change stays within j dt² of the last one
        assert down[0, 0] - 0.3 == pytest.approx(0.05 - jerk * dt * dt)
        assert down[0, 2] == pytest.approx(-jerk * dt * dt)  # no acceleration limit: the jerk's alone
    if np.isinf(jerk):
        assert down[0, 2] == -2.0  # no limit at all: at once


def test_the_recovery_bounds_ramp_up_to_the_recovery_rate(problems_dir):
    """From rest the recovery bounds follow the most recovering ramp the acceleration and jerk rows allow (the
    plain-float recursion below: a·dt or j·dt·h at stage 1, then a·Tp and j·Tp·h per stage), capped at the
    recovery rate."""
    p = load_problem(problems_dir / "arms" / "panda-wrist-limit.toml")
    con = next(c for c in constraints_for(p) if isinstance(c, JointPositionLimit))
    c = make_controller("mpc")
    c.reset(p)
    C = c.stage_params()
    k = con.index.size
    rate = con.recovery_rate
    assert C.shape == (10, 2 * k) and c.Tp > p.sim.dt  # the default look-ahead: stages of several periods
    ceil, floor = C[:, :k], C[:, k:]
    level = np.where(np.isfinite(c.recovery_level), c.recovery_level, 1e20)
    zero = np.zeros(p.robot.nv)
    # (under the jerk a ramp may overshoot the level before it turns round: the bound stays at the rate)
    expect = np.minimum(rate[None, :], -_towards_one_by_one(c.rates, zero, zero, -level)[:, con.index])
    assert np.abs(ceil + expect).max() <= 1e-9 and np.abs(floor - expect).max() <= 1e-9, np.abs(ceil + expect).max()
    assert np.all(np.diff(expect, axis=0) >= 0) and np.all(expect <= rate[None, :] * (1 + 1e-12))
    assert np.allclose(expect[-1], rate)  # the horizon is long enough to reach the recovery rate
    assert np.all(expect[0] < 0.5 * rate)  # ... but not at once
    assert np.allclose(con.recovery_bounds(), np.concatenate([-rate, rate])[None, :])


def _towards_one_by_one(rates: InputRates, u1: np.ndarray, u2: np.ndarray, target: np.ndarray) -> np.ndarray:
    """The recursion of InputRates.extremes written per stage and component, in plain floats."""
    out = np.empty((rates.N, rates.nv))
    for j in range(rates.nv):
        u, d = float(u1[j]), float(u1[j] - u2[j])
        for k in range(rates.N):
            step = rates.dt if k == 0 else rates.Tp
            # the acceleration changes within the robot's period h (= dt here) or the stage, the shorter
            a, jm = rates._acc[j] * step, rates._jerk[j] * step * min(rates.h, step)
            change = min(max(target[j] - u, -a), a)
            change = min(max(change, d - jm), d + jm)
            change = min(max(change, -a), a)
            u, d = u + change, change
            out[k, j] = u
    return out


@pytest.mark.parametrize("period", [1, 2])
def test_the_batched_extremes_equal_the_recursion_one_component_at_a_time(period):
    rng = np.random.default_rng(3)
    acc, jerk = np.array([20.0, 5.0, np.inf, 8.0]), np.array([400.0, np.inf, 40.0, 1e4])
    rates = InputRates(9, 4, 0.01, period * 0.01, acc, jerk, ["a", "b", "c", "d"])
    for _ in range(20):
        u1, u2 = rng.normal(0, 0.3, 4), rng.normal(0, 0.3, 4)
        level = np.abs(rng.normal(0, 1.0, 4))
        down, up = rates.extremes(u1, u2, level)
        assert np.array_equal(down, _towards_one_by_one(rates, u1, u2, -level))
        assert np.array_equal(up, -_towards_one_by_one(rates, -u1, -u2, -level))


def test_implied_jerk_rows_are_left_out_of_the_hard_qp_only_where_the_acceleration_rows_imply_them():
    dt = 0.01
    acc, jerk = np.array([20.0, 20.0, np.inf]), np.array([4000.0, 2000.0, 10.0])  # 2·a·dt = 0.4 vs j·dt² 0.4, 0.2
    rates = InputRates(6, 3, dt, dt, acc, jerk, ["a", "b", "c"])
    kept = {n for n, need in zip(rates.names, rates.needed, strict=True) if need}
    assert all(n in kept for n in rates.names if n.startswith("acceleration"))
    assert "jerk[a]@1" in kept and "jerk[a]@2" not in kept  # the first one reads the commands sent
    assert {f"jerk[b]@{k}" for k in range(1, 7)} <= kept and {f"jerk[c]@{k}" for k in range(1, 7)} <= kept
    # Every sequence within the kept rows keeps the dropped ones too.
    rng = np.random.default_rng(0)
    u1, u2 = np.array([0.1, 0.0, 0.0]), np.array([0.05, 0.0, 0.0])
    lo, hi = rates.bounds(u1, u2)
    steps = np.clip(rng.normal(0, 1, (4000, 6)), -1, 1) * 20.0 * dt  # |Δu| <= a dt on component a
    U = np.zeros((4000, 6, 3))
    U[:, :, 0] = u1[0] + np.cumsum(steps, axis=1)
    DU = U.reshape(4000, -1) @ rates.D.T
    ok = np.all((DU[:, rates.needed] <= hi[rates.needed] + 1e-12) & (DU[:, rates.needed] >= lo[rates.needed] - 1e-12),
                axis=1)
    assert ok.sum() > 100
    assert np.all((DU[ok] <= hi + 1e-12) & (DU[ok] >= lo - 1e-12))


@pytest.mark.parametrize("feature", [None, np.array([1.0, 1.0, 0.0, 0.0, 1.0, 1.0])])
def test_the_block_gauss_newton_equals_the_dense_one(feature):
    from vservo.controllers.mpc.sqp import Weights, gauss_newton

    rng = np.random.default_rng(5)
    N, n2, nv = 6, 6, 4
    Js = rng.normal(size=(N, n2, nv))
    res = rng.normal(size=(N, n2))
    M = rng.normal(size=(n2, n2))
    w = Weights(0.3, M @ M.T, 0.0, feature)
    J = np.zeros((N * n2, N * nv))  # the condensed Jacobian: block (k, j) = Js[k] for j <= k
    for k in range(N):
        for j in range(k + 1):
            J[k * n2:(k + 1) * n2, j * nv:(j + 1) * nv] = Js[k]
    W = np.kron(np.eye(N), 0.3 * np.diag(np.ones(n2) if feature is None else feature))
    W[-n2:, -n2:] = w.terminal
    H, f = gauss_newton(Js, res, w)
    np.testing.assert_allclose(H, J.T @ W @ J, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(f, J.T @ W @ res.ravel(), rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("compile", [True, False])
def test_the_compiled_extremes_equal_the_numpy_recursion(compile):
    rng = np.random.default_rng(4)
    acc, jerk = np.array([20.0, 5.0, np.inf, 8.0]), np.array([400.0, np.inf, 40.0, 1e4])
    plain = InputRates(9, 4, 0.01, 0.02, acc, jerk, ["a", "b", "c", "d"])
    built = InputRates(9, 4, 0.01, 0.02, acc, jerk, ["a", "b", "c", "d"])
    built.build(compile)
    for _ in range(20):
        u1, u2, level = rng.normal(0, 0.3, 4), rng.normal(0, 0.3, 4), np.abs(rng.normal(0, 1.0, 4))
        for a, b in zip(built.extremes(u1, u2, level), plain.extremes(u1, u2, level), strict=True):
            assert np.array_equal(a, b)
