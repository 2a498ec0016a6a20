"""The MPC under the robot's limits: Δu and jerk bounds over the horizon, latency compensation."""

from __future__ import annotations

import numpy as np
import pytest

from test_gain import small_motion
from vservo.controllers import make_controller
from vservo.problem import load_problem
from vservo.simulate import simulate


@pytest.mark.parametrize("horizon_s", [0.1, 1.0])
def test_input_changes_stay_within_the_acceleration_and_jerk_limits(problems_dir, horizon_s):
    """panda-bench from rest: every command sent, and every stage of the plan, within a·dt (a·Tp) and j·dt².
    With one control period per stage (0.1 s) the acceleration bound is what limits the start; over the 1 s
    default the plan starts more gently (measured: 90 % of a·dt), so only the bounds are checked there."""
    p = load_problem(problems_dir / "bench" / "panda-bench.toml").with_overrides({"plant.actuator": "ideal"})
    lim = p.actuator_limits
    assert np.all(np.isfinite(lim.acceleration)) and np.all(np.isfinite(lim.jerk))
    line: dict = {}
    if horizon_s == 0.1:
        # along the straight image line, with the hand's speeds out of play, the start is as fast as the bound lets
        # it be: the pose path's reference is slowed to the hand's Cartesian limits, and the final projection lets
        # the hand's speed rise only as fast as the jerk can stop it at them (feasible.cartesian_ceiling)
        p = p.with_overrides({"robot.cartesian_velocity_max": [1e3, 1e3]})
        line = {"reference": "image"}
    c = make_controller("mpc", rti=True, horizon_s=horizon_s, **line)
    tr = simulate(p, c, t_max=0.3)
    assert not any(i["failed"] for i in tr.step_info)
    dt = p.sim.dt
    u = np.vstack([np.zeros((2, p.robot.nv)), tr.qdot])  # from rest
    du = np.diff(u, axis=0)
    assert np.all(np.abs(du) <= lim.acceleration * dt * (1 + 1e-6) + 1e-9)
    if horizon_s == 0.1:
        assert np.max(np.abs(du) / (lim.acceleration * dt)) > 0.99  # the bound is what limits the start
    assert np.all(np.abs(np.diff(du, axis=0)) <= lim.jerk * dt * dt * (1 + 1e-6) + 1e-9)
    plan = np.abs(np.diff(c.U, axis=0))  # the horizon's own changes, over one prediction period each
    assert np.all(plan <= lim.acceleration * c.Tp * (1 + 1e-6) + 1e-9)


def delayed_loop(controller, d: int, lam_dt: float, steps: int = 60) -> np.ndarray:
    """A free camera whose images reach the controller d periods late (30 Hz); the largest pixel error per step."""
    p = small_motion({"xyz": [0.05, -0.03, -1.0], "rpy": [0.0, 0.0, 0.0]}, "trans").with_overrides(
        {"plant.latency_steps": d, "sim.dt": 1 / 30})
    controller.params["gain"] = lam_dt / p.sim.dt
    controller.reset(p)
    q, images, errors = p.q0.copy(), [], []
    for k in range(steps):
        proj = p.camera.project(p.robot.camera_pose(q), p.target_points)
        px = p.camera.to_pixels(proj.xy)
        images.append((px, proj.depth))
        errors.append(np.abs(px - p.goal_pixels).max())
        seen = images[max(0, k - d)]
        q = p.robot.integrate(q, controller.step(seen[0], q, seen[1]), p.sim.dt)
    return np.array(errors)


@pytest.mark.parametrize(("d", "lam_dt"), [(2, 1.2), (3, 0.8)])
def test_latency_compensation_converges_beyond_the_classic_bound(d, lam_dt):
    """e_(k+1) = e_k − λ dt e_(k−d) is unstable beyond 2 sin(π / (2(2d+1))) (0.618 for d = 2, 0.445 for d = 3):
    ibvs diverges there, and so does the MPC without compensation (its per-step factor 1 − exp(−λ dt) is
    beyond the bound too); predicting over the delay from the commands sent, the MPC converges."""
    ibvs = delayed_loop(make_controller("ibvs"), d, lam_dt)
    assert np.nanmax(ibvs) > 10 * ibvs[0]  # (NaN: a feature went behind the camera)
    # one control period per stage, so that the MPC's first command is the gain's (under move blocking the
    # first input is held for a whole block and the command is gentler: 1 - exp(-λ Tp) over Tp)
    one = {"period_steps": 1}
    blind = delayed_loop(make_controller("mpc", latency_compensation=False, **one), d, lam_dt)
    assert not blind[-1] < 0.5  # (NaN: diverged)
    mpc = delayed_loop(make_controller("mpc", **one), d, lam_dt)
    assert mpc[-1] < 1e-3 and mpc.max() <= mpc[0] * (1 + 1e-6)
