"""Exact area coverage of polygons on a pixel grid: the renderer's fast path (DESIGN §3c).

A sensor's pixel integrates the light over its area. For a pattern whose regions are polygons in the
image (the pattern's outline mapped through the pose and the lens, ``outline.py``), the light a pixel
gets is its background plus, for every region, the region's contrast times the fraction of the
pixel's square the region covers. That fraction is computed exactly, by signed-area accumulation:

- every side of every loop is cut where it crosses a pixel row or column boundary, so each piece lies
  in one pixel's square;
- a piece of height ``dy`` in row j adds ``dy`` to the coverage of every pixel to its right in that
  row: to its own pixel the part of its square right of the piece (``dy`` times the distance from
  the piece's mean x to the square's right side), the rest to the next pixel, and all of it beyond;
- summing those contributions along each row gives each pixel the signed area of the loop's interior
  inside it (a loop traversed the other way gives the negative; loops are oriented by their signed
  area, so holes, given the other way round, subtract).

The sum along rows is done as a 2D integral image (``cv2.integral``) of the contributions minus the
row above's, which is what makes it cheap. Pixel (i, j) is the square [i - 0.5, i + 0.5] ×
[j - 0.5, j + 0.5], OpenCV's convention.
"""

from __future__ import annotations

import cv2
import numpy as np


def _crossings(a0: np.ndarray, a1: np.ndarray, b0: np.ndarray, b1: np.ndarray, limit: int, drawn: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Where the ``drawn`` sides (a0, b0) -> (a1, b1) cross the lines a = k for the integers k in
    [0, ``limit``] strictly between a0 and a1: (side index, parameter t along the side, a there, b there)."""
    lo, hi = np.minimum(a0, a1), np.maximum(a0, a1)
    first = np.maximum(np.floor(lo) + 1.0, 0.0)
    count = np.maximum(np.minimum(np.ceil(hi) - 1.0, float(limit)) - first + 1.0, 0.0).astype(np.intp) * drawn
    side = np.repeat(np.arange(len(a0)), count)
    k = first[side] + (np.arange(len(side)) - np.repeat(np.cumsum(count) - count, count))
    t = (k - a0[side]) / (a1 - a0)[side]
    return side, t, k, b0[side] + t * (b1 - b0)[side]


def chain_loops(sizes: list[int]) -> tuple[np.ndarray, np.ndarray]:
    """Closed loops of ``sizes`` vertices (stored one after the other) as one chain of points.

    Returns (index, side): the vertex index of each point of the chain (every loop's vertices, then
    its first vertex again), and for each point whether the side from it to the next point is one of
    a loop's sides (False: the jump from a loop's end to the next loop's start, or the chain's end).
    """
    index, side = [], []
    start = 0
    for size in sizes:
        index.extend([*range(start, start + size), start])
        side.extend([True] * size + [False])
        start += size
    return np.array(index, dtype=np.intp), np.array(side, dtype=bool)


def signed_areas(uv: np.ndarray, sizes: list[int]) -> np.ndarray:
    """Each loop's signed area (shoelace: positive for a loop clockwise on the image, y pointing down)."""
    index, side = chain_loops(sizes)
    x, y = uv[index, 0], uv[index, 1]
    cross = (x[:-1] * y[1:] - x[1:] * y[:-1]) * side[:-1]
    return 0.5 * np.bincount(np.repeat(np.arange(len(sizes)), np.asarray(sizes) + 1)[:-1], cross,
                             minlength=len(sizes))


def polygon_coverage(points: np.ndarray, weight: np.ndarray, shape: tuple[int, int],
                     background: float = 0.0) -> np.ndarray:
    """``background`` plus Σ over the loops of weight × (signed) area of the loop's interior in each pixel.

    ``points`` (M, 2): the loops' vertices in the region's pixels as one chain (``chain_loops``: each
    loop closed by its first vertex again); ``weight`` (M,): the weight of the side from each point to
    the next (its loop's contrast times its orientation's sign; 0 for the jumps between loops and at
    the end); ``shape``: (rows, columns). Returns float32 (rows, columns). A loop of positive signed
    area (``signed_areas``) adds +weight × its coverage, a negative one −weight ×.
    """
    h, w = shape
    x0, y0 = points[:-1, 0] + 0.5, points[:-1, 1] + 0.5  # pixel i spans [i, i + 1)
    x1, y1 = points[1:, 0] + 0.5, points[1:, 1] + 0.5
    drawn = weight[:-1] != 0.0
    sx, tx, xx, yx = _crossings(x0, x1, y0, y1, w, drawn)
    sy, ty, yy, xy = _crossings(y0, y1, x0, x1, h, drawn)
    # every point of the chain and every crossing of a side, sorted along the chain: consecutive ones
    # bound a piece of a side that lies in one pixel's square (or outside the region)
    m = len(points)
    order = np.argsort(np.concatenate([np.arange(m, dtype=float), sx + 0.5 * tx, sy + 0.5 * ty]), kind="stable")
    side = np.concatenate([np.arange(m), sx, sy])[order[:-1]]
    # clamped to the region: a piece left of it covers its row's whole width, one above, below or
    # right of it nothing (its height or its share of the row is 0)
    x = np.clip(np.concatenate([points[:, 0] + 0.5, xx, xy])[order], 0.0, float(w))
    y = np.clip(np.concatenate([points[:, 1] + 0.5, yx, yy])[order], 0.0, float(h))
    area = (y[:-1] - y[1:]) * weight[side]  # (a side going up has a positive loop's interior to its right)
    xm = 0.5 * (x[:-1] + x[1:])
    col = np.floor(xm)
    # of a piece's cover, its pixel gets the part of its square right of the piece, the next pixels all
    after = area * (xm - col)
    cols = w + 2
    at = np.floor(0.5 * (y[:-1] + y[1:])).astype(np.intp) * cols + col.astype(np.intp)
    # each contribution, and the same taken off the next row: the integral image then sums along rows
    # only (and the background, put in the first pixel, reaches every pixel)
    acc = np.zeros((h + 2) * cols, np.float32)
    acc[0] = background
    np.add.at(acc, np.concatenate([at, at + 1, at + cols, at + (cols + 1)]),
              np.concatenate([area - after, after, after - area, -after], dtype=np.float32))  # (same dtype: fast)
    return np.asarray(cv2.integral(acc.reshape(h + 2, cols)[:h], sdepth=cv2.CV_32F))[1:, 1:w + 1]
