"""The seed's structure-tensor corner response against OpenCV's, and the corner tracker over a sequence."""

from __future__ import annotations

import cv2
import numpy as np
import pinocchio as pin
import pytest

from test_perception_render import make_problem
from vservo.perception import RenderedSensor, Renderer, local_maxima, min_eigenvalue, structure_tensor


def _images() -> list[np.ndarray]:
    problem = make_problem(perception={"image_noise": 2.0, "blur_px": 0.7})
    r = Renderer(problem)
    rng = np.random.default_rng(0)
    oMc = problem.start_pose * pin.exp6(pin.Motion(np.r_[0.02, 0.01, 0.1, 0.2, -0.1, 0.6]))
    checker = np.kron(np.indices((6, 8)).sum(axis=0) % 2 * 200 + 20, np.ones((10, 10))).astype(np.uint8)
    return [r.render(problem.start_pose, rng=rng), r.render(oMc, rng=rng),
            rng.integers(0, 256, (60, 80), dtype=np.uint8), checker]


@pytest.mark.parametrize("block", [3, 5, 7])
def test_min_eigenvalue_matches_opencv(block):
    for img in _images():
        ours = min_eigenvalue(img, block)
        ref = cv2.cornerMinEigenVal(img, block, ksize=3).astype(np.float64)
        scale = float(np.abs(ref).max())
        assert scale > 0.0
        assert np.max(np.abs(ours - ref)) <= 1e-5 * scale
        # ... and the same peaks
        thr = 0.2 * scale
        a = {tuple(p) for p in local_maxima(ours, thr)}
        b = {tuple(p) for p in local_maxima(ref, thr)}
        assert len(a ^ b) <= 0.02 * max(len(a), 1)


def test_structure_tensor_is_the_windowed_gradient_outer_product():
    rng = np.random.default_rng(1)
    img = rng.normal(100.0, 30.0, (20, 24))
    a, b, c = structure_tensor(img, 3)
    gx = cv2.Sobel(img, cv2.CV_64F, 1, 0, ksize=3) / 12.0  # 1 / (4 * block) for a float image
    gy = cv2.Sobel(img, cv2.CV_64F, 0, 1, ksize=3) / 12.0
    box = lambda x: cv2.boxFilter(x, -1, (3, 3), normalize=False)  # noqa: E731
    assert np.allclose(a, box(gx * gx)) and np.allclose(b, box(gx * gy)) and np.allclose(c, box(gy * gy))
    # an edge gives one large eigenvalue and a small one; a corner two large ones
    edge = np.zeros((21, 21))
    edge[:, 10:] = 255.0
    corner = np.zeros((21, 21))
    corner[10:, 10:] = 255.0
    assert min_eigenvalue(edge, 3)[10, 10] < 1e-9
    assert min_eigenvalue(corner, 3)[10, 10] > 1.0
    with pytest.raises(ValueError, match="block_size"):
        structure_tensor(img, 4)


def test_corner_tracker_follows_a_moving_marker():
    problem = make_problem(perception={"detector": "corners", "image_noise": 2.0, "blur_px": 0.7})
    sensor = RenderedSensor(problem)
    twist = np.r_[0.05, -0.03, 0.02, 0.1, 0.05, 1.5]  # about 3 px per frame at the corners
    for k in range(80):
        oMc = problem.start_pose * pin.exp6(pin.Motion(twist * 0.01 * k))
        m = sensor.measure(oMc, twist)
        assert np.isfinite(m.pixels).all(), k
    e = sensor.detection_error_px()
    assert e is not None and e["median"] < 0.05 and e["max"] < 0.3
    assert sensor.frames_missing == 0


def test_corner_tracker_recovers_a_corner_that_comes_back():
    """A corner that left the image is predicted from the other three when it returns."""
    problem = make_problem(perception={"detector": "corners"})
    sensor = RenderedSensor(problem)
    path = list(np.linspace(0.0, -0.4, 40)) + list(np.linspace(-0.4, 0.0, 40))
    lost = back = False
    for x in path:
        m = sensor.measure(problem.start_pose * pin.SE3(np.eye(3), np.array([x, 0.0, 0.0])))
        missing = ~np.isfinite(m.pixels).all(axis=1)
        lost |= bool(missing.any())
        if lost and not missing.any():
            back = True
    assert lost and back
    assert np.max(np.linalg.norm(m.pixels - m.true_pixels, axis=1)) < 0.1


