"""Point features: interaction matrix, its null space, derived features of the partitioned law."""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin
import pytest

from vservo.camera import PinholeCamera
from vservo.features import (
    DepthEstimator,
    condition_number,
    depth_rates,
    interaction_matrix,
    longest_segment,
    perceptibility,
    polygon_sigma,
    segment_angle,
    wrap_angle,
)


def _random_scene(rng: np.random.Generator, n: int) -> tuple[pin.SE3, np.ndarray]:
    oMc = pin.SE3(pin.exp3(rng.normal(size=3)), rng.normal(size=3))
    points_c = np.column_stack([rng.uniform(-0.6, 0.6, (n, 2)), rng.uniform(0.5, 3.0, n)])
    points_c[:, :2] *= points_c[:, 2:]
    return oMc, np.array([oMc.act(p) for p in points_c])


@pytest.mark.parametrize("seed", range(5))
def test_interaction_matrix_matches_finite_differences_of_the_projection(seed: int) -> None:
    rng = np.random.default_rng(seed)
    oMc, points_o = _random_scene(rng, 6)
    proj = PinholeCamera.project_camera_points(PinholeCamera(1, 1, 1, 1, 0, 0).transform(oMc, points_o))
    L = interaction_matrix(proj.xy, proj.depth)
    assert L.shape == (12, 6)
    for _ in range(4):
        twist = rng.normal(size=6)
        h = 1e-6
        xy = []
        for sign in (1.0, -1.0):  # move the camera by exp6(xi dt) and reproject
            moved = oMc * pin.exp6(pin.Motion(sign * h * twist))
            pc = (points_o - moved.translation) @ moved.rotation
            xy.append(pc[:, :2] / pc[:, 2:])
        fd = (xy[0] - xy[1]).ravel() / (2 * h)
        np.testing.assert_allclose(L @ twist, fd, rtol=1e-6, atol=1e-8)


@pytest.mark.parametrize("x, y, Z", [(0.0, 0.0, 1.0), (0.3, -0.2, 2.0), (-0.7, 0.5, 0.4), (1.2, 0.9, 5.0)])
def test_single_point_null_space(x: float, y: float, Z: float) -> None:
    """A point's 2x6 interaction matrix has rank 2; its 4-D null space is spanned by the motions
    that keep the point on its projection ray: translation along the ray, rotation about it, and
    rotations about the camera x and y axes with the translation that keeps the 3-D point fixed
    (v = P x w for P = Z (x, y, 1))."""
    L = interaction_matrix(np.array([[x, y]]), np.array([Z]))
    null = np.array([
        [x, y, 1.0, 0.0, 0.0, 0.0],  # translation along the projection ray
        [0.0, 0.0, 0.0, x, y, 1.0],  # rotation about the projection ray
        [0.0, Z, -y * Z, 1.0, 0.0, 0.0],  # w = e_x, v = P x e_x
        [-Z, 0.0, x * Z, 0.0, 1.0, 0.0],  # w = e_y, v = P x e_y
    ])
    np.testing.assert_allclose(L @ null.T, 0.0, atol=1e-12)
    assert np.linalg.matrix_rank(null) == 4
    assert np.linalg.matrix_rank(L) == 2


def test_interaction_matrix_closed_form() -> None:
    L = interaction_matrix(np.array([[0.2, -0.1]]), np.array([2.0]))
    expected = [[-0.5, 0.0, 0.1, -0.02, -1.04, -0.1], [0.0, -0.5, -0.05, 1.01, 0.02, -0.2]]
    np.testing.assert_allclose(L, expected, atol=1e-15)


def test_depth_rates_match_finite_differences() -> None:
    rng = np.random.default_rng(3)
    oMc, points_o = _random_scene(rng, 5)
    cam = PinholeCamera(1, 1, 1, 1, 0, 0)
    pc = cam.transform(oMc, points_o)
    twist = rng.normal(size=6)
    h = 1e-6
    zp = cam.transform(oMc * pin.exp6(pin.Motion(h * twist)), points_o)[:, 2]
    zm = cam.transform(oMc * pin.exp6(pin.Motion(-h * twist)), points_o)[:, 2]
    np.testing.assert_allclose(depth_rates(pc, twist), (zp - zm) / (2 * h), rtol=1e-6, atol=1e-8)


