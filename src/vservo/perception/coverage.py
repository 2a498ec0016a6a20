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


def _crossings(a0: np.ndarray, a1: np.ndarray, b0: np.ndarray, b1: np.ndarray, limit: int
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Where the sides (a0, b0) -> (a1, b1) cross the lines a = k for the integers k in [0, ``limit``]
    strictly between a0 and a1: (side index, parameter t along the side, a there, b there)."""
    lo, hi = np.minimum(a0, a1), np.maximum(a0, a1)
    first = np.maximum(np.floor(lo) + 1.0, 0.0)
    count = np.maximum(np.minimum(np.ceil(hi) - 1.0, float(limit)) - first + 1.0, 0.0).astype(np.intp)
    side = np.repeat(np.arange(len(a0)), count)
    k = first[side] + (np.arange(len(side)) - np.repeat(np.cumsum(count) - count, count))
    t = (k - a0[side]) / (a1 - a0)[side]
    return side, t, k, b0[side] + t * (b1 - b0)[side]


def loop_successors(splits: np.ndarray, count: int) -> np.ndarray:
    """For the ``count`` vertices of closed loops (split at ``splits``, as ``np.split``), each vertex's next."""
    nxt = np.arange(1, count + 1)
    starts = np.concatenate([[0], splits])
    ends = np.concatenate([splits, [count]])
    nxt[ends - 1] = starts
    return nxt


def signed_areas(uv: np.ndarray, nxt: np.ndarray, loop_of: np.ndarray, loops: int) -> np.ndarray:
    """Each loop's signed area (shoelace: positive for a loop clockwise on the image, y pointing down)."""
    x, y = uv[:, 0], uv[:, 1]
    cross = x * y[nxt] - x[nxt] * y
    return 0.5 * np.bincount(loop_of, cross, minlength=loops)


def polygon_coverage(uv: np.ndarray, nxt: np.ndarray, weight: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Σ over the sides' loops of weight × (signed) area of the loop's interior in each pixel.

    ``uv`` (P, 2): the loops' vertices in the region's pixels; ``nxt`` (P,): each vertex's successor
    on its loop (``loop_successors``); ``weight`` (P,): the weight of the side from each vertex (its
    loop's contrast times its orientation's sign); ``shape``: (rows, columns). Returns float32.
    A loop of positive signed area (``signed_areas``) adds +weight × its coverage, a negative one −weight ×.
    """
    h, w = shape
    x0, y0 = uv[:, 0] + 0.5, uv[:, 1] + 0.5  # pixel i spans [i, i + 1)
    x1, y1 = x0[nxt], y0[nxt]
    n = len(x0)
    sx, tx, xx, yx = _crossings(x0, x1, y0, y1, w)
    sy, ty, yy, xy = _crossings(y0, y1, x0, x1, h)
    # every side's start, its crossings and its end, sorted by side and then along it: consecutive
    # points of one side bound a piece that lies in one pixel's square (or outside the region)
    side = np.concatenate([np.arange(n), sx, sy, np.arange(n)])
    order = np.argsort(side + 0.5 * np.concatenate([np.zeros(n), tx, ty, np.ones(n)]), kind="stable")
    side = side[order]
    # clamped to the region: a piece left of it covers its row's whole width, one above, below or
    # right of it nothing (its height or its share of the row is 0)
    x = np.clip(np.concatenate([x0, xx, xy, x1])[order], 0.0, float(w))
    y = np.clip(np.concatenate([y0, yx, yy, y1])[order], 0.0, float(h))
    area = (y[:-1] - y[1:]) * weight[side[:-1]]  # (a side going up has a positive loop's interior to its right)
    area[side[:-1] != side[1:]] = 0.0  # from one side's end to the next side's start: not a piece
    xm = 0.5 * (x[:-1] + x[1:])
    col = np.floor(xm)
    # of a piece's cover, its pixel gets the part of its square right of the piece, the next pixels all
    after = area * (xm - col)
    cols = w + 2
    at = np.floor(0.5 * (y[:-1] + y[1:])).astype(np.intp) * cols + col.astype(np.intp)
    # each contribution, and the same taken off the next row: the integral image then sums along rows only
    sums = np.bincount(np.concatenate([at, at + 1, at + cols, at + (cols + 1)]),
                       np.concatenate([area - after, after, after - area, -after]), minlength=(h + 2) * cols)
    acc = sums.astype(np.float32).reshape(h + 2, cols)
    return np.asarray(cv2.integral(acc[:h], sdepth=cv2.CV_32F))[1:, 1:w + 1]
