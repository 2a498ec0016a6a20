"""The MPC keeps the soft image-margin and retreat bounds under the standard suite's acceleration limits."""

from __future__ import annotations

import numpy as np
import pytest

from vservo.controllers import make_controller
from vservo.controllers.mpc.damper import SoftDamper
from vservo.metrics import MARGIN_TOL_PX, RETREAT_TOL_M
from vservo.problem import load_problem, read_toml
from vservo.simulate import simulate
from vservo.suites import overrides_for


def standard(problems_dir, rel: str):
    """The problem file ``rel`` under the standard suite's physical limits (clip actuator, free-camera limits)."""
    path = problems_dir / rel
    return load_problem(path, overrides_for("standard", read_toml(path)))


def test_the_damper_combines_consecutive_stages_of_the_soft_rows_only():
    """Row k >= 1 of a damped column is (1 + τ) g_k − τ g_{k-1}, its Jacobian alike; the others are untouched."""
    rng = np.random.default_rng(0)
    N, m, tau = 4, 3, 5.0
    g, J = rng.normal(size=N * m), rng.normal(size=(N * m, 7))
    d = SoftDamper(N, m, np.array([False, True, True]), tau)
    g2, J2 = d.apply(g, J)
    G, G2 = g.reshape(N, m), g2.reshape(N, m)
    assert np.array_equal(G2[:, 0], G[:, 0]) and np.array_equal(G2[0], G[0])
    assert np.allclose(G2[1:, 1:], (1 + tau) * G[1:, 1:] - tau * G[:-1, 1:])
    Jr, J2r = J.reshape(N, m, 7), J2.reshape(N, m, 7)
    assert np.allclose(J2r[1:, 2], (1 + tau) * Jr[1:, 2] - tau * Jr[:-1, 2])
    assert np.array_equal(J2r[:, 0], Jr[:, 0])
    # Towards an upper bound b from within it, the damped rows allow the room to shrink by τ/(1+τ) per stage.
    b, room = 1.0, 0.5
    rows = [b - room]
    for _ in range(N - 1):
        rows.append((b + tau * rows[-1]) / (1 + tau))  # the damped row met with equality
    assert np.allclose(np.diff(b - np.array(rows)) / (b - np.array(rows[:-1])), -1 / (1 + tau))


@pytest.mark.slow
@pytest.mark.parametrize("rel", ["seed/rotz-90.toml", "rvc/rotz-2rad.toml"])
def test_mpc_keeps_the_retreat_and_margin_bounds_under_acceleration_limits(problems_dir, rel):
    """Free-camera rotations about the optical axis, 0.5 m/s, 1.5 rad/s, 2 m/s², 6 rad/s²: the horizon (0.1 s) is
    shorter than stopping a 1.5 rad/s rotation takes (0.25 s), and without the damper the mpc overran the
    retreat bound by 3–5 mm; with it the run converges within the metrics' tolerances."""
    p = standard(problems_dir, rel)
    assert np.all(np.isfinite(p.actuator_limits.acceleration))
    m = simulate(p, make_controller("mpc")).metrics
    assert m.retreat_violation_m <= RETREAT_TOL_M
    assert m.visibility_violation_px <= MARGIN_TOL_PX
    assert m.converged


@pytest.mark.slow
def test_without_the_damper_the_retreat_bound_gives_way(problems_dir):
    """damper_time_s = 0 (the plain stage rows) on rotz-90 along the straight image line: at the former 0.1 s
    look-ahead, shorter than braking takes, the bound is overrun beyond the tolerance; at the 1 s look-ahead
    too, now that stage 1's image rows hold after the executed control period (1.8 mm measured): nothing then
    limits how fast that period approaches the bound. With the default damper it holds."""
    p = standard(problems_dir, "seed/rotz-90.toml")
    line = {"reference": "image"}  # the straight image line retreats; the pose path turns in place
    m = simulate(p, make_controller("mpc", damper_time_s=0.0, horizon_s=0.1, **line)).metrics
    assert m.retreat_violation_m > RETREAT_TOL_M
    m = simulate(p, make_controller("mpc", damper_time_s=0.0, **line)).metrics
    assert m.retreat_violation_m > RETREAT_TOL_M
    m = simulate(p, make_controller("mpc", **line)).metrics
    assert m.retreat_violation_m <= RETREAT_TOL_M


def test_the_damper_matrix_is_the_same_combination():
    """The sparse form's matrix (N m, N m) gives what ``apply`` does."""
    rng = np.random.default_rng(1)
    N, m = 5, 4
    d = SoftDamper(N, m, np.array([True, False, True, False]), 3.0)
    g, J = rng.normal(size=N * m), rng.normal(size=(N * m, 2))
    T = d.matrix()
    assert np.allclose(T @ g, d.apply(g, J)[0]) and np.allclose(T @ J, d.apply(g, J)[1])
