"""The true lens as maps over the image, computed once per camera and shared by every renderer of it.

For every pixel of the true (distorted) image: the ideal pinhole pixel it sees (OpenCV's iterative
undistortion, kept only where it converges to ``UNDISTORT_TOLERANCE_PX``), the map's derivatives
(for the subpixel samples of edge pixels) and fixed-point maps for ``cv2.remap``. Undistorting the
307,200 pixels of a 640×480 frame costs about 0.1 s, which a 6 s closed-loop run used to pay again
for each run; runs of the same camera now share one copy (an LRU of ``CACHE_SIZE`` lenses; the
arrays are read-only).
"""

from __future__ import annotations

import math
from collections import OrderedDict
from dataclasses import dataclass

import cv2
import numpy as np

from ..camera import PinholeCamera
from .lens import distort_normalised, distort_pixels, undistort_pixels

UNDISTORT_TOLERANCE_PX = 0.01  # pixels whose undistortion does not converge this well show background
NOWHERE = -2.0e4  # ideal coordinate of the pixels the lens model cannot undo (fits cv2's int16 maps)
OUTLINE_FOLD_FRACTION = 0.8  # outline vertices are mapped through the lens up to this fraction of its fold's r²
CANVAS_MARGIN_PX = 4  # background border of the ideal canvas around every ideal pixel the camera sees
COARSE_STEP = 8  # step of the coarse grid used to find the region a distorted target covers
BEND_REACH = 2.0  # the lens's bend is bounded out to this many times the radius the camera sees (or its fold)
BEND_GRID = 81  # points along each axis of the grid the bend is taken over
BEND_LEVELS = 16  # discs (of equal steps in r²) the bend is bounded over
CACHE_SIZE = 4


@dataclass(frozen=True)
class LensMaps:
    """One camera's lens over its image (see the module docstring); build with ``lens_maps``."""

    grid: np.ndarray  # (H, W, 2) float32 ideal pixel of each image pixel (NOWHERE where not undone)
    bad: np.ndarray | None  # (H, W) bool: pixels whose undistortion does not converge; None if none
    ideal_range: tuple[np.ndarray, np.ndarray]  # min and max ideal pixel some image pixel sees
    r2_seen: float  # largest normalised r² of an ideal point some pixel sees
    r2_outline: float  # largest r² at which the forward lens model is trusted (monotonic radially)
    canvas_origin: tuple[int, int]  # ideal pixel of the canvas's corner
    canvas_shape: tuple[int, int]  # (rows, columns) of an ideal canvas holding every ideal pixel seen
    fixed: tuple[np.ndarray, np.ndarray]  # the map into that canvas, cv2.convertMaps fixed point
    rows: np.ndarray  # (H·W, 7) float32 per pixel (row-major): ideal x, y, dx/du, dx/dv, dy/du, dy/dv, 1
    coarse: np.ndarray  # grid[::COARSE_STEP, ::COARSE_STEP]
    r2_bend: float  # the bend below holds for ideal points up to this normalised r²
    bends: np.ndarray  # (BEND_LEVELS,) bounds on |d²f/ds²| of the lens map f along straight lines (``lens_bends``)


def lens_bends(dist: np.ndarray, r2_max: float) -> np.ndarray:
    """Bounds on how much the lens bends straight lines (normalised coordinates): entry i holds within
    the disc r² <= r2_max · (i + 1) / BEND_LEVELS.

    For f the lens map (ideal -> distorted), the largest sqrt(‖H_x‖² + ‖H_y‖²) over the disc, H the
    Hessians of its two components (spectral norms, by central differences on a grid), times 1.25
    for the grid's spacing. A chord of length ℓ between two mapped points of a disc then stays
    within bend · ℓ² / 8 of the curve the lens makes of the straight segment (which stays in the disc).
    """
    if not np.any(np.asarray(dist) != 0.0) or not r2_max > 0.0:
        return np.zeros(BEND_LEVELS)
    r = math.sqrt(r2_max)
    g = np.linspace(-r, r, BEND_GRID)
    xx, yy = np.meshgrid(g, g)
    r2 = (xx * xx + yy * yy).ravel()
    p = np.column_stack([xx.ravel(), yy.ravel()])
    h = 1e-4 * max(r, 1.0)

    def at(dx: float, dy: float) -> np.ndarray:
        return distort_normalised(p + np.array([dx, dy]), dist)

    f0 = at(0.0, 0.0)
    fxx = (at(h, 0.0) - 2.0 * f0 + at(-h, 0.0)) / (h * h)
    fyy = (at(0.0, h) - 2.0 * f0 + at(0.0, -h)) / (h * h)
    fxy = (at(h, h) - at(h, -h) - at(-h, h) + at(-h, -h)) / (4.0 * h * h)
    norms = []
    for c in (0, 1):  # the spectral norm of the symmetric [[fxx, fxy], [fxy, fyy]]
        mean, half = 0.5 * (fxx[:, c] + fyy[:, c]), np.hypot(0.5 * (fxx[:, c] - fyy[:, c]), fxy[:, c])
        norms.append(np.abs(mean) + half)
    local = np.hypot(norms[0], norms[1])
    # a grid point just outside a disc still bounds the bend inside it, to within the grid's spacing
    spacing2 = (g[1] - g[0]) ** 2
    levels = r2_max * (np.arange(BEND_LEVELS) + 1.0) / BEND_LEVELS
    return np.array([1.25 * float(local[r2 <= (math.sqrt(level) + 2.0 * math.sqrt(spacing2)) ** 2].max())
                     for level in levels])


