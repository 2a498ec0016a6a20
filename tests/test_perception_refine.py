"""The marker refinement's side fits: the compiled line fit and intersection against numpy's SVD."""

from __future__ import annotations

import numpy as np

from vservo.camera import PinholeCamera
from vservo.perception.lens import distort_pixels, lens_for
from vservo.perception.refine import MAX_LINE_RMS_PX, _corners_from_sides


def _tls_line(points: np.ndarray) -> np.ndarray:
    """(a, b, c) with a x + b y + c = 0 and (a, b) a unit normal: the total-least-squares line by SVD."""
    centre = points.mean(axis=0)
    normal = np.linalg.svd(points - centre)[2][-1]
    return np.array([normal[0], normal[1], -normal @ centre])


def _sides(corners: np.ndarray, per_side: int, noise: float, rng: np.random.Generator) -> np.ndarray:
    """(P, 4, 2): points along each side i (corner i to i + 1), offset across it by Gaussian noise."""
    s = np.linspace(0.15, 0.85, per_side)[:, None]
    out = np.empty((per_side, 4, 2))
    for i in range(4):
        a, b = corners[i], corners[(i + 1) % 4]
        t = (b - a) / np.linalg.norm(b - a)
        out[:, i] = a + s * (b - a) + rng.normal(0.0, noise, (per_side, 1)) * np.array([-t[1], t[0]])
    return out


def test_lines_meet_where_numpys_total_least_squares_lines_meet():
    rng = np.random.default_rng(3)
    camera = PinholeCamera(fx=600.0, fy=610.0, cx=320.0, cy=240.0, width=640, height=480)
    lens = lens_for(camera)
    for _ in range(50):
        true = np.array([[0.0, 0.0], [80.0, 5.0], [85.0, 90.0], [-4.0, 82.0]]) + rng.uniform(150, 300, 2)
        true += rng.normal(0, 3.0, (4, 2))
        points = _sides(true, 30, 0.05, rng)
        good = rng.random((30, 4)) > 0.2  # some profiles not found
        out, ok = np.empty((4, 2)), np.empty(4, dtype=bool)
        _corners_from_sides(points, good, true, 4.0, lens.intrinsics, lens.coefficients, False, MAX_LINE_RMS_PX, out,
                            ok)
        lines = [_tls_line(points[good[:, i], i]) for i in range(4)]
        for i in range(4):  # corner i: side i - 1 meets side i
            expected = np.cross(lines[i - 1], lines[i])
            np.testing.assert_allclose(out[i], expected[:2] / expected[2], atol=1e-9)
        assert ok.all()


def test_a_crooked_or_thin_side_gives_no_line_and_the_corner_keeps_its_start():
    rng = np.random.default_rng(4)
    camera = PinholeCamera(fx=600.0, fy=600.0, cx=320.0, cy=240.0, width=640, height=480)
    lens = lens_for(camera)
    true = np.array([[200.0, 150.0], [300.0, 150.0], [300.0, 250.0], [200.0, 250.0]])
    points = _sides(true, 20, 0.01, rng)
    good = np.ones((20, 4), dtype=bool)
    points[::2, 1, 0] += 2.0  # side 1 (corners 1 -> 2) zigzags: RMS 1 px from any line
    good[3:, 3] = False  # side 3 keeps 3 points: too few for a line
    start = true + 0.3
    out, ok = np.empty((4, 2)), np.empty(4, dtype=bool)
    _corners_from_sides(points, good, start, 4.0, lens.intrinsics, lens.coefficients, False, MAX_LINE_RMS_PX, out, ok)
    # corner i needs sides i - 1 and i: corners 0 and 3 touch side 3, corners 1 and 2 side 1
    assert ok.tolist() == [False, False, False, False]
    np.testing.assert_array_equal(out, start)
    # straightened, side 1 fits again: corners 1 and 2 (sides 0-1, 1-2) are refined, 0 and 3 (side 3) not
    points[::2, 1, 0] -= 2.0
    _corners_from_sides(points, good, start, 4.0, lens.intrinsics, lens.coefficients, False, MAX_LINE_RMS_PX, out, ok)
    assert ok.tolist() == [False, True, True, False]
    np.testing.assert_allclose(out[1:3], true[1:3], atol=0.02)


def test_corners_go_back_through_the_lens():
    rng = np.random.default_rng(5)
    camera = PinholeCamera(fx=600.0, fy=600.0, cx=320.0, cy=240.0, width=640, height=480,
                           distortion=(-0.25, 0.08, 0.001, -0.0008, 0.0))
    lens = lens_for(camera)
    ideal = np.array([[120.0, 90.0], [260.0, 100.0], [250.0, 230.0], [110.0, 220.0]])
    points = _sides(ideal, 25, 0.0, rng)
    good = np.ones((25, 4), dtype=bool)
    imaged = distort_pixels(ideal, camera)
    out, ok = np.empty((4, 2)), np.empty(4, dtype=bool)
    _corners_from_sides(points, good, imaged, 10.0, lens.intrinsics, lens.coefficients, True, MAX_LINE_RMS_PX, out, ok)
    assert ok.all()
    np.testing.assert_allclose(out, imaged, atol=1e-9)
    assert np.max(np.abs(imaged - ideal)) > 5.0  # the lens matters here
