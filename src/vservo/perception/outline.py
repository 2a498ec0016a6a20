"""Where a target's pattern changes grey level: closed loops on its plane, for the renderer's fast path.

The pattern is white inside its texture's rectangle, background outside it, and black inside the
``black`` loops under the even-odd rule (a marker's black cells, merged; or the dots). The renderer
maps the loops' vertices through the pose and the lens each frame and draws them into the image
twice: filled, for the exact level of every pixel away from an edge, and as thick lines, for the
band of pixels an edge may touch, whose values it then averages over their area from the texture.
The lens bends the straight sides of cells, so every side is cut into ``SIDE_PIECES`` pieces; dots
are polygons of ``CIRCLE_VERTICES`` vertices (for a dot 100 px across, they lie within 0.12 px of the
circle; the band's margin allows a pixel).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .patterns import PlanarTarget

SIDE_PIECES = 8  # pieces each side of a cell (or each quarter of the texture's side) is cut into
RECTANGLE_VERTICES = 4 * 4 * SIDE_PIECES  # of the texture rectangle's loop
CIRCLE_VERTICES = 64  # vertices of a dot's polygon
# The band: pixels within BAND_PX // 2 (Chebyshev) of a pixel the thin outline passes through. A pixel's
# subpixel samples and the texels they interpolate reach 1 px from its centre (texels of at most 1/2 px)
# and the thin line lies within 0.5 px of the outline (plus the pieces' sag and rounding, < 0.15 px), so
# every pixel an edge can touch is within 1 of a line pixel.
BAND_PX = 3
SHIFT = 4  # fractional bits of the outline's vertices when drawn
MAX_DRAWN_PX = 1.0e6  # outline vertices farther than this from the region are left to the image path


@dataclass(frozen=True)
class Outline:
    """The black loops of a pattern, in the coordinates of its drawn target's plane (m)."""

    black: list[np.ndarray]  # closed loops (m_i, 2), even-odd interior black

    def rectangle(self, size_m: tuple[float, float]) -> np.ndarray:
        """The closed loop (RECTANGLE_VERTICES, 2) of a texture rectangle of ``size_m`` centred on the origin."""
        w, h = 0.5 * size_m[0], 0.5 * size_m[1]
        corners = np.array([[-w, -h], [w, -h], [w, h], [-w, h]])
        return _subdivide(corners, 4 * SIDE_PIECES)


def _subdivide(loop: np.ndarray, pieces: int) -> np.ndarray:
    """A closed polygon with each side cut into ``pieces`` (the last vertex is not repeated)."""
    nxt = np.roll(loop, -1, axis=0)
    t = (np.arange(pieces) / pieces)[None, :, None]
    return (loop[:, None, :] + t * (nxt - loop)[:, None, :]).reshape(-1, 2)


def _cell_loops(black: np.ndarray) -> list[list[tuple[int, int]]]:
    """Closed loops of grid vertices (column, row) along the boundary of the True cells of ``black`` (k×k).

    Each boundary side is directed with the black cell on the same hand, so every vertex has as many
    sides leaving as arriving and the sides chain into closed loops (two cells touching at a corner
    give a vertex that two loops pass through)."""
    k_rows, k_cols = black.shape

    def is_black(j: int, i: int) -> bool:
        return 0 <= j < k_rows and 0 <= i < k_cols and bool(black[j, i])

    leaving: dict[tuple[int, int], list[tuple[int, int]]] = {}
    for j in range(k_rows):
        for i in range(k_cols):
            if not black[j, i]:
                continue
            tl, tr, br, bl = (i, j), (i + 1, j), (i + 1, j + 1), (i, j + 1)
            for (a, b), (nj, ni) in (((tl, tr), (j - 1, i)), ((tr, br), (j, i + 1)),
                                     ((br, bl), (j + 1, i)), ((bl, tl), (j, i - 1))):
                if not is_black(nj, ni):
                    leaving.setdefault(a, []).append(b)
    loops = []
    while leaving:
        start = next(iter(leaving))
        loop, at = [start], start
        while True:
            nexts = leaving[at]
            b = nexts.pop()
            if not nexts:
                del leaving[at]
            if b == start:
                break
            loop.append(b)
            at = b
        loops.append(loop)
    return loops


def pattern_outline(drawn: PlanarTarget) -> Outline:
    """The black loops of ``drawn`` (the renderer's drawn target: an axis-aligned marker, or dots)."""
    if drawn.kind == "aruco":
        assert drawn.cells is not None
        k = drawn.cells.shape[0]
        tl, tr, br, bl = drawn.points_p
        xs = np.linspace(0.5 * (tl[0] + bl[0]), 0.5 * (tr[0] + br[0]), k + 1)  # the grid, as the texture draws it
        ys = np.linspace(0.5 * (tl[1] + tr[1]), 0.5 * (bl[1] + br[1]), k + 1)
        loops = [_subdivide(np.array([[xs[i], ys[j]] for i, j in loop]), SIDE_PIECES)
                 for loop in _cell_loops(drawn.cells < 0.5)]
        return Outline(black=loops)
    angle = 2.0 * np.pi * np.arange(CIRCLE_VERTICES) / CIRCLE_VERTICES
    circle = drawn.dot_radius_m * np.column_stack([np.cos(angle), np.sin(angle)])
    return Outline(black=[centre + circle for centre in drawn.points_p])


def draw_outline(uv: np.ndarray, splits: np.ndarray, size: tuple[int, int], levels: tuple[int, int, int],
                 bad: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(levels, band) over a region of ``size`` (rows, columns) from the outline's vertices ``uv`` (P, 2)
    in the region's pixels: the texture's rectangle, then the black loops (``np.split`` at ``splits``).

    Levels (float32): (background, white, black) ``levels`` by the even-odd rule, exact at every pixel
    the band leaves out; band (uint8): nonzero at the pixels an edge may touch. ``bad`` pixels (the lens
    model cannot undo them) are background and not in the band.
    """
    loops = np.split(np.rint(uv * (1 << SHIFT)).astype(np.int32), splits)
    background, white, black = levels
    out = np.full(size, background, np.uint8)
    cv2.fillPoly(out, loops[:1], white, cv2.LINE_8, SHIFT)
    cv2.fillPoly(out, loops[1:], black, cv2.LINE_8, SHIFT)  # even-odd: the black cells, merged
    line = np.zeros(size, np.uint8)
    cv2.polylines(line, loops, True, 255, 1, cv2.LINE_8, SHIFT)
    band = cv2.dilate(line, _BAND_KERNEL)
    if bad is not None:
        out[bad] = background
        band[bad] = 0
    return out.astype(np.float32), band


_BAND_KERNEL = np.ones((BAND_PX, BAND_PX), np.uint8)
