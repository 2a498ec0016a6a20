"""The MPC's look-ahead in seconds (horizon_s, lookahead_s), what its global models predict over it, and a
run that leaves a joint limit in time."""

from __future__ import annotations

import json
from pathlib import Path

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
    ({"horizon_s": 0.55, "horizon": 20}, 0.03, 0.6),  # 0.55 / (20 x 0.01) = 2.75: 3 periods (at least 0.55 s)
    ({"horizon_s": 0.5, "horizon": 20}, 0.03, 0.6),  # 2.5 periods: 3, never less than horizon_s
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


def test_the_default_lookahead_is_shortened_to_a_shorter_run() -> None:
    """A problem of 0.6 s: the default 1 s becomes 0.6 s (6 periods per stage); a horizon_s given is checked."""
    c = make_controller("mpc")
    c.reset(free_rotation_problem(0.3, 0.6))
    assert c.Tp == pytest.approx(0.06, abs=1e-12) and c.lookahead_s == pytest.approx(0.6, abs=1e-12)
    with pytest.raises(ParameterError, match="horizon_s"):
        make_controller("mpc", horizon_s=1.0).reset(free_rotation_problem(0.3, 0.6))


def test_a_stage_length_rounded_past_t_max_is_rounded_down() -> None:
    """horizon_s = t_max = 0.35 s over 10 stages: 3.5 periods round up to 4 (0.4 s > t_max), so 3 (0.3 s)."""
    c = make_controller("mpc", horizon_s=0.35)
    c.reset(free_rotation_problem(0.3, 0.35))
    assert c.Tp == pytest.approx(0.03, abs=1e-12) and c.lookahead_s <= 0.35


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


def _rollout_free(p, xy0: np.ndarray, Z0: np.ndarray, U: np.ndarray, Tp: float, chart: bool = False
                  ) -> list[np.ndarray]:
    """The points' projections after each input held for Tp, the camera moved by pinocchio's SE(3) exponential:
    of each twist in turn, or (chart) of the summed inputs from the start, ``Exp(Tp Σ u_j)`` (mpc.free_chart)."""
    P0 = np.column_stack([xy0 * Z0[:, None], Z0])
    Pc = P0
    out = []
    for k, u in enumerate(U):
        if chart:
            M = pin.exp6(pin.Motion(Tp * U[:k + 1].sum(axis=0)))
            Pc = (P0 - M.translation) @ M.rotation
        else:
            M = pin.exp6(pin.Motion(Tp * u))
            Pc = (Pc - M.translation) @ M.rotation
        out.append((Pc[:, :2] / Pc[:, 2:3]).ravel())
    return out


@pytest.mark.parametrize("free_inputs", ["chart", "twists"])
def test_free_camera_prediction_is_the_se3_motion_over_the_whole_horizon(free_inputs: str) -> None:
    """The global model moves the camera in SE(3) and projects the points at every stage: over the 1 s
    look-ahead its pixels are those of the camera moved by the same inputs, not of a linearisation."""
    p = free_rotation_problem(2.5, 3.0)
    c = make_controller("mpc", free_inputs=free_inputs)
    c.reset(p)
    proj = p.camera.project(p.start_pose, p.target_points)
    state = c.ctx.observe(p.camera.to_pixels(proj.xy), p.q0, proj.depth)
    rng = np.random.default_rng(3)
    U = 0.3 * rng.standard_normal((c.model.N, 6))
    U[:, 5] += 2.0  # a fast turn about the optical axis: 2 rad over the horizon
    xy = c.predict(state, U).xy
    true = _rollout_free(p, state.xy, state.depth, U, c.Tp, chart=free_inputs == "chart")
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
    lin = make_controller("mpc", model="local")  # the frozen L J: pixels off by the horizon's end (3 px measured)
    lin.reset(p)
    xl = lin.predict(state, U).xy
    qk = q.copy()
    for k in range(c.model.N):
        qk = p.robot.integrate(qk, U[k], c.Tp)
        true = p.camera.project(p.robot.camera_pose(qk), p.target_points).xy.ravel()
        assert np.max(np.abs(xy[k] - true)) * p.camera.fx < 1e-6
    assert np.max(np.abs(xl[-1] - true)) * p.camera.fx > 1.0


