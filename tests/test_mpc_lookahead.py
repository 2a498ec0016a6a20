"""The MPC's look-ahead in seconds (horizon_s, lookahead_s), what its global models predict over it, and a
run that leaves a joint limit in time."""

from __future__ import annotations

import json

import numpy as np
import pinocchio as pin
import pytest

from conftest import PROBLEMS, free_rotation_problem
from vservo import load_problem, make_controller, simulate
from vservo.cli import main
from vservo.errors import ParameterError


def test_default_lookahead_is_one_second_in_as_many_stages() -> None:
    p = free_rotation_problem(0.3, 3.0)
    c = make_controller("mpc")
    c.reset(p)
    assert c.params["horizon"] == 10 and c.lookahead_s == pytest.approx(1.0, abs=1e-12)
    assert c.Tp == pytest.approx(0.1, abs=1e-12) and c.model.N == 10


@pytest.mark.parametrize("params, Tp, lookahead", [
    ({"horizon_s": 0.1}, 0.01, 0.1),  # N dt: one control period per stage (the former default)
    ({"horizon_s": 0.55, "horizon": 20}, 0.03, 0.6),  # 0.55 / (20 x 0.01) = 2.75 rounds to 3 periods
    ({"horizon_s": 2.0, "period_steps": 2}, 0.02, 0.2),  # period_steps > 0 wins over horizon_s
    ({"horizon_s": 0.02}, 0.01, 0.1),  # at least one control period per stage
])
def test_horizon_and_horizon_s_combine(params: dict, Tp: float, lookahead: float) -> None:
    c = make_controller("mpc", **params)
    c.reset(free_rotation_problem(0.3, 3.0))
    assert c.Tp == pytest.approx(Tp, abs=1e-12) and c.lookahead_s == pytest.approx(lookahead, abs=1e-12)


@pytest.mark.parametrize("params, key", [
    ({"horizon_s": 0.0}, "horizon_s"), ({"horizon_s": -1.0}, "horizon_s"), ({"horizon_s": 3.5}, "horizon_s"),
    ({"horizon_s": 1.0, "period_steps": 40}, "period_steps"),  # 10 x 40 x 0.01 = 4 s > t_max
])
def test_bad_horizon_names_the_key(params: dict, key: str) -> None:
    c = make_controller("mpc", **params)
    with pytest.raises(ParameterError, match=key) as info:
        c.reset(free_rotation_problem(0.3, 3.0))
    assert "sim.t_max" in str(info.value)


def test_cli_horizon_beyond_t_max_exits_2(capsys) -> None:
    problem = str(PROBLEMS / "seed" / "rotz-180.toml")
    assert main(["run", problem, "-c", "mpc", "--param", "horizon_s=1e3"]) == 2
    err = capsys.readouterr().err
    assert "horizon_s" in err and "sim.t_max" in err


def test_lookahead_is_reported_for_the_mpc_only(capsys) -> None:
    p = free_rotation_problem(0.3, 0.2)
    m = simulate(p, make_controller("mpc", horizon_s=0.2, rti=True)).metrics
    assert m.lookahead_s == pytest.approx(0.2, abs=1e-12)
    assert simulate(p, make_controller("ibvs")).metrics.lookahead_s is None
    fast = str(PROBLEMS / "visp" / "trans-x-pure.toml")  # converges in about 100 steps
    assert main(["run", fast, "-c", "ibvs", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["lookahead_s"] is None


def _rollout_free(p, xy0: np.ndarray, Z0: np.ndarray, U: np.ndarray, Tp: float) -> list[np.ndarray]:
    """The points' projections after each input held for Tp, the camera moved by pinocchio's SE(3) exponential."""
    Pc = np.column_stack([xy0 * Z0[:, None], Z0])
    out = []
    for u in U:
        M = pin.exp6(pin.Motion(Tp * u))
        Pc = (Pc - M.translation) @ M.rotation
        out.append((Pc[:, :2] / Pc[:, 2:3]).ravel())
    return out


def test_free_camera_prediction_is_the_se3_motion_over_the_whole_horizon() -> None:
    """The global model moves the camera in SE(3) and projects the points at every stage: over the 1 s
    look-ahead its pixels are those of the camera moved by the same inputs, not of a linearisation."""
    p = free_rotation_problem(2.5, 3.0)
    c = make_controller("mpc")
    c.reset(p)
    proj = p.camera.project(p.start_pose, p.target_points)
    state = c.ctx.observe(p.camera.to_pixels(proj.xy), p.q0, proj.depth)
    rng = np.random.default_rng(3)
    U = 0.3 * rng.standard_normal((c.model.N, 6))
    U[:, 5] += 2.0  # a fast turn about the optical axis: 2 rad over the horizon
    xy = c.predict(state, U).xy
    true = _rollout_free(p, state.xy, state.depth, U, c.Tp)
    err_px = max(np.max(np.abs(xy[k] - t)) for k, t in enumerate(true)) * p.camera.fx
    assert err_px < 1e-6
    lin = make_controller("mpc", model="local")  # the frozen interaction matrix drifts by many pixels
    lin.reset(p)
    xl = lin.predict(state, U).xy
    assert np.max(np.abs(xl[-1] - true[-1])) * p.camera.fx > 50.0


def test_arm_prediction_is_the_kinematic_motion_over_the_whole_horizon() -> None:
    p = load_problem(PROBLEMS / "bench" / "panda-bench.toml")
    c = make_controller("mpc")
    c.reset(p)
    q = p.q0
    proj = p.camera.project(p.robot.camera_pose(q), p.target_points)
    state = c.ctx.observe(p.camera.to_pixels(proj.xy), q, proj.depth)
    U = 0.1 * np.random.default_rng(4).standard_normal((c.model.N, p.robot.nv))
    xy = c.predict(state, U).xy
    qk = q.copy()
    for k in range(c.model.N):
        qk = p.robot.integrate(qk, U[k], c.Tp)
        true = p.camera.project(p.robot.camera_pose(qk), p.target_points).xy.ravel()
        assert np.max(np.abs(xy[k] - true)) * p.camera.fx < 1e-6