def bend_within(maps: LensMaps, r2: float) -> float:
    """The bound of ``lens_bends`` for the smallest of its discs holding r² <= ``r2`` (inf beyond them)."""
    if r2 > maps.r2_bend:
        return math.inf
    i = min(BEND_LEVELS - 1, max(0, math.ceil(r2 / maps.r2_bend * BEND_LEVELS - 1e-12) - 1))
    return float(maps.bends[i])


def radial_fold_r2(dist: np.ndarray) -> float:
    """The smallest r² > 0 where the radial map r (1 + k1 r² + k2 r⁴ + k3 r⁶) stops increasing (inf: never)."""
    k1, k2, k3 = float(dist[0]), float(dist[1]), float(dist[4])
    roots = np.roots([7.0 * k3, 5.0 * k2, 3.0 * k1, 1.0]) if (k1, k2, k3) != (0.0, 0.0, 0.0) else np.zeros(0)
    real = [float(u.real) for u in np.atleast_1d(roots) if abs(u.imag) < 1e-12 and u.real > 0.0]
    return min(real) if real else math.inf


def _compute(camera: PinholeCamera, dist: np.ndarray) -> LensMaps:
    height, width = int(camera.height), int(camera.width)
    vv, uu = np.mgrid[0:height, 0:width].astype(np.float64)
    uv = np.column_stack([uu.ravel(), vv.ravel()])
    ideal = undistort_pixels(uv, camera, dist)
    back = distort_pixels(ideal, camera, dist)
    bad = ~(np.linalg.norm(back - uv, axis=1) <= UNDISTORT_TOLERANCE_PX)
    ideal[bad] = NOWHERE  # never inside a pattern: these pixels show background
    grid = ideal.reshape(height, width, 2).astype(np.float32)
    valid = ideal[~bad]
    ideal_range = (valid.min(axis=0), valid.max(axis=0)) if valid.size else (np.zeros(2), -np.ones(2))
    seen = camera.to_normalised(valid)
    r2_seen = float(np.max(np.sum(seen * seen, axis=1))) if valid.size else -1.0
    lo, hi = ideal_range
    m = CANVAS_MARGIN_PX
    ox, oy = math.floor(lo[0]) - m, math.floor(lo[1]) - m
    cw, ch = max(1, math.ceil(hi[0]) + m + 2 - ox), max(1, math.ceil(hi[1]) + m + 2 - oy)
    fixed = cv2.convertMaps(grid[..., 0] - np.float32(ox), grid[..., 1] - np.float32(oy), cv2.CV_16SC2)
    dx_dv, dx_du = np.gradient(grid[..., 0])
    dy_dv, dy_du = np.gradient(grid[..., 1])
    rows = np.stack([grid[..., 0], grid[..., 1], dx_du, dx_dv, dy_du, dy_dv, np.ones_like(dx_du)], axis=-1)
    r2_outline = max(r2_seen, OUTLINE_FOLD_FRACTION * radial_fold_r2(dist))
    r2_bend = min(r2_outline, BEND_REACH * BEND_REACH * max(r2_seen, 0.0))
    maps = LensMaps(grid=grid, bad=bad.reshape(height, width) if bad.any() else None, ideal_range=ideal_range,
                    r2_seen=r2_seen, r2_outline=r2_outline, r2_bend=r2_bend, bends=lens_bends(dist, r2_bend),
                    canvas_origin=(ox, oy), canvas_shape=(ch, cw), fixed=fixed,
                    rows=np.ascontiguousarray(rows.reshape(-1, 7), dtype=np.float32),
                    coarse=grid[::COARSE_STEP, ::COARSE_STEP])
    for a in (maps.grid, maps.bad, *maps.ideal_range, *maps.fixed, maps.rows):
        if a is not None:
            a.flags.writeable = False
    return maps


_CACHE: OrderedDict[tuple[float, ...], LensMaps] = OrderedDict()


def lens_maps(camera: PinholeCamera, dist: np.ndarray) -> LensMaps:
    """The maps of ``camera``'s intrinsics with the lens ``dist`` (k1 k2 p1 p2 k3), cached."""
    d = np.asarray(dist, dtype=float)
    key = (float(camera.width), float(camera.height), *np.asarray(camera.K, dtype=float).ravel().tolist(),
           *d.tolist())
    hit = _CACHE.get(key)
    if hit is None:
        hit = _compute(camera, d)
        _CACHE[key] = hit
        while len(_CACHE) > CACHE_SIZE:
            _CACHE.popitem(last=False)
    _CACHE.move_to_end(key)
    return hit
