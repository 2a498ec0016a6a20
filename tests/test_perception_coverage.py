"""Exact area coverage of polygons (the renderer's fast path) against dense point sampling and the shoelace area."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from vservo.perception.coverage import chain_loops, polygon_coverage, signed_areas

DENSE = 64  # reference: the fraction of DENSE × DENSE sample points per pixel inside the polygon
DENSE_TOLERANCE = 0.03  # what that fraction can miss of a pixel's area: about 1.4 / DENSE where an edge crosses it


def dense_coverage(loops: list[np.ndarray], shape: tuple[int, int]) -> np.ndarray:
    """The even-odd interior of ``loops`` sampled at DENSE² points per pixel (pixel centres at integers)."""
    h, w = shape
    big = np.zeros((h * DENSE, w * DENSE), np.uint8)
    shift = 8
    # sample point (a, b) of the big image is at pixel ((a + 0.5) / DENSE - 0.5, ...)
    pts = [np.rint(((loop + 0.5) * DENSE - 0.5) * (1 << shift)).astype(np.int32) for loop in loops]
    cv2.fillPoly(big, pts, 1, cv2.LINE_8, shift)
    return np.asarray(cv2.resize(big.astype(np.float32), (w, h), interpolation=cv2.INTER_AREA))


def coverage_of(loops: list[np.ndarray], shape: tuple[int, int], signs: list[float] | None = None) -> np.ndarray:
    sizes = [len(loop) for loop in loops]
    uv = np.vstack(loops)
    areas = signed_areas(uv, sizes)
    index, side = chain_loops(sizes)
    loop_of = np.repeat(np.arange(len(loops)), np.asarray(sizes) + 1)
    # one orientation for all the loops: the sign that makes the first loop's area positive
    weight = np.full(len(index), np.sign(areas[0])) if signs is None else np.asarray(signs, dtype=float)[loop_of]
    return polygon_coverage(uv[index], weight * side, shape)


def star(rng: np.random.Generator, centre: tuple[float, float], r_lo: float, r_hi: float, k: int) -> np.ndarray:
    """A simple, generally non-convex polygon: ``k`` vertices at random radii around ``centre``, at angles
    in order and less than π apart (so it never crosses itself)."""
    angle = 2.0 * np.pi * (np.arange(k) + rng.uniform(-0.4, 0.4, k)) / k + rng.uniform(0.0, 2.0 * np.pi)
    r = rng.uniform(r_lo, r_hi, k)
    return np.asarray(centre) + np.column_stack([r * np.cos(angle), r * np.sin(angle)])


def test_coverage_is_the_area_of_each_pixel_inside_a_polygon():
    rng = np.random.default_rng(3)
    for _ in range(20):
        loop = star(rng, (20.0 + rng.normal(), 15.0 + rng.normal()), 3.0, 12.0, int(rng.integers(3, 15)))
        cov = coverage_of([loop], (30, 40))
        assert cov.dtype == np.float32 and cov.shape == (30, 40)
        x, y = loop[:, 0], loop[:, 1]
        area = 0.5 * abs(np.dot(x, np.roll(y, -1)) - np.dot(np.roll(x, -1), y))
        assert abs(float(cov.sum(dtype=np.float64)) - area) < 1e-3 * area
        assert cov.min() > -1e-5 and cov.max() < 1.0 + 1e-5
        assert np.abs(cov - dense_coverage([loop], (30, 40))).max() < DENSE_TOLERANCE


def test_signed_areas_and_the_background():
    square = np.array([[1.0, 1.0], [4.0, 1.0], [4.0, 3.0], [1.0, 3.0]])  # clockwise on the image (y down)
    assert np.allclose(signed_areas(np.vstack([square, square[::-1] + 5.0]), [4, 4]), [6.0, -6.0])
    cov = polygon_coverage(np.vstack([square, square[:1]]), np.r_[np.ones(4), 0.0], (6, 7), background=110.0)
    assert np.allclose(cov - 110.0, coverage_of([square], (6, 7)), atol=1e-4)
    assert np.allclose(cov[0], 110.0) and np.isclose(cov[2, 2], 111.0)


def test_either_orientation_and_holes_given_the_other_way_round():
    square = np.array([[4.3, 3.7], [25.6, 3.7], [25.6, 21.2], [4.3, 21.2]])
    hole = np.array([[9.1, 8.4], [9.1, 15.9], [18.45, 15.9], [18.45, 8.4]])  # the other way round
    cov = coverage_of([square, hole], (25, 30))
    assert np.abs(cov - dense_coverage([square, hole], (25, 30))).max() < DENSE_TOLERANCE
    assert np.allclose(coverage_of([square[::-1], hole[::-1]], (25, 30)), cov, atol=1e-5)
    # an axis-aligned rectangle's coverage is the product of its overlaps with each pixel, exactly
    x = np.arange(30.0)
    ox = np.clip(np.minimum(x + 0.5, 25.6) - np.maximum(x - 0.5, 4.3), 0.0, None)
    y = np.arange(25.0)
    oy = np.clip(np.minimum(y + 0.5, 21.2) - np.maximum(y - 0.5, 3.7), 0.0, None)
    assert np.abs(coverage_of([square], (25, 30)) - np.outer(oy, ox)).max() < 1e-5
    # per-loop weights: the hole, given the other way round with weight 2, takes off twice its area
    weighted = coverage_of([square, hole], (25, 30), signs=[1.0, 2.0])
    assert np.allclose(weighted, coverage_of([square], (25, 30)) - 2.0 * coverage_of([hole[::-1]], (25, 30)),
                       atol=1e-4)


@pytest.mark.parametrize("offset", [(-12.0, 5.0), (14.0, -9.0), (-30.0, -30.0), (0.0, 0.0)])
def test_polygons_partly_or_wholly_outside_the_region(offset):
    """The region clips: only what lies inside is drawn, and a polygon off the region draws nothing."""
    loop = np.array([[2.2, 1.3], [24.8, 4.1], [21.5, 17.9], [6.0, 20.5], [11.0, 9.0]]) + np.asarray(offset)
    cov = coverage_of([loop], (20, 25))
    assert np.abs(cov - dense_coverage([loop], (20, 25))).max() < DENSE_TOLERANCE
    far = coverage_of([loop + 1e5], (20, 25))
    assert np.abs(far).max() < 1e-6


def test_vertices_on_pixel_boundaries_and_sides_along_them():
    """Integer and half-integer vertices: sides that run along pixel boundaries and meet at corners."""
    loops = [np.array([[1.5, 1.5], [9.5, 1.5], [9.5, 6.5], [1.5, 6.5]]),  # exactly pixels 2..9 x 2..6
             np.array([[12.0, 2.0], [18.0, 2.0], [15.0, 8.0]])]  # integers: pixel centres
    cov = coverage_of([loops[0]], (12, 20))
    expected = np.zeros((12, 20))
    expected[2:7, 2:10] = 1.0
    assert np.abs(cov - expected).max() < 1e-5
    tri = coverage_of([loops[1]], (12, 20))
    assert abs(float(tri.sum()) - 18.0) < 1e-4
    assert np.abs(tri - dense_coverage([loops[1]], (12, 20))).max() < DENSE_TOLERANCE


def test_bad_outlines_are_refused_not_drawn():
    square = np.array([[1.0, 1.0], [4.0, 1.0], [4.0, 4.0], [1.0, 4.0], [1.0, 1.0]])
    weight = np.r_[np.ones(4), 0.0]
    with pytest.raises(ValueError, match="finite"):
        polygon_coverage(np.where(square == 4.0, np.nan, square), weight, (6, 6))
    with pytest.raises(ValueError, match="finite"):
        polygon_coverage(square, np.r_[np.inf, np.ones(3), 0.0], (6, 6))
    with pytest.raises(ValueError, match=r"\(M, 2\) and \(M,\)"):
        polygon_coverage(square, weight[:-1], (6, 6))
