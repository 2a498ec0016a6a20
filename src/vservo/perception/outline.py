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

from .compiled import compiled
from .coverage import chain_loops, signed_areas
from .lens import distort_xy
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


def apply_homography(H: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """A 3×3 projective map applied to (n, 2) points."""
    p = np.column_stack([xy, np.ones(len(xy))]) @ H.T
    return p[:, :2] / p[:, 2:3]


@compiled()
def _to_camera(plane_to_camera: np.ndarray, px: float, py: float) -> tuple[float, float, float]:
    """A point (px, py, 1) on a plane through its plane -> camera map: its normalised x, y and its depth."""
    m = plane_to_camera
    z = m[2, 0] * px + m[2, 1] * py + m[2, 2]
    return (m[0, 0] * px + m[0, 1] * py + m[0, 2]) / z, (m[1, 0] * px + m[1, 1] * py + m[1, 2]) / z, z


@compiled()
def _project(chain: np.ndarray, plane_to_camera: np.ndarray, lens: np.ndarray, fx: float, fy: float, cx: float,
             cy: float, out: np.ndarray) -> float:
    m = plane_to_camera
    k1, k2, p1, p2, k3 = lens[0], lens[1], lens[2], lens[3], lens[4]
    distorted = k1 != 0.0 or k2 != 0.0 or p1 != 0.0 or p2 != 0.0 or k3 != 0.0
    far = 0.0
    for i in range(chain.shape[0]):
        x, y, _ = _to_camera(m, chain[i, 0], chain[i, 1])
        if distorted:
            x, y = distort_xy(x, y, k1, k2, p1, p2, k3)
        u, v = x * fx + cx, y * fy + cy
        out[i, 0], out[i, 1] = u, v
        if not (abs(u) < math.inf and abs(v) < math.inf):  # (NaN as well)
            return math.inf
        far = max(far, abs(u), abs(v))
    return far


@compiled()
def depth_and_reach(points: np.ndarray, plane_to_camera: np.ndarray) -> tuple[float, float]:
    """Of points (x, y, 1) on a plane (n, 3) seen through its plane -> camera map: the smallest depth and
    the largest r² = x² + y² of their normalised coordinates (meaningful when that depth is positive)."""
    m = plane_to_camera
    z_min, r2_max = math.inf, 0.0
    for i in range(points.shape[0]):
        x, y, z = _to_camera(m, points[i, 0], points[i, 1])
        z_min = min(z_min, z)
        r2_max = max(r2_max, x * x + y * y)
    return z_min, r2_max


def project_to_image(chain: np.ndarray, plane_to_camera: np.ndarray, lens: np.ndarray, focal: tuple[float, float],
                     centre: tuple[float, float]) -> tuple[np.ndarray, float]:
    """Points (x, y, 1) on a plane (M, 3), its plane -> camera map (3×3), through the lens (k1 k2 p1 p2 k3;
    all 0: none) and the intrinsics: their pixels (M, 2) and the largest |coordinate| (inf if not finite)."""
    out = np.empty((len(chain), 2))
    far = _project(np.ascontiguousarray(chain, dtype=float), np.ascontiguousarray(plane_to_camera, dtype=float),
                   np.ascontiguousarray(lens, dtype=float), float(focal[0]), float(focal[1]), float(centre[0]),
                   float(centre[1]), out)
    return out, float(far)


@dataclass(frozen=True)
class Polygons:
    """The pattern's outline on the target's plane as the exact path draws it (``coverage.py``)."""

    chain: np.ndarray  # (M, 3) the rectangle's loop, then the black loops', as one chain (``coverage.chain_loops``)
    corners: np.ndarray  # (4, 3) the rectangle's corners; (x, y, 1) on the target's plane
    contrast: np.ndarray  # (M,) per side: its loop's contrast, signed so that the loop's interior on the plane gets it
    plane_area: float  # the rectangle's signed area on the plane (its sign: the plane's orientation)
    rectangle: int  # the rectangle loop's vertices (the chain's first ones)
    pieces: int  # each side of a cell cut into this many
    longest_m: float  # the longest of its sides on the plane, m


def outline_polygons(drawn: PlanarTarget, to_plane: np.ndarray, pieces: int, white: float, black: float
                     ) -> Polygons:
    """The rectangle of ``drawn`` (contrast ``white`` on the background) and its black loops (``black``
    on the white), mapped onto the target's plane by the homography ``to_plane``, each side of a cell
    cut into ``pieces``; a side's contrast is signed so that its loop's interior gets it (holes,
    given the other way round, take it off)."""
    outline = pattern_outline(drawn, pieces)
    rectangle = outline.rectangle(drawn.extent_m)
    sizes = [len(rectangle)] + [len(loop) for loop in outline.black]  # the rectangle first
    vertices = apply_homography(to_plane, np.vstack([rectangle, *outline.black]))
    areas = signed_areas(vertices, sizes)
    index, side = chain_loops(sizes)
    loop_of = np.repeat(np.arange(len(sizes)), np.asarray(sizes) + 1)
    contrast = np.where(loop_of == 0, white * np.sign(areas[0]), black * np.sign(areas[1:].sum())) * side
    n = sizes[0]
    chain = vertices[index]
    longest = float(np.max(np.linalg.norm(np.diff(chain, axis=0), axis=1)[side[:-1]]))
    return Polygons(np.column_stack([chain, np.ones(len(chain))]), np.column_stack([vertices[:n:n // 4], np.ones(4)]),
                    contrast, float(areas[0]), n, pieces, longest)


def side_pieces(longest_m: float, z_near: float, r2: float, focal_px: float, bend: float, tolerance_px: float,
                most: int) -> int:
    """Into how many pieces to cut each side (the longest ``longest_m`` on the plane) for a view whose
    rectangle's nearest depth is ``z_near`` and whose corners reach r² ``r2`` (normalised): the fewest,
    a power of 2 up to ``most``, that keep the chords within ``tolerance_px`` of the curves a lens of
    bend ``bend`` there makes of the sides (``lensmap.lens_bends``; inf: ``most``; 0: 1).

    A side of length L, both ends in front at depth >= z_near and within radius r of the axis, spans
    at most L (1 + r) / z_near in normalised coordinates; a chord of length ℓ there strays at most
    bend · ℓ² / 8 from the lens's curve, focal_px times that in pixels.
    """
    if not math.isfinite(bend):
        return most
    span = longest_m * (1.0 + math.sqrt(r2)) / z_near
    needed = span * math.sqrt(focal_px * bend / (8.0 * tolerance_px))
    pieces = 1
    while pieces < needed and pieces < most:
        pieces *= 2
    return pieces

