"""Subpixel refinement of a square marker's outer corners.

Two stages. ``subpix`` runs OpenCV's ``cornerSubPix`` with a dead zone at the window's centre: the
pixels nearest an outer (L-shaped) corner see a rounded corner whose gradients pull the estimate
about 0.1-0.2 px into the marker; excluding them removes that bias on axis-aligned corners.
``refine_quad`` then locates each side of the marker's black square along many profiles across
it (the edge is where the profile's normalised integral says, which averages noise and is
unbiased under symmetric blur), undoes the lens with the detector's calibration so the sides are
straight, fits a line to each side and intersects neighbouring sides. On rotated and
foreshortened markers ``cornerSubPix`` alone stays 0.1-0.3 px off (its gradient directions alias on
slanted edges); the line fit brings the median to a few hundredths of a pixel on rendered images
(tests/test_perception_detect.py).

This runs on every frame of a tracked marker, so it is compiled: the profiles' placement, their
sampling (bilinear, from the 8-bit image itself) and sums, and the sides' moments, lines and
intersections; only the lens's undistortion of the edge points runs between them.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from ..camera import PinholeCamera
from .compiled import compiled
from .lens import Lens, distort_xy, lens_for

_SUBPIX_CRITERIA = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 40, 1e-3)
_NEXT, _NEXT2, _PREV = [1, 2, 3, 0], [2, 3, 0, 1], [3, 0, 1, 2]  # neighbours of corners 0..3
MAX_LINE_RMS_PX = 0.35  # edge points farther than this (RMS) from their fitted line: not a straight side
MIN_EDGE_CONTRAST = 20.0  # grey levels between the two sides of an edge for a profile to count
# corners sharper than this (the sine of their angle) keep the profiles only this far from them: the
# profiles near such a corner see the other side, and its two lines meet at a shallow angle
MIN_CORNER_SINE = 0.3

Corners = list[list[float]]  # 4 × [u, v]


def subpix(grey: np.ndarray, points: np.ndarray, window: int, zero_zone: int) -> tuple[np.ndarray, np.ndarray]:
    """``cv2.cornerSubPix`` on the finite rows of ``points`` (n, 2) that lie at least ``window`` px inside.

    Returns the points (rows not refined unchanged) and which rows were refined.
    """
    out = np.array(points, dtype=float).reshape(-1, 2)
    h, w = grey.shape[:2]
    # (NaN compares False: a NaN row is not refined)
    inside = [window + 1 <= u <= w - window - 2 and window + 1 <= v <= h - window - 2 for u, v in out.tolist()]
    ok = np.array(inside, dtype=bool)
    if any(inside):
        pts = out[ok].astype(np.float32).reshape(-1, 1, 2)
        zz = zero_zone if 0 < zero_zone < window else -1
        out[ok] = cv2.cornerSubPix(grey, pts, (window, window), (zz, zz), _SUBPIX_CRITERIA).reshape(-1, 2)
    return out, ok


def windows_for(cell_px: float, blur_px: float) -> tuple[int, int]:
    """(window, zero zone) half-sizes for ``subpix`` on a marker corner with cells of ``cell_px`` pixels."""
    window = int(min(max(math.floor(0.7 * cell_px), 2), 8))
    zero = int(min(max(round(1.0 + 2.0 * blur_px), 1), window - 1)) if window > 2 else -1
    return window, zero


def cell_widths(c: Corners, cells: int) -> list[float]:
    """``border_widths`` of 4 finite corners given as [u, v] lists, as floats."""
    out = []
    for i in range(4):
        (ax, ay), (bx, by) = c[i], c[_NEXT[i]]
        dx, dy = bx - ax, by - ay
        e2x, e2y = c[_NEXT2[i]][0] - ax, c[_NEXT2[i]][1] - ay
        e3x, e3y = c[_PREV[i]][0] - ax, c[_PREV[i]][1] - ay
        cross2 = dx * e2y - dy * e2x  # |side| times the distance of corner i + 2 from it
        cross3 = dx * e3y - dy * e3x
        out.append(0.5 * (abs(cross2) + abs(cross3)) / max(math.hypot(dx, dy), 1e-9) / cells)
    return out


def border_widths(corners: np.ndarray, cells: int) -> np.ndarray:
    """(4,) width in pixels of one marker cell across each side i (corner i to i + 1), foreshortening included.

    The quad's height over side i (the mean distance of the other two corners from its line) over the
    number of cells.
    """
    a = np.asarray(corners, dtype=float)
    if a.shape != (4, 2):
        raise ValueError(f"corners: expected (4, 2) pixels, got shape {a.shape}")
    if not np.isfinite(a).all():
        return np.full(4, np.nan)
    return np.array(cell_widths(a.tolist(), cells))


_N_TAU = 25  # samples along each profile
_K_END = max(2, _N_TAU // 6)  # samples at each end that give the dark and the light level
# The profiles' sums from one product: the trapezoid sum less (_N_TAU - 1) × the dark level (the
# normalised profile's integral times the contrast), and the contrast (light level - dark level).
_PROFILE_WEIGHTS = np.zeros((2, _N_TAU))
_PROFILE_WEIGHTS[0] = 1.0
_PROFILE_WEIGHTS[0, [0, -1]] = 0.5
_PROFILE_WEIGHTS[0, :_K_END] -= (_N_TAU - 1) / _K_END  # (no weight is 0: a NaN sample makes the sum NaN)
_PROFILE_WEIGHTS[1, :_K_END] = -1.0 / _K_END
_PROFILE_WEIGHTS[1, -_K_END:] = 1.0 / _K_END
_PLATEAU = 1.0 - 2.0 * (_K_END - 1) / (_N_TAU - 1)  # the end samples start this fraction of half out
_CLEAR_SIGMAS = 3.5  # ... and stay clear of a blurred edge this many sigmas away


def start_tolerance_px(widths: list[float], blur_px: float) -> float:
    """How far start corners may be from the marker's for ``fit_quad`` to be as accurate as from the true ones.

    A side's edge is then at most this far from its profiles' centres, and the samples at the
    profiles' ends (the dark and the light level) stay _CLEAR_SIGMAS of the edge's blur (``blur_px``
    and the pixel's own 1/sqrt(12)) away from it. Nearer, the blurred edge reaches one end more than
    the other and biases the edge (0.04 px at 0.5 px off with 9 px cells and 1.2 px blur); centred,
    both ends see it alike and it cancels. Can be negative (no start is close enough).
    """
    half = min(max(0.45 * min(widths), 1.0), 6.0)
    return _PLATEAU * half - _CLEAR_SIGMAS * math.sqrt(blur_px * blur_px + 1.0 / 12.0)


@compiled()
def _inside(h: int, w: int, x: float, y: float) -> bool:
    """Whether bilinear interpolation at (x, y) has its 4 neighbours in an h × w image (NaN: no)."""
    return 0.0 <= x and x <= w - 1.0 and 0.0 <= y and y <= h - 1.0


# reassociated sums, fused multiply-adds and reciprocals: 2.5× faster; NaN and inf keep their meaning
_FAST = {"contract", "reassoc", "nsz", "arcp"}


@compiled(fastmath=_FAST)
def _profile_edges(img: np.ndarray, coeffs: np.ndarray, n_prof: int, weights: np.ndarray, min_contrast: float,
                   edge: np.ndarray, good: np.ndarray) -> None:
    """For each side i (``coeffs`` rows 2i, 2i + 1: u and v of base, step, reach and origin) and each of its
    ``n_prof`` profiles: sample the profile (bilinear), weigh it (``weights``: the trapezoid sum less
    the dark level's, and the contrast) and place the edge where its normalised integral says. A
    profile that leaves the image is not good (the image is convex: its ends tell)."""
    h, w = img.shape
    n_tau = weights.shape[1]
    for i in range(4):
        bu, su, ru, ou = coeffs[2 * i, 0], coeffs[2 * i, 1], coeffs[2 * i, 2], coeffs[2 * i, 3]
        bv, sv, rv, ov = coeffs[2 * i + 1, 0], coeffs[2 * i + 1, 1], coeffs[2 * i + 1, 2], coeffs[2 * i + 1, 3]
        for k in range(n_prof):
            s = k / (n_prof - 1)
            cu, cv = bu + s * su, bv + s * sv  # the profile's centre
            u0, v0 = cu - ru + ou, cv - rv + ov  # its first sample (tau = -1), in the image's pixels
            edge[k, i, 0] = cu
            edge[k, i, 1] = cv
            good[k, i] = False
            if not (_inside(h, w, u0, v0) and _inside(h, w, u0 + 2.0 * ru, v0 + 2.0 * rv)):
                continue
            du, dv = 2.0 * ru / (n_tau - 1), 2.0 * rv / (n_tau - 1)
            num = 0.0
            contrast = 0.0
            for j in range(n_tau):
                x, y = u0 + j * du, v0 + j * dv
                c, r = min(int(x), w - 2), min(int(y), h - 2)  # (x = w - 1 exactly: the last cell, at its end)
                ax, ay = x - c, y - r
                top = (1.0 - ax) * float(img[r, c]) + ax * float(img[r, c + 1])
                bottom = (1.0 - ax) * float(img[r + 1, c]) + ax * float(img[r + 1, c + 1])
                value = (1.0 - ay) * top + ay * bottom
                num += weights[0, j] * value
                contrast += weights[1, j] * value
            if contrast > min_contrast:
                e_over_half = 1.0 - (2.0 / (n_tau - 1)) * num / contrast
                edge[k, i, 0] = cu + e_over_half * ru
                edge[k, i, 1] = cv + e_over_half * rv
                good[k, i] = True


def has_sharp_corner(c: Corners) -> bool:
    """Whether a corner of a quad (4 × [u, v], finite) is sharper than MIN_CORNER_SINE (or a side has no length)."""
    for i in range(4):
        (ax, ay), (bx, by), (px, py) = c[i], c[_NEXT[i]], c[_PREV[i]]
        ux, uy, vx, vy = bx - ax, by - ay, ax - px, ay - py
        norm = math.hypot(ux, uy) * math.hypot(vx, vy)
        if not abs(ux * vy - uy * vx) >= MIN_CORNER_SINE * norm or norm == 0.0:
            return True
    return False


@compiled()
def _edge_points(img: np.ndarray, c: np.ndarray, widths: np.ndarray, ox: float, oy: float, weights: np.ndarray,
                 min_contrast: float, min_sine: float) -> tuple[np.ndarray, np.ndarray]:
    """Subpixel points on each side i (corner i to i + 1; dark inside, light outside), from profiles across it.

    ``c`` (4, 2) are the corners in the image's pixels, ``img`` (uint8 or float32) starts at pixel
    (``ox``, ``oy``) of the image, ``widths`` are the cells' widths across each side
    (``border_widths``). Each profile reaches 0.45 of a cell to either side of the edge (the black
    border's inner edge and the data cells stay out of it) and starts far enough from the corners
    to miss the other sides. Returns the points (P, 4, 2; image pixels; P profiles on each of the 4
    sides) and which of them were found (P, 4); P = 0 when the sides are too short.
    """
    none = (np.zeros((0, 4, 2)), np.zeros((0, 4), dtype=np.bool_))
    gx = 0.25 * (c[0, 0] + c[1, 0] + c[2, 0] + c[3, 0])
    gy = 0.25 * (c[0, 1] + c[1, 1] + c[2, 1] + c[3, 1])
    tangents = np.empty((4, 2))
    normals = np.empty((4, 2))
    lengths = np.empty(4)
    halves = np.empty(4)
    for i in range(4):
        j = (i + 1) % 4
        ax, ay, bx, by = c[i, 0], c[i, 1], c[j, 0], c[j, 1]
        length = math.hypot(bx - ax, by - ay)
        if not length >= 6.0:
            return none
        tx, ty = (bx - ax) / length, (by - ay) / length
        out = ty * (0.5 * (ax + bx) - gx) - tx * (0.5 * (ay + by) - gy)
        sign = 1.0 if out > 0.0 else -1.0 if out < 0.0 else 0.0  # the normal (ty, -tx) turned outward
        tangents[i, 0], tangents[i, 1] = tx, ty
        normals[i, 0], normals[i, 1] = ty * sign, -tx * sign
        lengths[i] = length
        halves[i] = min(max(0.45 * widths[i], 1.0), 6.0)
    sines = np.empty(4)  # at corner i
    for i in range(4):
        k = (i + 3) % 4
        sines[i] = abs(tangents[i, 0] * tangents[k, 1] - tangents[i, 1] * tangents[k, 0])
    coeffs = np.empty((8, 4))  # per side its u row and its v row of (base, step, reach, origin)
    shortest = math.inf
    for i in range(4):
        keep = (halves[i] + 2.0) / max(min(sines[i], sines[(i + 1) % 4]), min_sine)
        span = lengths[i] - 2.0 * keep
        shortest = min(shortest, span)
        for axis in range(2):
            coeffs[2 * i + axis, 0] = c[i, axis] + keep * tangents[i, axis]
            coeffs[2 * i + axis, 1] = span * tangents[i, axis]
            coeffs[2 * i + axis, 2] = halves[i] * normals[i, axis]
        coeffs[2 * i, 3], coeffs[2 * i + 1, 3] = -ox, -oy
    if shortest < 4.0:
        return none
    n_prof = int(min(max(shortest, 6.0), 40.0))
    edge = np.empty((n_prof, 4, 2))
    good = np.empty((n_prof, 4), dtype=np.bool_)
    _profile_edges(img, coeffs, n_prof, weights, min_contrast, edge, good)
    return edge, good


@compiled()
def _corners_from_sides(points: np.ndarray, good: np.ndarray, c: np.ndarray, bound: float, intrinsics: np.ndarray,
                        lens: np.ndarray, distorted: bool, max_rms: float, out: np.ndarray, ok: np.ndarray) -> None:
    """Total-least-squares lines through the good points (P, 4, 2; ideal pixels) of each side, intersected.

    A side has no line with fewer than 4 good points or when they are not on a line (RMS distance >
    ``max_rms``). Each line comes from its side's moments Σ (1, x, y)ᵀ (1, x, y), centred (pixel
    coordinates in the hundreds: the centred sums keep 1e-9 of the smallest, ~0.1 px²). Corner i
    (side i - 1 meets side i) is put back through the lens (``distorted``: ``intrinsics`` fx fy cx cy
    1/fx 1/fy, ``lens`` k1 k2 p1 p2 k3) and kept in ``out`` (``ok``) within ``bound`` of ``c``'s;
    else ``out`` keeps ``c``'s.
    """
    lines = np.zeros((4, 3))
    has = np.zeros(4, dtype=np.bool_)
    for i in range(4):
        n = sx = sy = sxx = sxy = syy = 0.0
        for k in range(points.shape[0]):
            if good[k, i]:
                x, y = points[k, i, 0], points[k, i, 1]
                n += 1.0
                sx += x
                sy += y
                sxx += x * x
                sxy += x * y
                syy += y * y
        if n < 4.0:
            continue
        mx, my = sx / n, sy / n
        sxx, sxy, syy = sxx - sx * mx, sxy - sx * my, syy - sy * my  # about the centroid
        theta = 0.5 * math.atan2(2.0 * sxy, sxx - syy)  # direction of largest spread
        nx, ny = -math.sin(theta), math.cos(theta)
        across = sxx * nx * nx + 2.0 * sxy * nx * ny + syy * ny * ny  # sum of squared distances from the line
        has[i] = math.sqrt(max(across, 0.0) / n) <= max_rms  # else not one straight edge
        lines[i, 0], lines[i, 1], lines[i, 2] = nx, ny, -(nx * mx + ny * my)
    fx, fy, cx, cy, ifx, ify = intrinsics[0], intrinsics[1], intrinsics[2], intrinsics[3], intrinsics[4], intrinsics[5]
    for i in range(4):
        out[i, 0], out[i, 1] = c[i, 0], c[i, 1]
        ok[i] = False
        p = (i + 3) % 4
        a0, b0, c0, a1, b1, c1 = lines[p, 0], lines[p, 1], lines[p, 2], lines[i, 0], lines[i, 1], lines[i, 2]
        w = a0 * b1 - a1 * b0
        if not (has[p] and has[i] and abs(w) > 1e-9):
            continue
        u, v = (b0 * c1 - b1 * c0) / w, (a1 * c0 - a0 * c1) / w
        if distorted:
            x, y = distort_xy((u - cx) * ifx, (v - cy) * ify, lens[0], lens[1], lens[2], lens[3], lens[4])
            u, v = x * fx + cx, y * fy + cy
        if math.hypot(u - c[i, 0], v - c[i, 1]) <= bound:
            out[i, 0], out[i, 1] = u, v
            ok[i] = True


def fit_quad(img: np.ndarray, c: Corners, lens: Lens, cells: int, origin: tuple[int, int] = (0, 0)
             ) -> tuple[Corners, list[bool]]:
    """``refine_quad`` on corners given as [u, v] lists, ``img`` (uint8 or float32 grey levels, a view is
    fine) starting at pixel ``origin``.

    Returns the corners (those not refined as given) and which were refined.
    """
    if len(c) != 4 or not all(math.isfinite(v) for p in c for v in p):
        return [list(p) for p in c], [False] * len(c)
    widths = cell_widths(c, cells)
    corners = np.array(c, dtype=np.float64)
    points, good = _edge_points(img, corners, np.array(widths), float(origin[0]), float(origin[1]),
                                _PROFILE_WEIGHTS, MIN_EDGE_CONTRAST, MIN_CORNER_SINE)
    if points.shape[0] == 0:
        return [list(p) for p in c], [False] * 4
    if lens.active and good.any():  # straighten the sides: the lines are fitted in the calibration's ideal pixels
        points = lens.undistort_inside(points.reshape(-1, 2)).reshape(points.shape)
    out = np.empty((4, 2))
    ok = np.empty(4, dtype=np.bool_)
    _corners_from_sides(points, good, corners, max(4.0, min(widths)), lens.intrinsics, lens.coefficients, lens.active,
                        MAX_LINE_RMS_PX, out, ok)
    return out.tolist(), ok.tolist()


def refine_quad(img: np.ndarray, corners: np.ndarray, camera: PinholeCamera, cells: int
                ) -> tuple[np.ndarray, np.ndarray]:
    """Refine the 4 outer corners (4, 2) of a dark square marker on a light border by fitting its sides.

    ``img`` is the grey image (H×W; uint8 or float32 are read as they are), ``camera`` the calibration (intrinsics and
    ``distortion``) used to straighten the sides, ``cells`` the marker's width in cells (the black
    border included). Returns the corners and which were refined; rows that cannot be (a NaN
    corner, a side too short or leaving the image) keep their input value.
    """
    corners = np.asarray(corners, dtype=float)
    if corners.shape != (4, 2) or not np.all(np.isfinite(corners)):
        return corners.copy(), np.zeros(len(corners), dtype=bool)
    grey = np.asarray(img)
    if grey.ndim != 2:
        raise ValueError(f"img: expected a grey image (H, W), got shape {grey.shape}")
    if grey.dtype not in (np.uint8, np.float32):
        grey = grey.astype(np.float32)
    out, ok = fit_quad(grey, corners.tolist(), lens_for(camera), cells)
    return np.array(out), np.array(ok, dtype=bool)
