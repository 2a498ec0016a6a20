"""Pinhole camera: projection, pixel <-> normalised, margins, points at or behind the camera."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from vservo.camera import PinholeCamera


@pytest.fixture
def camera() -> PinholeCamera:
    return PinholeCamera(640, 480, 800.0, 790.0, 330.0, 235.0)


def test_pixel_normalised_round_trip(camera: PinholeCamera) -> None:
    rng = np.random.default_rng(0)
    xy = rng.uniform(-0.5, 0.5, (20, 2))
    uv = camera.to_pixels(xy)
    np.testing.assert_allclose(uv[:, 0], 800.0 * xy[:, 0] + 330.0)
    np.testing.assert_allclose(uv[:, 1], 790.0 * xy[:, 1] + 235.0)
    np.testing.assert_allclose(camera.to_normalised(uv), xy, atol=1e-15)
    np.testing.assert_allclose(camera.K @ np.append(xy[0], 1.0), np.append(uv[0], 1.0))


def test_projection_matches_pinocchio_frame_change(camera: PinholeCamera) -> None:
    rng = np.random.default_rng(1)
    oMc = pin.SE3.Random()
    points_c = np.column_stack([rng.uniform(-1, 1, (10, 2)), rng.uniform(0.5, 3.0, 10)])
    points_o = np.array([oMc.act(p) for p in points_c])
    proj = camera.project(oMc, points_o)
    np.testing.assert_allclose(proj.points_c, points_c, atol=1e-12)
    np.testing.assert_allclose(proj.depth, points_c[:, 2], atol=1e-12)
    np.testing.assert_allclose(proj.xy, points_c[:, :2] / points_c[:, 2:], atol=1e-12)
    assert proj.all_in_front


def test_points_at_or_behind_the_camera_are_flagged_without_division(camera: PinholeCamera) -> None:
    points_c = np.array([[0.1, 0.2, 1.0], [0.1, 0.2, 0.0], [0.3, -0.1, -2.0], [0.0, 0.0, 1e-9]])
    with np.errstate(all="raise"):  # a division by zero would raise here
        proj = camera.project(pin.SE3.Identity(), points_c)
    assert proj.in_front.tolist() == [True, False, False, False]
    assert not proj.all_in_front
    assert np.all(np.isfinite(proj.xy[0])) and np.all(np.isnan(proj.xy[1:]))
    margins = camera.margins_px(camera.to_pixels(proj.xy))
    assert np.isfinite(margins[0]) and np.all(margins[1:] == -np.inf)


def test_margins_are_distance_to_nearest_border_negative_outside(camera: PinholeCamera) -> None:
    uv = np.array([[320.0, 240.0], [5.0, 100.0], [600.0, 470.0], [-3.0, 10.0], [700.0, 240.0]])
    np.testing.assert_allclose(camera.margins_px(uv), [240.0, 5.0, 10.0, -3.0, -60.0])


def test_miscalibrated_copy(camera: PinholeCamera) -> None:
    bad = camera.with_errors(1.1, (3.0, -2.0))
    assert (bad.fx, bad.fy, bad.cx, bad.cy) == pytest.approx((880.0, 869.0, 333.0, 233.0))
    assert (bad.width, bad.height) == (camera.width, camera.height)
