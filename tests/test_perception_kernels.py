"""The compiled (Numba) pieces of the perception loop against OpenCV's own arithmetic."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from vservo.camera import PinholeCamera
from vservo.perception.lens import Lens, distort_normalised, distort_pixels
from vservo.perception.outline import depth_and_reach, project_to_image
from vservo.perception.sensor import opencv_sequential

LENSES = [(0.0, 0.0, 0.0, 0.0, 0.0), (-0.12, 0.03, 0.0005, -0.0003, 0.0), (-0.3, 0.12, 0.002, -0.001, -0.02),
          (0.2, -0.05, -0.001, 0.002, 0.01)]


@pytest.mark.parametrize("dist", LENSES)
def test_outline_projection_is_opencvs_projection(dist):
    rng = np.random.default_rng(3)
    K = np.array([[610.0, 0.0, 318.0], [0.0, 605.0, 243.0], [0.0, 0.0, 1.0]])
    for _ in range(20):
        rvec = rng.uniform(-0.6, 0.6, 3)
        tvec = np.r_[rng.uniform(-0.2, 0.2, 2), rng.uniform(0.6, 1.5)]
        R = cv2.Rodrigues(rvec)[0]
        plane_to_camera = np.column_stack([R[:, 0], R[:, 1], tvec])
        xy = rng.uniform(-0.15, 0.15, (50, 2))
        chain = np.column_stack([xy, np.ones(50)])
        uv, far = project_to_image(chain, plane_to_camera, np.array(dist), (K[0, 0], K[1, 1]), (K[0, 2], K[1, 2]))
        ref = cv2.projectPoints(np.column_stack([xy, np.zeros(50)]), rvec, tvec, K, np.array(dist))[0].reshape(-1, 2)
        np.testing.assert_allclose(uv, ref, atol=1e-9)
        assert far == pytest.approx(np.abs(ref).max(), abs=1e-9)
        camera_xyz = chain @ plane_to_camera.T
        depth, r2 = depth_and_reach(chain, plane_to_camera)
        assert depth == pytest.approx(camera_xyz[:, 2].min(), abs=1e-12)
        assert r2 == pytest.approx(np.max(np.sum((camera_xyz[:, :2] / camera_xyz[:, 2:]) ** 2, axis=1)), rel=1e-12)


def test_outline_projection_reports_points_it_cannot_place():
    chain = np.array([[0.0, 0.0, 1.0], [np.nan, 0.0, 1.0], [0.1, 0.1, 1.0]])
    _, far = project_to_image(chain, np.eye(3), np.zeros(5), (600.0, 600.0),
                              (320.0, 240.0))
    assert far == np.inf


@pytest.mark.parametrize("dist", LENSES[1:])
def test_distortion_is_opencvs_and_one_formula_serves_points_and_arrays(dist):
    rng = np.random.default_rng(4)
    xy = rng.uniform(-0.6, 0.6, (200, 2))
    ref = cv2.projectPoints(np.column_stack([xy, np.ones(200)]), np.zeros(3), np.zeros(3), np.eye(3),
                            np.array(dist))[0].reshape(-1, 2)
    np.testing.assert_allclose(distort_normalised(xy, dist), ref, atol=1e-12)
    camera = PinholeCamera(fx=600.0, fy=590.0, cx=320.0, cy=240.0, width=640, height=480, distortion=dist)
    uv = camera.to_pixels(xy)
    lens = Lens(camera)
    one_by_one = np.array([lens.distort_point(u, v) for u, v in uv.tolist()])
    np.testing.assert_allclose(one_by_one, distort_pixels(uv, camera), atol=1e-9)


def test_opencv_runs_sequentially_inside_and_as_before_after():
    before = cv2.getNumThreads()
    try:
        cv2.setNumThreads(2)
        with opencv_sequential():
            assert cv2.getNumThreads() == 1
        assert cv2.getNumThreads() == 2
        with pytest.raises(RuntimeError), opencv_sequential():
            raise RuntimeError("a failing frame")
        assert cv2.getNumThreads() == 2
    finally:
        cv2.setNumThreads(before)


@pytest.mark.parametrize("dist", LENSES[1:])
def test_fixed_count_undistortion_is_opencvs_iteration(dist):
    camera = PinholeCamera(fx=600.0, fy=590.0, cx=320.0, cy=240.0, width=640, height=480, distortion=dist)
    lens = Lens(camera)
    rng = np.random.default_rng(5)
    uv = rng.uniform([-400.0, -300.0], [1040.0, 780.0], (400, 2))  # far outside too, where a lens may fold
    inside = rng.uniform([0.0, 0.0], [640.0, 480.0], (100, 2))
    lens.undistort_inside(inside)
    criteria = lens._inside_criteria
    assert criteria is not None and criteria[0] == cv2.TERM_CRITERIA_COUNT
    for points in (inside, uv):
        ref = cv2.undistortPoints(points.reshape(-1, 1, 2), lens.K, lens.dist, R=None, P=lens.K,
                                  criteria=criteria).reshape(-1, 2)
        np.testing.assert_allclose(lens.undistort_inside(points), ref, rtol=0.0, atol=1e-9)


def test_sensors_measuring_in_several_threads_restore_opencvs_threads_once_all_are_done():
    import threading

    before = cv2.getNumThreads()
    try:
        cv2.setNumThreads(2)
        inside, release = threading.Barrier(3), threading.Event()
        seen = []

        def measure():
            with opencv_sequential():
                inside.wait()
                release.wait()
                seen.append(cv2.getNumThreads())

        workers = [threading.Thread(target=measure) for _ in range(2)]
        for w in workers:
            w.start()
        inside.wait()  # both inside: sequential, whatever order they entered in
        assert cv2.getNumThreads() == 1
        release.set()
        for w in workers:
            w.join()
        assert seen == [1, 1] and cv2.getNumThreads() == 2
    finally:
        cv2.setNumThreads(before)


def test_kernels_compile_without_a_writable_cache_folder(monkeypatch):
    """Where Numba finds no folder to cache a kernel in, ``compiled`` compiles it per process instead."""
    import numba.core.caching as caching
    from numba import njit

    from vservo.perception.compiled import compiled

    monkeypatch.setattr(caching.CacheImpl, "_locator_classes", [])

    def add_one(x):
        return x + 1

    with pytest.raises(RuntimeError, match="no locator"):  # what numba does on its own
        njit(cache=True)(add_one)
    assert compiled()(add_one)(41) == 42
