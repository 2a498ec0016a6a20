"""Task features (polar, moments): values, interaction matrices against finite differences, wrapped
errors; the classic laws' L^+ e against an SVD pseudo-inverse on an ill-conditioned L."""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin
import pytest

from vservo.features import (
    RCOND,
    least_squares_rank,
    moments_error,
    moments_interaction,
    point_moments,
    polar_error,
    polar_features,
    polar_interaction,
    solve_least_squares,
    wrap_to,
)
from vservo.state import Task


def _scene(rng: np.random.Generator, n: int, planar: bool) -> tuple[pin.SE3, np.ndarray]:
    """A camera pose and n world points in front of it (on a tilted plane when ``planar``), none near the axis."""
    oMc = pin.SE3(pin.exp3(rng.normal(size=3)), rng.normal(size=3))
    r = rng.uniform(0.15, 0.5, n)
    a = rng.uniform(-math.pi, math.pi, n)
    z = 1.5 + 0.3 * np.cos(a) * r if planar else rng.uniform(0.8, 2.5, n)
    pc = np.column_stack([r * np.cos(a) * z, r * np.sin(a) * z, z])
    return oMc, pc @ oMc.rotation.T + oMc.translation


def _xy_depth(oMc: pin.SE3, points_o: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    pc = (points_o - oMc.translation) @ oMc.rotation
    return pc[:, :2] / pc[:, 2:], pc[:, 2]


def _fd(feature, oMc: pin.SE3, points_o: np.ndarray, twist: np.ndarray, h: float = 1e-6) -> np.ndarray:
    """Central difference of ``feature(xy)`` along the camera twist (exp6 in the camera frame)."""
    vals = [feature(_xy_depth(oMc * pin.exp6(pin.Motion(s * h * twist)), points_o)[0]) for s in (1.0, -1.0)]
    return (vals[0] - vals[1]) / (2 * h)


@pytest.mark.parametrize("seed", range(4))
def test_polar_interaction_matrix_matches_finite_differences(seed: int) -> None:
    rng = np.random.default_rng(seed)
    oMc, points_o = _scene(rng, 5, planar=False)
    xy, z = _xy_depth(oMc, points_o)
    L = polar_interaction(xy, z)
    assert L.shape == (10, 6)
    for k in range(6):  # each column: the feature rate under one unit twist component
        twist = np.eye(6)[k]
        np.testing.assert_allclose(L @ twist, _fd(polar_features, oMc, points_o, twist), rtol=1e-6, atol=1e-7)


@pytest.mark.parametrize("seed", range(4))
def test_moments_interaction_matrix_matches_finite_differences(seed: int) -> None:
    rng = np.random.default_rng(10 + seed)
    oMc, points_o = _scene(rng, 6, planar=seed % 2 == 0)
    xy, z = _xy_depth(oMc, points_o)
    z_star, a_star = 1.3, 0.02
    L = moments_interaction(xy, z, z_star, a_star)
    assert L.shape == (4, 6)
    for k in range(6):
        twist = np.eye(6)[k]
        fd = _fd(lambda q: point_moments(q, z_star, a_star).s, oMc, points_o, twist)
        np.testing.assert_allclose(L @ twist, fd, rtol=1e-5, atol=1e-7)


def test_a_turn_about_the_optical_axis_is_a_straight_line_in_polar_and_moment_features() -> None:
    # points on a plane parallel to the image: w_z moves only theta (by -w_z) and alpha (by -w_z)
    rng = np.random.default_rng(3)
    xy = rng.uniform(-0.3, 0.3, (5, 2))
    z = np.full(5, 1.2)
    wz = np.eye(6)[5]
    polar = polar_interaction(xy, z) @ wz
    np.testing.assert_allclose(polar[0::2], 0.0, atol=1e-12)  # rho: unchanged
    np.testing.assert_allclose(polar[1::2], -1.0, atol=1e-12)  # theta' = -w_z
    m = moments_interaction(xy, z, 1.2, point_moments(xy, 1.2).area) @ wz
    assert m[2] == pytest.approx(0.0, abs=1e-12)  # the area does not change
    assert m[3] == pytest.approx(-1.0, abs=1e-9)  # alpha' = -w_z


def test_moment_values_of_a_known_rectangle() -> None:
    # a 0.4 x 0.2 rectangle centred at (0.1, -0.05), turned by 0.3 rad: alpha = 0.3 (the long side)
    c, s = math.cos(0.3), math.sin(0.3)
    corners = np.array([[-0.2, -0.1], [0.2, -0.1], [0.2, 0.1], [-0.2, 0.1]]) @ np.array([[c, s], [-s, c]])
    xy = corners + [0.1, -0.05]
    mv = point_moments(xy, 2.0)  # a* = a: the goal itself, so a_n = Z*
    assert mv.s[2] == pytest.approx(2.0)
    np.testing.assert_allclose(mv.s[:2], [0.2, -0.1], atol=1e-12)  # a_n (x_g, y_g)
    assert mv.s[3] == pytest.approx(0.3, abs=1e-12)
    assert mv.area == pytest.approx((0.2**2 + 0.1**2), rel=1e-12)  # mean squared distance to the centroid
    # twice the area of the point set (a* / a = 1/4): a_n doubles, the depth that would halve it
    assert point_moments(xy * 2.0, 2.0, mv.area).s[2] == pytest.approx(1.0)
    assert point_moments(np.array([[1, 1], [-1, 1], [-1, -1], [1, -1]]) * 0.1, 1.0).anisotropy == pytest.approx(0.0)


def test_angle_errors_are_wrapped() -> None:
    np.testing.assert_allclose(wrap_to(np.array([3 * math.pi / 2, -3 * math.pi / 2, math.pi]), 2 * math.pi),
                               [-math.pi / 2, math.pi / 2, math.pi])
    e = moments_error(np.array([0, 0, 1, 1.5]), np.array([0, 0, 1, -1.5]))
    assert e[3] == pytest.approx(3.0 - math.pi)  # alpha is modulo pi
    # a turn by pi: every theta error is +-pi up to rounding; wrapped alone they could cancel, here they agree
    theta = np.array([0.1, 1.7, -2.9, 2.5])
    s = np.stack([np.ones(4), theta], axis=1).ravel()
    s_star = np.stack([np.ones(4), theta + math.pi + np.array([1e-12, -1e-12, 2e-12, -3e-12])], axis=1).ravel()
    err = polar_error(s, s_star)[1::2]
    assert np.ptp(err) < 1e-9 and abs(abs(err[0]) - math.pi) < 1e-9


def test_task_goal_and_subset_errors() -> None:
    xy_star = np.array([[-0.2, -0.1], [0.2, -0.1], [0.2, 0.1], [-0.2, 0.1]])
    task = Task("moments", xy_star, np.full(4, 1.5))
    s_star, L_star, area = task.goal(np.arange(4))
    assert s_star[2] == pytest.approx(1.5) and L_star.shape == (4, 6) and area > 0
    index = np.array([0, 1, 3])  # a missing point: the goal of the same three points
    s, s3, e, L = task.evaluate(xy_star[index], np.full(3, 1.5), index, np.zeros((6, 6)))
    np.testing.assert_allclose(e, 0.0, atol=1e-12)
    np.testing.assert_allclose(s, s3)


def test_least_squares_matches_an_svd_pseudo_inverse_on_an_ill_conditioned_matrix() -> None:
    # L = U diag(s) V^T with singular values from 1 to 1e-9: cond(L) = 1e9, where the normal equations
    # (cond^2 = 1e18 > 1/eps) lose every digit of the smallest direction
    rng = np.random.default_rng(0)
    U, _ = np.linalg.qr(rng.normal(size=(8, 6)))
    V, _ = np.linalg.qr(rng.normal(size=(6, 6)))
    sv = np.logspace(0, -9, 6)
    L = U @ np.diag(sv) @ V.T
    b = rng.normal(size=8)
    reference = np.linalg.pinv(L, rcond=RCOND) @ b
    x = solve_least_squares(L, b)
    # both are backward stable: agreement to cond(L) eps relative, stated as 1e-5 of |x| (cond eps = 2e-7)
    np.testing.assert_allclose(x, reference, rtol=0, atol=1e-5 * np.linalg.norm(reference))
    x2, rank, cond = least_squares_rank(L, b, 1e-10)
    assert rank == 6 and cond == pytest.approx(1e9, rel=1e-3)
    np.testing.assert_allclose(x2, x, rtol=0, atol=1e-5 * np.linalg.norm(reference))
    # the normal equations' answer is wrong in the weakest direction by far more than that tolerance
    normal = np.linalg.solve(L.T @ L, L.T @ b)
    assert np.linalg.norm(normal - reference) > 1e-3 * np.linalg.norm(reference)
    # a singular value below rcond x the largest counts as zero (the minimum-norm solution)
    _, rank, _ = least_squares_rank(L, b, 1e-8)
    assert rank == 5
    x5 = np.linalg.pinv(L, rcond=1e-8) @ b
    np.testing.assert_allclose(least_squares_rank(L, b, 1e-8)[0], x5, rtol=0, atol=1e-6 * np.linalg.norm(x5))
    # a wide L (the 4 moment features): the minimum-norm solution
    W = rng.normal(size=(4, 6))
    np.testing.assert_allclose(solve_least_squares(W, b[:4]), np.linalg.pinv(W) @ b[:4], rtol=0, atol=1e-12)
