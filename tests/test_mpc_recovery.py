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
    p = load_problem(problems_dir / "arms" / "panda-wrist-limit.toml")
    con = next(c for c in constraints_for(p) if isinstance(c, JointPositionLimit))
    c = make_controller("mpc")
    c.reset(p)
    C = c.stage_params()
    k = con.index.size
    rate = con.recovery_rate
    assert C.shape == (10, 2 * k)
    ceil, floor = C[:, :k], C[:, k:]
    a = p.actuator_limits.acceleration[con.index]
    # from rest: stage 1 may ask for no more than a·dt, then a·dt more per stage, capped at the recovery rate
    expect = np.minimum(rate[None, :], a[None, :] * p.sim.dt * np.arange(1, 11)[:, None])
    assert np.allclose(ceil, -expect) and np.allclose(floor, expect)
    assert np.allclose(con.recovery_bounds(), np.concatenate([-rate, rate])[None, :])
