"""What the target looks like on its plane: a square marker or dots, with a white border (docs/perception.md).

``target_texture(problem)`` gives the pattern as an 8-bit grey image, the pose of its plane and its
size; the renderer of this package and the MuJoCo twin both paint the target plane with it.

The texture's frame ``oMp`` sits at the texture's centre: x along the image's columns (to the right),
y along its rows (down), z = x × y pointing away from the printed side (the printed side faces -z,
towards the camera at the goal). Texel (row j, column i) covers the plane square
``[i/ppm - w/2, (i+1)/ppm - w/2] × [j/ppm - h/2, (j+1)/ppm - h/2]`` (ppm = texels per metre), and its
grey level is the exact fraction of it the pattern leaves white (box-filtered, so its edges are
where the geometry says to a small fraction of a texel).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
import pinocchio as pin

from ..errors import ProblemError
from ..problem import Problem

WHITE = 255.0
# White quiet zone around a marker, in marker cells (detectors need at least one).
MARKER_BORDER_CELLS = 2.0
# White margin around the outermost dots, in dot radii.
DOT_BORDER_RADII = 3.0
# Texels along the longer side when px_per_m is not given.
DEFAULT_TEXELS = 1024
# Largest distance of a target point from the fitted plane, relative to the target's extent.
PLANAR_TOLERANCE = 2e-3


@dataclass(frozen=True)
class PlanarTarget:
    """The target's plane and pattern, resolved from a problem (shared by the texture and the renderer)."""

    kind: str  # "aruco" | "dots"
    oMp: pin.SE3  # texture frame (see the module docstring)
    extent_m: tuple[float, float]  # (w, h) of the pattern with its border, before rounding to whole texels
    points_p: np.ndarray  # (n, 2) the [target] points in plane coordinates (x, y), m
    cells: np.ndarray | None  # (k, k) marker bits with its black border, 1 = white (aruco only)
    dot_radius_m: float

    def texture_size(self, px_per_m: float) -> tuple[int, int]:
        """(width, height) in texels of the texture at ``px_per_m``."""
        w, h = (max(1, math.ceil(e * px_per_m - 1e-6)) for e in self.extent_m)
        return (w, h)

    def size_m(self, px_per_m: float) -> tuple[float, float]:
        """The texture's size on the plane, m (whole texels, so slightly more than ``extent_m``)."""
        width, height = self.texture_size(px_per_m)
        return (width / px_per_m, height / px_per_m)

    def texel_to_plane(self, px_per_m: float) -> np.ndarray:
        """3×3 affine map from texel coordinates (column, row; centres at integers) to plane (x, y), m."""
        w, h = self.size_m(px_per_m)
        s = 1.0 / px_per_m
        return np.array([[s, 0.0, 0.5 * s - 0.5 * w], [0.0, s, 0.5 * s - 0.5 * h], [0.0, 0.0, 1.0]])


def _file(problem: Problem) -> str:
    return problem.source


def _marker_cells(problem: Problem) -> np.ndarray:
    p = problem.perception
    code = getattr(cv2.aruco, p.dictionary, None) if p.dictionary.startswith("DICT_") else None
    if not isinstance(code, int):
        known = sorted(k for k in dir(cv2.aruco) if k.startswith("DICT_"))
        raise ProblemError(_file(problem), "perception.dictionary",
                           f"unknown dictionary {p.dictionary!r} (expected one of OpenCV's: {', '.join(known)})")
    dictionary = cv2.aruco.getPredefinedDictionary(code)
    count = int(dictionary.bytesList.shape[0])
    if p.marker_id >= count:
        raise ProblemError(_file(problem), "perception.marker_id",
                           f"{p.dictionary} has markers 0..{count - 1}, got {p.marker_id}")
    side = int(dictionary.markerSize) + 2
    bits = cv2.aruco.generateImageMarker(dictionary, p.marker_id, side, borderBits=1)
    return (bits > 127).astype(np.float64)


