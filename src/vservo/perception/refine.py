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
"""

from __future__ import annotations

import cv2
import numpy as np

from ..camera import PinholeCamera
from .lens import distort_pixels, undistort_pixels

_SUBPIX_CRITERIA = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 40, 1e-3)
_NEXT, _NEXT2, _PREV = [1, 2, 3, 0], [2, 3, 0, 1], [3, 0, 1, 2]  # neighbours of corners 0..3
MAX_LINE_RMS_PX = 0.35  # edge points farther than this (RMS) from their fitted line: not a straight side
MIN_EDGE_CONTRAST = 20.0  # grey levels between the two sides of an edge for a profile to count


def subpix(grey: np.ndarray, points: np.ndarray, window: int, zero_zone: int) -> tuple[np.ndarray, np.ndarray]:
    """``cv2.cornerSubPix`` on the finite rows of ``points`` (n, 2) that lie at least ``window`` px inside.

    Returns the points (rows not refined unchanged) and which rows were refined.
    """
    out = np.asarray(points, dtype=float).copy()
    h, w = grey.shape
    ok = np.all(np.isfinite(out), axis=1)
    ok &= (out[:, 0] >= window + 1) & (out[:, 0] <= w - window - 2)
    ok &= (out[:, 1] >= window + 1) & (out[:, 1] <= h - window - 2)
    if ok.any():
        pts = out[ok].astype(np.float32).reshape(-1, 1, 2)
        zz = zero_zone if 0 < zero_zone < window else -1
        out[ok] = cv2.cornerSubPix(grey, pts, (window, window), (zz, zz), _SUBPIX_CRITERIA).reshape(-1, 2)
    return out, ok


def windows_for(cell_px: float, blur_px: float) -> tuple[int, int]:
    """(window, zero zone) half-sizes for ``subpix`` on a marker corner with cells of ``cell_px`` pixels."""
    window = int(np.clip(np.floor(0.7 * cell_px), 2, 8))
    zero = int(np.clip(round(1.0 + 2.0 * blur_px), 1, window - 1)) if window > 2 else -1
    return window, zero


def border_widths(corners: np.ndarray, cells: int) -> np.ndarray:
    """(4,) width in pixels of one marker cell across each side i (corner i to i + 1), foreshortening included.

    The quad's height over side i (the mean distance of the other two corners from its line) over the
    number of cells.
    """
    a = corners
    d = a[_NEXT] - a
    e2, e3 = a[_NEXT2] - a, a[_PREV] - a
    cross2 = d[:, 0] * e2[:, 1] - d[:, 1] * e2[:, 0]  # |side| times the distance of corner i + 2 from it
    cross3 = d[:, 0] * e3[:, 1] - d[:, 1] * e3[:, 0]
    return 0.5 * (np.abs(cross2) + np.abs(cross3)) / np.maximum(np.hypot(d[:, 0], d[:, 1]), 1e-9) / cells


def _edge_points(img: np.ndarray, corners: np.ndarray, widths: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Subpixel points on each side i (corner i to i + 1; dark inside, light outside), from profiles across it.

    ``widths`` are the cells' widths across each side (``border_widths``). Each profile reaches 0.45
    of a cell to either side of the edge (the black border's inner edge and the data cells stay out
    of it) and starts far enough from the corners to miss the other sides. Returns the points
    (4, P, 2) and which of them were found (4, P); P = 0 when the sides are too short.
    """
    none = (np.zeros((4, 0, 2)), np.zeros((4, 0), dtype=bool))
    a, b = corners, corners[_NEXT]
    d = b - a
    length = np.hypot(d[:, 0], d[:, 1])
    if float(length.min()) < 6.0:
        return none
    t = d / length[:, None]
    n = np.column_stack([t[:, 1], -t[:, 0]])
    n *= np.sign(np.sum(n * (0.5 * (a + b) - 0.25 * corners.sum(axis=0)), axis=1))[:, None]  # outward
    half = np.clip(0.45 * widths, 1.0, 6.0)  # (4,)
    sines = np.abs(t[:, 0] * t[_PREV, 1] - t[:, 1] * t[_PREV, 0])  # at corner i
    keep = (half + 2.0) / np.maximum(np.minimum(sines, sines[_NEXT]), 0.3)
    span = length - 2.0 * keep
    shortest = float(span.min())
    if shortest < 4.0:
        return none
    n_prof = int(min(max(shortest, 6.0), 40.0))
    s = _UNIT_S[n_prof][None, :] * span[:, None] + keep[:, None]
    tau = _UNIT_TAU[None, :] * half[:, None]  # (4, T)
    q = a[:, None, :] + s[..., None] * t[:, None, :]  # (4, P, 2)
    mx = (q[:, :, 0, None] + tau[:, None, :] * n[:, None, 0, None]).astype(np.float32).reshape(4 * n_prof, _N_TAU)
    my = (q[:, :, 1, None] + tau[:, None, :] * n[:, None, 1, None]).astype(np.float32).reshape(4 * n_prof, _N_TAU)
    prof = cv2.remap(img, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=(float("nan"),) * 4)
    k = max(2, _N_TAU // 6)
    dark, light = prof[:, :k].sum(axis=1) * np.float32(1.0 / k), prof[:, -k:].sum(axis=1) * np.float32(1.0 / k)
    contrast = light - dark
    good = contrast > MIN_EDGE_CONTRAST  # False for NaN: profiles leaving the image
    g = (prof - dark[:, None]) / np.where(good, contrast, 1.0)[:, None]
    h = np.repeat(half, n_prof)
    integral = (2.0 * h / (_N_TAU - 1)) * (g.sum(axis=1) - 0.5 * (g[:, 0] + g[:, -1]))
    good &= np.isfinite(integral)
    e = h - integral  # a step at e integrates to half - e over [-half, half]
    edge = q + np.where(good, e, 0.0).reshape(4, n_prof, 1) * n[:, None, :]
    return edge, good.reshape(4, n_prof)


_N_TAU = 25  # samples along each profile
_UNIT_TAU = np.linspace(-1.0, 1.0, _N_TAU)
_UNIT_S = {p: np.linspace(0.0, 1.0, p) for p in range(6, 41)}  # where the profiles cross a side


def _fit_lines(points: np.ndarray, good: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Total-least-squares lines a x + b y + c = 0 through the good points of each side: (4, 3) and which exist.

    A side has no line with fewer than 4 good points or when they are not on a line (RMS distance >
    MAX_LINE_RMS_PX).
    """
    w = good.astype(float)
    count = w.sum(axis=1)
    ok = count >= 4
    c = (points * w[..., None]).sum(axis=1) / np.maximum(count, 1.0)[:, None]
    dd = (points - c[:, None, :]) * w[..., None]
    sxx, syy = np.sum(dd[..., 0] ** 2, axis=1), np.sum(dd[..., 1] ** 2, axis=1)
    sxy = np.sum(dd[..., 0] * dd[..., 1], axis=1)
    theta = 0.5 * np.arctan2(2.0 * sxy, sxx - syy)  # direction of largest spread
    normal = np.column_stack([-np.sin(theta), np.cos(theta)])
    rms = np.sqrt(np.sum(np.sum(dd * normal[:, None, :], axis=2) ** 2, axis=1) / np.maximum(count, 1.0))
    ok &= rms <= MAX_LINE_RMS_PX  # else the profiles did not all cross the same straight edge
    return np.column_stack([normal, -np.sum(normal * c, axis=1)]), ok


def refine_quad(img: np.ndarray, corners: np.ndarray, camera: PinholeCamera, cells: int
                ) -> tuple[np.ndarray, np.ndarray]:
    """Refine the 4 outer corners (4, 2) of a dark square marker on a light border by fitting its sides.

    ``img`` is the grey image (float32 preferred), ``camera`` the calibration (intrinsics and
    ``distortion``) used to straighten the sides, ``cells`` the marker's width in cells (the black
    border included). Returns the corners and which were refined; rows that cannot be (a NaN
    corner, a side too short or leaving the image) keep their input value.
    """
    corners = np.asarray(corners, dtype=float)
    out = corners.copy()
    if corners.shape != (4, 2) or not np.all(np.isfinite(corners)):
        return out, np.zeros(len(corners), dtype=bool)
    img = np.asarray(img, dtype=np.float32)
    widths = border_widths(corners, cells)
    cell = float(np.min(widths))
    points, good = _edge_points(img, corners, widths)
    if good.any():  # straighten the sides: the lines are fitted in the calibration's ideal pixels
        points[good] = undistort_pixels(points[good], camera)
    lines, has_line = _fit_lines(points, good)
    before, ok = lines[_PREV], has_line[_PREV] & has_line  # corner i: side i - 1 meets side i
    w = before[:, 0] * lines[:, 1] - lines[:, 0] * before[:, 1]
    ok &= np.abs(w) > 1e-9
    w = np.where(ok, w, 1.0)
    found = np.column_stack([(before[:, 1] * lines[:, 2] - lines[:, 1] * before[:, 2]) / w,
                             (lines[:, 0] * before[:, 2] - before[:, 0] * lines[:, 2]) / w])
    if ok.any():
        found[ok] = distort_pixels(found[ok], camera)
        ok &= np.linalg.norm(found - corners, axis=1) <= max(4.0, cell)
        out[ok] = found[ok]
    return out, ok