def _panda_linearisation(**params):
    p = load_problem(PROBLEMS / "bench" / "panda-bench.toml")
    c = make_controller("mpc", **params)
    c.reset(p)
    q = p.q0
    proj = p.camera.project(p.robot.camera_pose(q), p.target_points)
    state = c.ctx.observe(p.camera.to_pixels(proj.xy), q, proj.depth)
    U = 0.2 * np.random.default_rng(5).standard_normal((c.model.N, p.robot.nv))
    P = c.model.params(state, c.history(), c.stage_params())
    return p, c, U, c.model.linearise(U, P), proj


def _mean_depth(p, q) -> float:
    return float(p.camera.project(p.robot.camera_pose(q), p.target_points).depth.mean())


def test_under_move_blocking_the_image_rows_of_stage_one_hold_after_the_executed_period() -> None:
    """With stages of 0.1 s the first stage's image rows (here the retreat: the mean depth) are those at the end of
    the one control period executed, q_0 + dt u_0, with that Jacobian; the joint rows stay at the block's end."""
    p, c, U, lin, proj = _panda_linearisation()
    rows = c.model.rows.row_names
    sel = c.model.first_period_rows
    assert c.Tp == pytest.approx(0.1, abs=1e-12)
    assert sel[rows.index("retreat")] and not any(sel[i] for i, r in enumerate(rows) if r.startswith("joint"))
    g = lin.g.reshape(c.model.N, -1)
    i = rows.index("retreat")
    after_dt = _mean_depth(p, p.robot.integrate(p.q0, U[0], c.dt))
    after_tp = _mean_depth(p, p.robot.integrate(p.q0, U[0], c.Tp))
    assert abs(after_dt - after_tp) > 1e-3  # the two points differ by millimetres: the test can tell them apart
    assert g[0, i] == pytest.approx(after_dt, abs=1e-9) and c.model.g_now[i] == pytest.approx(proj.depth.mean(),
                                                                                             abs=1e-9)
    # d g / d u_0 = dt ∂g/∂q (the stage form's Cg is applied to δq_1 = Tp δu_0): against a central difference
    h = 1e-6
    e = np.zeros(p.robot.nv)
    e[3] = h
    fd = (_mean_depth(p, p.robot.integrate(p.q0, U[0] + e, c.dt))
          - _mean_depth(p, p.robot.integrate(p.q0, U[0] - e, c.dt))) / (2 * h)
    assert c.Tp * lin.Cg[0, i, 3] == pytest.approx(fd, rel=1e-5, abs=1e-9)
    # a joint row stays at the block's end q_0 + Tp u_0 (its value there: the joint's distance to its limit,
    # read off the row's own value at U = 0 and the block's motion, which enters linearly)
    j = rows.index("joint_position[panda_joint1.upper]")
    P = c.model.params(c.ctx.observe(p.camera.to_pixels(proj.xy), p.q0, proj.depth), c.history(), c.stage_params())
    g0 = c.model.linearise(np.zeros_like(U), P).g.reshape(c.model.N, -1)
    moved = g[0, j] - g0[0, j]
    assert moved == pytest.approx(c.Tp * lin.Cg[0, j] @ U[0], rel=1e-6, abs=1e-9) and abs(moved) > 1e-3


def test_one_period_per_stage_leaves_every_row_at_its_stage() -> None:
    _, c, _, _, _ = _panda_linearisation(horizon_s=0.1)
    assert c.Tp == pytest.approx(0.01, abs=1e-12)
    assert not c.model.first_period_rows.any() and c.model.g_now is None


def test_the_first_period_damper_bounds_the_approach_now() -> None:
    """The damped rows of stage 1 get the bounds (b + τ₁ g_now) / (1 + τ₁), τ₁ = damper_time_s / dt: the room to a
    bound may shrink by at most 1 / (1 + τ₁) of itself in the period executed; the other rows keep theirs."""
    p, c, U, lin, proj = _panda_linearisation()
    opt = c.optimizer
    glo, ghi = opt._stage_bounds()
    m = c.model.m
    i = c.model.rows.row_names.index("retreat")
    tau1 = c.params["damper_time_s"] / c.dt
    b = opt.ghi[i]
    now = proj.depth.mean()
    assert ghi[i] == pytest.approx((b + tau1 * now) / (1 + tau1), abs=1e-12)
    assert now < ghi[i] < b
    assert np.array_equal(ghi[m:], opt.ghi[m:]) and np.array_equal(glo[m:], opt.glo[m:])  # later stages
    j = c.model.rows.row_names.index("joint_position[panda_joint1.upper]")
    assert ghi[j] == opt.ghi[j]