def planar_target(problem: Problem) -> PlanarTarget:
    """Fit the target's plane and lay out its pattern; a non-planar target or a bad layout is a ProblemError."""
    file = _file(problem)
    p = problem.perception
    points = np.asarray(problem.target_points, dtype=float)
    centre = points.mean(axis=0)
    _, sv, vt = np.linalg.svd(points - centre)
    normal = vt[2]
    extent = float(np.max(np.linalg.norm(points - centre, axis=1)))
    off_plane = float(np.max(np.abs((points - centre) @ normal)))
    if off_plane > PLANAR_TOLERANCE * extent:
        raise ProblemError(file, "target.points",
                           f"rendered perception needs coplanar points: a point lies {off_plane:.4g} m off their "
                           f"best plane (tolerance {PLANAR_TOLERANCE * extent:.3g} m); use perception.mode = 'ideal'")
    goal_side = float((problem.goal_pose.translation - centre) @ normal)
    if abs(goal_side) < 1e-9:
        raise ProblemError(file, "goal", "the goal camera lies in the target's plane; the pattern cannot face it")
    if p.pattern == "aruco":
        if len(points) != 4:
            raise ProblemError(file, "target.points",
                               f"perception.pattern = 'aruco' needs exactly 4 points (the marker's outer corners), "
                               f"got {len(points)}")
        tl, tr, br, bl = points
        # The printed side (-z) faces the goal camera; TL, TR, BR, BL run clockwise seen from it.
        z = normal if goal_side < 0 else -normal
        if float(np.cross(tr - tl, bl - tl) @ z) <= 0.0:
            raise ProblemError(file, "target.points",
                               "seen from the goal camera the 4 points run counter-clockwise; a marker's outer "
                               "corners are listed top-left, top-right, bottom-right, bottom-left as seen on its "
                               "printed side (clockwise): reverse the order of the last three")
        x_dir = (tr - tl) + (br - bl)
        cells: np.ndarray | None = _marker_cells(problem)
        assert cells is not None
        side = float(np.mean([np.linalg.norm(tr - tl), np.linalg.norm(br - tr), np.linalg.norm(bl - br),
                              np.linalg.norm(tl - bl)]))
        border = MARKER_BORDER_CELLS * side / cells.shape[0]
    elif p.pattern == "dots":
        z = normal if goal_side < 0 else -normal
        x_dir = points[1] - points[0]
        cells = None
        border = DOT_BORDER_RADII * p.dot_radius_m
    else:
        raise ProblemError(file, "perception.pattern", f"expected 'aruco' or 'dots', got {p.pattern!r}")
    x = x_dir - (x_dir @ z) * z
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.column_stack([x, y, z])
    rel = points - centre
    pts = np.column_stack([rel @ x, rel @ y])
    if cells is None:
        spans = pts.max(axis=0) - pts.min(axis=0) + 2.0 * p.dot_radius_m
        min_gap = min(float(np.linalg.norm(pts[i] - pts[j])) for i in range(len(pts)) for j in range(i))
        if min_gap < 2.5 * p.dot_radius_m:
            raise ProblemError(file, "perception.dot_radius_m",
                               f"dots of radius {p.dot_radius_m} m overlap: two target points are only "
                               f"{min_gap:.4g} m apart (expected at least 2.5 radii)")
    else:
        spans = pts.max(axis=0) - pts.min(axis=0)
    mid = 0.5 * (pts.max(axis=0) + pts.min(axis=0))
    origin = centre + R[:, :2] @ mid
    pts = pts - mid
    extent_m = (float(spans[0] + 2 * border), float(spans[1] + 2 * border))
    return PlanarTarget(kind=p.pattern, oMp=pin.SE3(R, origin), extent_m=extent_m, points_p=pts, cells=cells,
                        dot_radius_m=p.dot_radius_m)


def _coverage(edges_texel: np.ndarray, n: int) -> np.ndarray:
    """(n, k) fraction of each texel [i, i+1] covered by each interval [edges[c], edges[c+1]]."""
    lo = np.maximum(np.arange(n)[:, None], edges_texel[None, :-1])
    hi = np.minimum(np.arange(1, n + 1)[:, None], edges_texel[None, 1:])
    return np.clip(hi - lo, 0.0, 1.0)


