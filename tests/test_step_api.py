"""The step API in a loop of your own (issue 11.9): shapes, q, missing features, bad frames."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from vservo import load_problem, make_controller
from vservo.errors import InsufficientFeatures, VservoError
from vservo.problem import problem_from_dict
from vservo.state import MIN_FEATURES, ServoContext

ROOT = Path(__file__).resolve().parents[1]
FREE = load_problem(ROOT / "problems/visp/complex.toml")
PANDA = problem_from_dict({
    "robot": {"type": "example-robot-data", "name": "panda", "camera_frame": "panda_hand_tcp",
              "q0": [0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.8], "locked_joints": ["panda_finger_joint1",
                                                                           "panda_finger_joint2"]},
    "target": {"points": [[0.45, -0.05, 0.0], [0.55, -0.05, 0.0], [0.55, 0.05, 0.0], [0.45, 0.05, 0.0]]},
    "goal": {"q": [0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 1.0]},
})
CLASSIC = ("ibvs", "partitioned", "pbvs")


def measure(problem, q):
    cam = problem.camera
    proj = cam.project(problem.robot.camera_pose(q), problem.target_points)
    return cam.to_pixels(proj.xy), proj.depth


def controller(name: str, problem, **params):
    c = make_controller(name, **params)
    c.reset(problem)
    return c


# --- shapes and q ----------------------------------------------------------------------------------
@pytest.mark.parametrize(("pixels", "depths", "needle"), [
    (np.zeros((4, 3)), np.ones(4), r"pixels: expected shape \(n, 2\) = \(4, 2\), got \(4, 3\)"),
    (np.zeros((3, 2)), np.ones(4), r"pixels: expected shape \(n, 2\) = \(4, 2\), got \(3, 2\)"),
    (np.zeros(8), np.ones(4), r"pixels: expected shape \(n, 2\)"),
    (np.zeros((4, 2)), np.ones(3), r"depths: expected shape \(n,\) = \(4,\), got \(3,\)"),
    (np.zeros((4, 2)), np.ones((4, 1)), r"depths: expected shape \(n,\)"),
    ([["a", "b"]] * 4, np.ones(4), r"pixels: expected numbers"),
])
def test_wrong_shapes_raise_value_error_stating_the_expected_shapes(pixels, depths, needle) -> None:
    c = controller("ibvs", FREE)
    with pytest.raises(ValueError, match=needle):
        c.step(pixels, FREE.q0, depths)


def test_q_of_the_wrong_length_or_type_is_a_clear_value_error() -> None:
    c = controller("ibvs", PANDA)
    px, d = measure(PANDA, PANDA.q0)
    with pytest.raises(ValueError, match=r"q: expected shape \(nq,\) = \(7,\), got \(6,\)"):
        c.step(px, PANDA.q0[:6], d)
    with pytest.raises(ValueError, match="q: expected numbers"):
        c.step(px, ["x"] * 7, d)
    with pytest.raises(ValueError, match="q: expected finite"):
        c.step(px, [np.nan] * 7, d)
    with pytest.raises(ValueError, match="non-zero quaternion"):
        controller("ibvs", FREE).step(*measure(FREE, FREE.q0)[:1], [0.0] * 7, measure(FREE, FREE.q0)[1])
    with pytest.raises(ValueError, match=r"\(7,\) \(x, y, z, quaternion\)"):
        controller("ibvs", FREE).step(*measure(FREE, FREE.q0)[:1], FREE.q0[:6], measure(FREE, FREE.q0)[1])


@pytest.mark.parametrize("name", CLASSIC)
def test_a_list_q_on_an_arm_gives_the_same_command(name: str) -> None:
    px, d = measure(PANDA, PANDA.q0)
    u_array = controller(name, PANDA).step(px, PANDA.q0, d)
    u_list = controller(name, PANDA).step(px.tolist(), PANDA.q0.tolist(), d.tolist())
    np.testing.assert_allclose(u_list, u_array, rtol=0, atol=0)


# --- missing features ------------------------------------------------------------------------------
def test_state_holds_only_the_usable_features() -> None:
    ctx = ServoContext(FREE)
    px, d = measure(FREE, FREE.q0)
    px[1] = np.nan
    state = ctx.observe(px, FREE.q0, d)
    assert state.index.tolist() == [0, 2, 3]
    assert state.xy.shape == (3, 2) and state.pixels.shape == (3, 2) and state.depth.shape == (3,)
    assert state.L.shape == (6, 6) and state.e.shape == (6,)
    np.testing.assert_allclose(state.e, (state.xy - ctx.xy_star[[0, 2, 3]]).ravel())
    assert np.isnan(ctx.last_depth[1]) and np.all(np.isfinite(ctx.last_depth[[0, 2, 3]]))


@pytest.mark.parametrize("bad_depth", [np.nan, np.inf, 0.0, -0.5])
def test_non_finite_or_non_positive_depths_are_not_found(bad_depth: float) -> None:
    ctx = ServoContext(FREE)
    px, d = measure(FREE, FREE.q0)
    d[2] = bad_depth
    assert ctx.observe(px, FREE.q0, d).index.tolist() == [0, 1, 3]


def test_below_min_features_raises_insufficient_features() -> None:
    assert MIN_FEATURES == 3
    ctx = ServoContext(FREE)
    px, d = measure(FREE, FREE.q0)
    px[[0, 3]] = np.nan
    with pytest.raises(InsufficientFeatures) as info:
        ctx.observe(px, FREE.q0, d)
    assert isinstance(info.value, VservoError) and info.value.found == 2 and info.value.needed == 3
    assert ctx.steps == 1  # time advanced


@pytest.mark.parametrize("problem", [FREE, PANDA], ids=["free", "panda"])
@pytest.mark.parametrize("name", CLASSIC)
def test_classic_laws_work_on_the_features_they_have(name: str, problem) -> None:
    c = controller(name, problem)
    px, d = measure(problem, problem.q0)
    full = controller(name, problem).step(px, problem.q0, d)
    px[2] = np.nan
    u = c.step(px, problem.q0, d)
    assert np.all(np.isfinite(u)) and not c.last_info.failed and not c.last_info.unusable
    assert np.linalg.norm(u) > 0
    # the same kind of motion as with every feature: the command points the same way
    assert float(u @ full) > 0


@pytest.mark.parametrize("name", CLASSIC)
def test_a_frame_without_enough_features_stops_the_robot_and_the_next_good_frame_is_good(name: str) -> None:
    c = controller(name, FREE)
    px, d = measure(FREE, FREE.q0)
    bad = np.full_like(px, np.nan)
    u_bad = c.step(bad, FREE.q0, d)
    assert np.all(u_bad == 0.0) and c.last_info.unusable and "0 of 4 features" in c.last_info.message
    u_good = c.step(px, FREE.q0, d)
    u_ref = controller(name, FREE).step(px, FREE.q0, d)
    assert np.all(np.isfinite(u_good)) and not c.last_info.unusable
    np.testing.assert_allclose(u_good, u_ref, rtol=1e-6, atol=1e-9)


def test_estimated_depth_is_not_poisoned_by_a_nan_frame() -> None:
    problem = FREE.with_overrides({"sim.depth": "estimated"})
    clean, hit = controller("ibvs", problem), controller("ibvs", problem)
    q_clean = q_hit = problem.q0.copy()
    for k in range(60):
        for c, q in ((clean, q_clean), (hit, q_hit)):
            px, _ = measure(problem, q)
            if c is hit and k in (20, 21):
                px = np.full_like(px, np.nan) if k == 20 else np.where(np.arange(4)[:, None] == 1, np.nan, px)
            u = c.step(px, q, None)
            assert np.all(np.isfinite(u))
            q_next = problem.robot.integrate(q, u, problem.sim.dt)
            if c is clean:
                q_clean = q_next
            else:
                q_hit = q_next
    depth_hit, depth_clean = hit.ctx.estimator.depth, clean.ctx.estimator.depth
    assert np.all(np.isfinite(depth_hit))
    np.testing.assert_allclose(depth_hit, depth_clean, rtol=0.05)
    true = problem.camera.transform(problem.robot.camera_pose(q_hit), problem.target_points)[:, 2]
    np.testing.assert_allclose(depth_hit, true, rtol=0.2)


def test_a_non_finite_command_is_never_returned() -> None:
    c = controller("ibvs", FREE)

    def broken(state):
        return np.full(6, np.nan)

    c.compute = broken  # a law that fails numerically
    u = c.step(*measure(FREE, FREE.q0)[:1], FREE.q0, measure(FREE, FREE.q0)[1])
    assert np.all(u == 0.0) and c.last_info.failed and "non-finite" in c.last_info.message