@pytest.mark.slow
def test_the_default_lookahead_keeps_the_retreat_bound_on_the_standard_panda_rotz() -> None:
    """The standard suite's panda-rotz (its equal physical limits): with the image rows checked only at the ends of
    the 0.1 s blocks the run passed the 0.1 m retreat bound by 9 mm (measured); with stage 1's rows at the end of
    the executed period, damped against their value now, by 0.1 mm, and it converges."""
    from vservo.suites import load_suite

    p = next(p for p in load_suite("standard") if p.name == "panda-rotz")
    c = make_controller("mpc")
    m = simulate(p, c).metrics
    assert c.lookahead_s == pytest.approx(1.0, abs=1e-12)
    assert m.status == "converged" and m.retreat_violation_m <= 1e-3 and m.joint_limit_violation_rad <= 1e-6


@pytest.mark.slow
def test_the_default_lookahead_does_not_stall_at_the_joint_limits_of_panda_rotz() -> None:
    """panda-rotz with the camera between the fingers (the file before the D435 mount, tests/data): at the former
    0.1 s look-ahead the MPC stalls with panda_joint2, 3 and 7 at their 0.05 rad margins and 21 px of error at the
    10 s timeout (measured); looking 1 s ahead it keeps every joint at least 0.34 rad inside its limits (measured)
    and converges in 7.3 s."""
    p = load_problem(Path(__file__).parent / "data" / "panda-rotz-finger-camera.toml")
    tr = simulate(p, make_controller("mpc"))
    m = tr.metrics
    assert m.status == "converged" and m.joint_limit_violation_rad <= 1e-6
    margin = np.minimum(tr.q - p.robot.position_lower, p.robot.position_upper - tr.q).min()
    assert margin > p.limits.joint_margin_rad + 0.1  # not at a limit, not grazing one


def test_a_later_sqp_iteration_whose_qp_fails_keeps_the_last_iterate(monkeypatch) -> None:
    """The second QP of a step fails (hard and relaxed): the step keeps the first QP's solution, finite and
    non-zero, and says so; a failure at the first QP still fails the step (the robot is stopped)."""
    from vservo.controllers.mpc.sqp import SqpSolver
    from vservo.errors import SolverError

    p = load_problem(PROBLEMS / "seed" / "rotz-90.toml")
    calls = {"n": 0, "fail_from": 2}
    original = SqpSolver.solve

    def solve(self, *args, **kwargs):  # count the QPs of one step through the solver's own entry points
        calls["n"] = 0
        return original(self, *args, **kwargs)

    def failing(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] >= calls["fail_from"]:
            raise SolverError("test", "injected failure")
        return real_dense(*args, **kwargs)

    c = make_controller("mpc", rti=False)
    c.reset(p)
    opt = c.optimizer
    assert isinstance(opt, SqpSolver)
    real_dense = opt.backend.solve
    monkeypatch.setattr(SqpSolver, "solve", solve)
    monkeypatch.setattr(opt.backend, "solve", failing)
    monkeypatch.setattr(opt, "_solve_banded", lambda *a, **k: None)  # every QP through the dense backend
    monkeypatch.setattr(opt, "_solve_soft", lambda *a, **k: (_ for _ in ()).throw(SolverError("test", "relaxed too")))
    pixels, depth = p.measure(p.q0)
    state = c.ctx.observe(pixels, p.q0, depth)
    u = c.compute(state)
    info = c.last_info
    assert not info.failed and info.extra["qp_failed_at"] == 2 and "kept iteration 1" in info.message
    assert np.all(np.isfinite(u)) and np.linalg.norm(u) > 1e-3
    calls["fail_from"] = 1
    c.compute(state)
    assert c.last_info.failed and "iteration 1" in c.last_info.message