def _draw_marker(t: PlanarTarget, px_per_m: float, width: int, height: int) -> np.ndarray:
    assert t.cells is not None
    k = t.cells.shape[0]
    w, h = t.size_m(px_per_m)
    quad = (t.points_p + np.array([0.5 * w, 0.5 * h])) * px_per_m  # corners in texel-edge coordinates
    tl, tr, br, bl = quad
    side = np.linalg.norm(tr - tl)
    aligned = (abs(tl[1] - tr[1]) + abs(bl[1] - br[1]) + abs(tl[0] - bl[0]) + abs(tr[0] - br[0])) < 1e-6 * side
    black = 1.0 - t.cells
    if aligned:  # exact box filter: separable coverage of the cell grid
        ex = np.linspace(0.5 * (tl[0] + bl[0]), 0.5 * (tr[0] + br[0]), k + 1)
        ey = np.linspace(0.5 * (tl[1] + tr[1]), 0.5 * (bl[1] + br[1]), k + 1)
        dark = _coverage(ey, height) @ black @ _coverage(ex, width).T
        return WHITE * (1.0 - dark)
    # A marker warped into a general quadrilateral: 4x supersampled, then area-averaged.
    ss = 4
    src = np.array([[0, 0], [k, 0], [k, k], [0, k]], dtype=np.float32) - np.float32(0.5)
    dst = (quad * ss - 0.5).astype(np.float32)
    H = cv2.getPerspectiveTransform(src, dst)
    big = cv2.warpPerspective((t.cells * WHITE).astype(np.float32), H, (width * ss, height * ss),
                              flags=cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=WHITE)
    return cv2.resize(big, (width, height), interpolation=cv2.INTER_AREA).astype(np.float64)


def _draw_dots(t: PlanarTarget, px_per_m: float, width: int, height: int) -> np.ndarray:
    img = np.full((height, width), WHITE)
    w, h = t.size_m(px_per_m)
    r = t.dot_radius_m * px_per_m
    for cx, cy in (t.points_p + np.array([0.5 * w, 0.5 * h])) * px_per_m - 0.5:  # texel-centre coordinates
        i0, i1 = max(0, math.floor(cx - r - 1)), min(width, math.ceil(cx + r + 2))
        j0, j1 = max(0, math.floor(cy - r - 1)), min(height, math.ceil(cy + r + 2))
        jj, ii = np.mgrid[j0:j1, i0:i1]
        d = np.hypot(ii - cx, jj - cy)
        cover = np.clip(r - d + 0.5, 0.0, 1.0)  # area of the disc within each texel, to first order
        img[j0:j1, i0:i1] *= 1.0 - cover
    return img


def draw_texture(t: PlanarTarget, px_per_m: float) -> np.ndarray:
    """The pattern at ``px_per_m`` texels per metre as float grey levels in [0, 255] (H, W)."""
    width, height = t.texture_size(px_per_m)
    if t.kind == "aruco":
        return _draw_marker(t, px_per_m, width, height)
    return _draw_dots(t, px_per_m, width, height)


def target_texture(problem: Problem, px_per_m: float | None = None) -> tuple[np.ndarray, pin.SE3, tuple[float, float]]:
    """The pattern painted on the target plane: (image uint8 H×W, oMp, size_m (w, h)).

    ``problem.perception.pattern`` chooses it: ``"aruco"``, the marker ``marker_id`` of the OpenCV
    dictionary ``dictionary`` (AprilTag 36h11 by default) whose outer corners are the 4 [target]
    points, listed top-left, top-right, bottom-right, bottom-left as seen on its printed side, which
    faces the camera at the goal; ``"dots"``, a black disc of ``dot_radius_m`` at each coplanar
    [target] point. Both sit on white with a border (2 marker cells, or 3 dot radii). ``oMp`` is the
    texture's centre on the plane (x along columns, y along rows, the printed side facing -z) and
    ``size_m`` its width and height in metres. ``px_per_m`` defaults to 1024 texels along the
    longer side. A non-planar target, a wrong corner order or an unknown dictionary is a ProblemError.
    """
    t = planar_target(problem)
    if px_per_m is None:
        px_per_m = DEFAULT_TEXELS / max(t.extent_m)
    if not (isinstance(px_per_m, int | float) and math.isfinite(px_per_m) and px_per_m > 0):
        raise ValueError(f"px_per_m: expected a positive number of texels per metre, got {px_per_m!r}")
    img = draw_texture(t, float(px_per_m))
    return np.clip(np.rint(img), 0, 255).astype(np.uint8), t.oMp, t.size_m(float(px_per_m))