def test_small_motions_are_tracked_on_one_level_and_a_jump_on_the_pyramids():
    """After a frame that moved at most LK_FLAT_MOTION of the half window, the corners are tracked on one
    level in their own tiles; a jump farther than a tile allows goes to the pyramids, as does the frame after it."""
    problem = make_problem(perception={"detector": "corners", "image_noise": 2.0, "blur_px": 0.7})
    sensor = RenderedSensor(problem)
    det = sensor.detector
    flat: list[bool] = []
    track_flat = det._track_flat

    def spy(grey, pts):
        out = track_flat(grey, pts)
        flat.append(out is not None)
        return out

    det._track_flat = spy
    # 1 px a frame sideways (at 800 px/m and 1 m), a jump of 14 px, then 1 px a frame again
    xs = np.cumsum([0.0] + [1.0] * 4 + [14.0] + [1.0] * 4) / 800.0
    used = []
    for x in xs:
        flat.clear()
        m = sensor.measure(problem.start_pose * pin.SE3(np.eye(3), np.array([x, 0.0, 0.0])))
        assert np.isfinite(m.pixels).all() and np.max(np.linalg.norm(m.pixels - m.true_pixels, axis=1)) < 0.1
        used.append(tuple(flat))
    # frame 0 detects, frame 1 follows a detection (no motion yet): pyramids; then one level,
    # except the jump (tried on one level, not tracked there) and the frame after it
    assert used == [(), (), (True,), (True,), (True,), (False,), (), (True,), (True,), (True,)]


def test_window_borders_mirror_like_numpy_even_past_a_tiny_image():
    from vservo.perception.corners import _reflect

    for n in range(1, 7):
        for r in (1, 2, 5, 12):  # more than one reflection once r >= n
            expected = np.pad(np.arange(n), r, mode="reflect")
            assert [_reflect(i, n) for i in range(-r, n + r)] == expected.tolist(), (n, r)
    # a window larger than the image: the response is still OpenCV's
    img = np.random.default_rng(2).integers(0, 256, (3, 4), dtype=np.uint8)
    ref = cv2.cornerMinEigenVal(img, 7, ksize=3).astype(np.float64)
    assert np.max(np.abs(min_eigenvalue(img, 7) - ref)) <= 1e-5 * max(float(np.abs(ref).max()), 1e-12)


def _nearest_peak_by_dilation(img: np.ndarray, block: int, edge: int, near: tuple[float, float], radius: float
                              ) -> list[float]:
    """The corner detector's peak rule written with OpenCV: λ_min from cornerMinEigenVal, 3×3 dilation."""
    from vservo.perception.corners import MIN_RESPONSE, QUALITY

    resp = cv2.cornerMinEigenVal(img, block, ksize=3).astype(np.float64)
    h, w = img.shape
    inner = np.zeros((h, w), np.float32)
    inner[edge:h - edge, edge:w - edge] = resp[edge:h - edge, edge:w - edge]
    floor = np.float32(max(MIN_RESPONSE, QUALITY * resp.max()))
    v, u = np.nonzero((inner >= cv2.dilate(inner, np.ones((3, 3), np.uint8))) & (inner >= floor))
    if u.size == 0:
        return [np.nan, np.nan]
    d = np.hypot(u - near[0], v - near[1])
    k = int(np.argmin(d))  # the first of the nearest, row by row
    return [float(u[k]), float(v[k])] if d[k] <= radius else [np.nan, np.nan]


def test_the_compiled_peak_search_finds_the_nearest_dilation_peak():
    from vservo.perception.corners import MIN_RESPONSE, QUALITY, _nearest_peaks, _scale

    rng = np.random.default_rng(5)
    found = 0
    for trial in range(150):
        block = (3, 5)[trial % 2]
        h, w = (int(x) for x in rng.integers(14, 40, 2))
        stack = np.zeros((3, h, w), np.uint8)
        for n in range(3):  # a blurred, noisy corner of a random quadrant pattern
            a, b = rng.integers(4, h - 4), rng.integers(4, w - 4)
            stack[n, a:, b:] = stack[n, :a, :b] = 200
            if trial % 3:  # else sharp and noise-free: plateaus of equal response
                blurred = cv2.GaussianBlur(stack[n].astype(np.float64), (0, 0), 0.8) + rng.normal(0, 2, (h, w))
                stack[n] = np.clip(blurred, 0, 255).astype(np.uint8)
        near = rng.uniform(0, [w, h], (3, 2))
        radius = float(rng.integers(2, 11))
        out = np.empty((3, 2))
        _nearest_peaks(stack, block, _scale(stack, block), block // 2 + 1, QUALITY, MIN_RESPONSE, near, radius, out)
        for n in range(3):
            ref = _nearest_peak_by_dilation(stack[n], block, block // 2 + 1, tuple(near[n]), radius)
            np.testing.assert_array_equal(out[n], ref)
            found += int(np.isfinite(ref[0]))
    assert found > 100  # most searches find a peak: the comparison is not all NaN
    # a square's 4 corners, equally strong and equally far from its centre: the first row by row wins
    square = np.zeros((1, 30, 30), np.uint8)
    square[0, 10:20, 10:20] = 200
    out = np.empty((1, 2))
    _nearest_peaks(square, 3, _scale(square, 3), 2, QUALITY, MIN_RESPONSE, np.array([[14.5, 14.5]]), 10.0, out)
    ref = _nearest_peak_by_dilation(square[0], 3, 2, (14.5, 14.5), 10.0)
    assert out[0].tolist() == ref and ref[0] < 14.5 and ref[1] < 14.5