@pytest.mark.parametrize("free_inputs", ["chart", "twists"])
def test_the_free_camera_s_stage_one_image_rows_hold_after_the_executed_period(free_inputs: str) -> None:
    """As on the arm: with 0.1 s stages the free camera's first-stage retreat row is the mean depth after one
    control period of u_0 (the SE(3) exponential over dt), its Jacobian against a central difference; before,
    the turns of the constrained suite ended 0.5-1.8 px inside the image margin (measured)."""
    p = load_problem(PROBLEMS / "seed" / "rotz-90.toml", {"limits.retreat_max_m": 0.1})
    c = make_controller("mpc", free_inputs=free_inputs)
    c.reset(p)
    proj = p.camera.project(p.start_pose, p.target_points)
    state = c.ctx.observe(p.camera.to_pixels(proj.xy), p.q0, proj.depth)
    U = 0.3 * np.random.default_rng(3).standard_normal((c.model.N, 6))
    P = c.model.params(state, c.history(), c.stage_params())
    lin = c.model.linearise(U, P)
    rows = c.model.rows.row_names
    i = rows.index("retreat")
    assert c.model.first_period_rows[i] and c.Tp > c.dt

    def depth_after(u: np.ndarray, t: float) -> float:
        oMc = p.start_pose * pin.exp6(pin.Motion(t * u))
        return float(p.camera.project(oMc, p.target_points).depth.mean())

    g = lin.g.reshape(c.model.N, -1)
    assert abs(depth_after(U[0], c.dt) - depth_after(U[0], c.Tp)) > 1e-3  # the test tells the two apart
    assert g[0, i] == pytest.approx(depth_after(U[0], c.dt), abs=1e-9)
    assert c.model.g_now[i] == pytest.approx(proj.depth.mean(), abs=1e-9)
    h, e = 1e-6, np.zeros(6)
    e[2] = h
    fd = (depth_after(U[0] + e, c.dt) - depth_after(U[0] - e, c.dt)) / (2 * h)
    # d g_1 / d u_0 in stage form: through the state x_1 (the chart's q_1 = Tp u_0) and directly (the twists)
    total = lin.Cg[0, i] @ lin.B[0] + lin.Dg[0, i]
    assert total[2] == pytest.approx(fd, rel=1e-5, abs=1e-9)


def test_when_the_iterations_run_out_the_best_iterate_by_the_exact_penalty_is_kept(monkeypatch) -> None:
    """The full solve evaluates its final iterate too; beyond 0.1 slack units of violation it gives way: a cycle
    of the full steps (seen on the standard suite's ur5-joint-near-limit, one iterate 0.56 px past the image margin)
    cannot end on the violating one. Here the final iterate is made to violate a row and the second to be the
    cheapest of the others."""
    from vservo.controllers.mpc import sqp as S

    p = load_problem(PROBLEMS / "seed" / "rotz-90.toml")
    c = make_controller("mpc", max_iter=4, tol=0.0)
    c.reset(p)
    seen: list[np.ndarray] = []
    real = S.SqpSolver._merit

    def ranked(self, res, Uf, *rest):  # noqa: ANN001, ANN202
        violation, cost = real(self, res, Uf, *rest)
        assert violation == 0.0 and np.isfinite(cost)
        seen.append(Uf.copy())
        # the final iterate made to violate a row by a pixel; the second made the cheapest of the others
        return (1.0 if len(seen) == 5 else 0.0), (1.0 if len(seen) == 2 else 5.0)

    monkeypatch.setattr(S.SqpSolver, "_merit", ranked)
    pixels, depth = p.measure(p.q0)
    u = c.step(pixels, p.q0, depth)
    assert len(seen) == 5 and c.last_info.extra["iterations"] == 4  # four iterates and the final one
    assert not np.allclose(seen[1], seen[-1])
    np.testing.assert_allclose(c.U.reshape(-1), seen[1], atol=1e-12)
    np.testing.assert_allclose(u, seen[1][:6], atol=1e-12)


@pytest.mark.slow
def test_the_full_solve_keeps_the_image_margin_on_the_standard_ur5_joint_near_limit() -> None:
    from vservo.suites import load_suite

    p = next(p for p in load_suite("standard") if p.name == "ur5-joint-near-limit")
    m = simulate(p, make_controller("mpc")).metrics
    assert m.status == "converged" and m.converged
    assert m.min_image_margin_px >= p.limits.image_margin_px - 1e-3
