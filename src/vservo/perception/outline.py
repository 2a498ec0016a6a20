"""Where a target's pattern changes grey level: closed loops on its plane, for the renderer's fast path.

The pattern is white inside its rectangle, background outside it, and black inside the ``black``
loops (a marker's black cells, merged; or the dots). The renderer maps the loops' vertices through
the pose and the lens each frame and gives every pixel the exact area of each region inside it
(``coverage.py``). The lens bends the straight sides of cells, so every side is cut into pieces
(``pieces``: as many as the view needs, the renderer's choice; ``lensmap.LensMaps.bend``); a dot is
the polygon of ``CIRCLE_VERTICES`` vertices with the disc's area (for a dot 100 px across, its sides
stay within 0.04 px of the circle).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .patterns import PlanarTarget

DOTS_RECTANGLE_CUTS = 4  # a dot pattern's rectangle: each side cut into quarters (then each into ``pieces``)
CIRCLE_VERTICES = 64  # vertices of a dot's polygon
MAX_DRAWN_PX = 1.0e6  # outline vertices farther than this from the image are left to the sampled path


@dataclass(frozen=True)
class Outline:
    """The black loops of a pattern, in the coordinates of its drawn target's plane (m)."""

    black: list[np.ndarray]  # closed loops (m_i, 2), each with the black on the same hand: their signed areas add up
    pieces: int  # each side of a cell is cut into this many
    rectangle_cuts: int  # each side of the rectangle into this many times ``pieces`` (a marker's: about a cell each)

    def rectangle(self, size_m: tuple[float, float]) -> np.ndarray:
        """The closed loop (4 · rectangle_cuts · pieces, 2) of a rectangle of ``size_m`` centred on the origin."""
        w, h = 0.5 * size_m[0], 0.5 * size_m[1]
        corners = np.array([[-w, -h], [w, -h], [w, h], [-w, h]])
        return _subdivide(corners, self.rectangle_cuts * self.pieces)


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


def pattern_outline(drawn: PlanarTarget, pieces: int = 1) -> Outline:
    """The black loops of ``drawn`` (the renderer's drawn target: an axis-aligned marker, or dots), each
    side of a cell cut into ``pieces``."""
    if drawn.kind == "aruco":
        assert drawn.cells is not None
        k = drawn.cells.shape[0]
        tl, tr, br, bl = drawn.points_p
        xs = np.linspace(0.5 * (tl[0] + bl[0]), 0.5 * (tr[0] + br[0]), k + 1)  # the grid, as the texture draws it
        ys = np.linspace(0.5 * (tl[1] + tr[1]), 0.5 * (bl[1] + br[1]), k + 1)
        loops = [_subdivide(np.array([[xs[i], ys[j]] for i, j in loop]), pieces)
                 for loop in _cell_loops(drawn.cells < 0.5)]
        cell = min(abs(xs[1] - xs[0]), abs(ys[1] - ys[0]))
        return Outline(black=loops, pieces=pieces, rectangle_cuts=max(1, math.ceil(max(drawn.extent_m) / cell - 1e-9)))
    angle = 2.0 * np.pi * np.arange(CIRCLE_VERTICES) / CIRCLE_VERTICES
    # the polygon of the disc's area (its vertices just outside the circle, its sides' middles inside)
    radius = drawn.dot_radius_m * np.sqrt(2.0 * np.pi / (CIRCLE_VERTICES * np.sin(2.0 * np.pi / CIRCLE_VERTICES)))
    circle = radius * np.column_stack([np.cos(angle), np.sin(angle)])
    return Outline(black=[centre + circle for centre in drawn.points_p], pieces=pieces,
                   rectangle_cuts=DOTS_RECTANGLE_CUTS)
