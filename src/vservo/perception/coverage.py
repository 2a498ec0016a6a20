"""Exact area coverage of polygons on a pixel grid: the renderer's fast path (docs/perception.md).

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

The pieces are found by walking each side through the pixel squares it crosses, in one compiled loop
(Numba): each adds its share of cover to two pixels and takes it off the same two of the next row,
and a 2D integral image (``cv2.integral``) of those contributions then sums them along the rows
only. Pixel (i, j) is the square [i - 0.5, i + 0.5] × [j - 0.5, j + 0.5], OpenCV's convention.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from .compiled import compiled


@compiled()
def _add_piece(acc: np.ndarray, xa: float, ya: float, xb: float, yb: float, weight: float) -> None:
    """One piece of a side, (xa, ya) -> (xb, yb) within one pixel's square (clamped to the region):
    its cover, ``weight`` per unit of area, to its pixel and the next one in its row, and the same
    taken off the row below."""
    area = (ya - yb) * weight  # (a side going up has a positive loop's interior to its right)
    if area == 0.0:
        return
    xm = 0.5 * (xa + xb)
    col = math.floor(xm)
    row = math.floor(0.5 * (ya + yb))
    after = area * (xm - col)  # of its cover, its pixel gets the part of its square right of the piece
    c = int(col)
    r = int(row)
    acc[r, c] += area - after
    acc[r, c + 1] += after
    acc[r + 1, c] -= area - after
    acc[r + 1, c + 1] -= after


@compiled()
def _first_last(a0: float, a1: float, limit: int) -> tuple[float, float, float]:
    """The integers k in [0, ``limit``] strictly between a0 and a1, in the order a side from a0 to a1
    meets them: (first, step, count)."""
    if a1 > a0:
        first, last = max(math.floor(a0) + 1.0, 0.0), min(math.ceil(a1) - 1.0, float(limit))
        return first, 1.0, max(last - first + 1.0, 0.0)
    if a1 < a0:
        first, last = min(math.ceil(a0) - 1.0, float(limit)), max(math.floor(a1) + 1.0, 0.0)
        return first, -1.0, max(first - last + 1.0, 0.0)
    return 0.0, 0.0, 0.0


@compiled()
def _accumulate(points: np.ndarray, weight: np.ndarray, h: int, w: int, acc: np.ndarray) -> None:
    """Every drawn side's pieces into ``acc`` ((h + 2) × (w + 2)); points in pixels, pixel i spanning [i, i + 1)."""
    fw, fh = float(w), float(h)
    for i in range(points.shape[0] - 1):
        wt = weight[i]
        if wt == 0.0:
            continue
        xa, ya = points[i, 0] + 0.5, points[i, 1] + 0.5
        xb, yb = points[i + 1, 0] + 0.5, points[i + 1, 1] + 0.5
        dx, dy = xb - xa, yb - ya
        kx, sx, nx = _first_last(xa, xb, w)  # the column lines it crosses inside the region
        ky, sy, ny = _first_last(ya, yb, h)  # ... and the row lines
        px, py = min(max(xa, 0.0), fw), min(max(ya, 0.0), fh)
        while nx > 0.0 or ny > 0.0:  # the next crossing along the side (of a column line first, on a tie)
            tx = (kx - xa) / dx if nx > 0.0 else math.inf
            ty = (ky - ya) / dy if ny > 0.0 else math.inf
            if tx <= ty:
                qx, qy = kx, ya + tx * dy
                kx += sx
                nx -= 1.0
            else:
                qx, qy = xa + ty * dx, ky
                ky += sy
                ny -= 1.0
            # clamped to the region: a piece left of it covers its row's whole width, one above, below or
            # right of it nothing (its height, or its share of the row, is 0)
            qx, qy = min(max(qx, 0.0), fw), min(max(qy, 0.0), fh)
            _add_piece(acc, px, py, qx, qy, wt)
            px, py = qx, qy
        _add_piece(acc, px, py, min(max(xb, 0.0), fw), min(max(yb, 0.0), fh), wt)  # the last piece, to its end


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
    h, w = int(shape[0]), int(shape[1])
    points = np.ascontiguousarray(points, dtype=np.float64)
    weight = np.ascontiguousarray(weight, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 2 or weight.shape != (len(points),):
        raise ValueError(f"points, weight: expected (M, 2) and (M,), got {points.shape} and {weight.shape}")
    if not (np.isfinite(points).all() and np.isfinite(weight).all()):  # (the kernel indexes by them)
        raise ValueError("points, weight: expected finite values")
    acc = np.zeros((h + 2, w + 2), np.float32)
    acc[0, 0] = background  # (the integral image takes it to every pixel)
    _accumulate(points, weight, h, w, acc)
    return np.asarray(cv2.integral(acc[:h], sdepth=cv2.CV_32F))[1:, 1:w + 1]