def _square(angle: float, half: float = 0.1) -> np.ndarray:
    base = np.array([[-half, -half], [half, -half], [half, half], [-half, half]])
    c, s = math.cos(angle), math.sin(angle)
    return base @ np.array([[c, s], [-s, c]])


def test_segment_angle_rate_is_minus_wz_and_sigma_is_invariant() -> None:
    """docs/conventions.md: a rotation about the optical axis gives theta' = -w_z; sigma does not change."""
    xy = _square(0.3) + 0.05
    L = interaction_matrix(xy, np.ones(4))
    pair = longest_segment(xy)
    h = 1e-7
    twist = np.array([0, 0, 0, 0, 0, 1.0])
    moved = xy + h * (L @ twist).reshape(-1, 2)
    assert (segment_angle(moved, pair) - segment_angle(xy, pair)) / h == pytest.approx(-1.0, rel=1e-5)
    assert (polygon_sigma(moved) - polygon_sigma(xy)) / h == pytest.approx(0.0, abs=1e-6)


def test_sigma_grows_when_the_camera_advances() -> None:
    xy = _square(0.0)
    L = interaction_matrix(xy, np.ones(4))
    moved = xy + 1e-3 * (L @ np.array([0, 0, 1.0, 0, 0, 0])).reshape(-1, 2)
    assert polygon_sigma(moved) > polygon_sigma(xy)
    assert polygon_sigma(xy) == pytest.approx(0.2)  # sqrt of the 0.2 x 0.2 area


def test_longest_segment_and_wrap_angle() -> None:
    xy = np.array([[0.0, 0.0], [1.0, 0.0], [0.2, 3.0], [0.5, 0.5]])
    assert longest_segment(xy) == (1, 2)
    assert wrap_angle(math.pi) == pytest.approx(math.pi)
    assert wrap_angle(-math.pi) == pytest.approx(math.pi)
    assert wrap_angle(3 * math.pi / 2) == pytest.approx(-math.pi / 2)
    assert wrap_angle(-0.25) == pytest.approx(-0.25)


def test_perceptibility_and_condition_number() -> None:
    rng = np.random.default_rng(4)
    L = interaction_matrix(rng.uniform(-0.3, 0.3, (4, 2)), rng.uniform(0.5, 2.0, 4))
    assert perceptibility(L) == pytest.approx(math.sqrt(np.linalg.det(L.T @ L)), rel=1e-9)
    s = np.linalg.svd(L, compute_uv=False)
    assert condition_number(L) == pytest.approx(s[0] / s[-1])
    assert condition_number(interaction_matrix(np.zeros((2, 2)), np.ones(2))) > 1e15  # two coincident points


def test_depth_estimator_recovers_depths_under_translation() -> None:
    """Synthetic loop: a camera translating and turning; the estimate starts from a wrong prior."""
    rng = np.random.default_rng(5)
    oMc, points_o = _random_scene(rng, 4)
    cam = PinholeCamera(1, 1, 1, 1, 0, 0)
    true0 = cam.transform(oMc, points_o)[:, 2]
    est = DepthEstimator(true0 * 1.6)
    dt = 0.01
    twist = np.array([0.2, -0.1, 0.15, 0.05, -0.1, 0.2])
    for _ in range(100):
        proj = cam.project(oMc, points_o)
        depth = est.update(proj.xy, dt)
        est.commanded(twist)
        oMc = oMc * pin.exp6(pin.Motion(twist * dt))
    np.testing.assert_allclose(depth, proj.depth, rtol=2e-3)
    assert not np.allclose(proj.depth, true0, rtol=0.05)  # the depths did change on the way
