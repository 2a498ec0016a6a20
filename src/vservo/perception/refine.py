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
MIN_EDGE_CONTRAST = 20.0  # grey levels between the two sides of an edge for a profile to count


def subpix(grey: np.ndarray, points: np.ndarray, window: int, zero_zone: int) -> np.ndarray:
    """``cv2.cornerSubPix`` on the finite rows of ``points`` (n, 2) that lie at least ``window`` px inside."""
    out = np.asarray(points, dtype=float).copy()
    h, w = grey.shape
    ok = np.all(np.isfinite(out), axis=1)
    ok &= (out[:, 0] >= window + 1) & (out[:, 0] <= w - window - 2)
    ok &= (out[:, 1] >= window + 1) & (out[:, 1] <= h - window - 2)
    if ok.any():
        pts = out[ok].astype(np.float32).reshape(-1, 1, 2)
        zz = zero_zone if 0 < zero_zone < window else -1
        out[ok] = cv2.cornerSubPix(grey, pts, (window, window), (zz, zz), _SUBPIX_CRITERIA).reshape(-1, 2)
    return out


def windows_for(cell_px: float, blur_px: float) -> tuple[int, int]:
    """(window, zero zone) half-sizes for ``subpix`` on a marker corner with cells of ``cell_px`` pixels."""
    window = int(np.clip(np.floor(0.7 * cell_px), 2, 8))
    zero = int(np.clip(round(1.0 + 2.0 * blur_px), 1, window - 1)) if window > 2 else -1
    return window, zero


def _edge_points(img: np.ndarray, corners: np.ndarray, half: float) -> list[np.ndarray]:
    """Subpixel points on each side i (corner i to i + 1; dark inside, light outside), from profiles across it."""
    a, b = corners, np.roll(corners, -1, axis=0)
    d = b - a
    length = np.linalg.norm(d, axis=1)
    if np.min(length) < 6.0 or (half + 2.0) / np.min(length) >= 0.4:
        return [np.zeros((0, 2))] * 4
    t = d / length[:, None]
    n = np.column_stack([t[:, 1], -t[:, 0]])
    n *= np.sign(np.sum(n * (0.5 * (a + b) - corners.mean(axis=0)), axis=1))[:, None]  # outward
    n_prof = int(np.clip(np.min(length) - 2 * (half + 2.0), 6, 40))
    s = np.linspace(0.0, 1.0, n_prof)[None, :] * (length - 2 * (half + 2.0))[:, None] + (half + 2.0)
    n_tau = int(2.0 * half / 0.25) + 1
    tau = np.linspace(-half, half, n_tau)
    q = a[:, None, :] + s[..., None] * t[:, None, :]  # (4, P, 2)
    pts = (q[:, :, None, :] + tau[None, None, :, None] * n[:, None, None, :]).reshape(4 * n_prof, n_tau, 2)
    h, w = img.shape
    maps = pts.astype(np.float32)
    prof = cv2.remap(img, maps[..., 0], maps[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                     borderValue=(float("nan"),) * 4)
    k = max(2, n_tau // 6)
    dark, light = prof[:, :k].mean(axis=1), prof[:, -k:].mean(axis=1)
    contrast = light - dark
    good = contrast > MIN_EDGE_CONTRAST  # False for NaN: profiles leaving the image
    g = (prof - dark[:, None]) / np.where(good, contrast, 1.0)[:, None]
    integral = (tau[1] - tau[0]) * (g.sum(axis=1) - 0.5 * (g[:, 0] + g[:, -1]))
    good &= np.isfinite(integral)
    e = half - integral  # a step at e integrates to half - e over [-half, half]
    edge = q.reshape(-1, 2) + np.where(good, e, 0.0)[:, None] * np.repeat(n, n_prof, axis=0)
    good4, edge4 = good.reshape(4, n_prof), edge.reshape(4, n_prof, 2)
    return [edge4[i][good4[i]] for i in range(4)]


def _fit_line(points: np.ndarray) -> np.ndarray | None:
    """Total-least-squares line through (k, 2) points as homogeneous (a, b, c), a x + b y + c = 0."""
    if len(points) < 4:
        return None
    c = points.mean(axis=0)
    d = points - c
    sxx, syy, sxy = float(d[:, 0] @ d[:, 0]), float(d[:, 1] @ d[:, 1]), float(d[:, 0] @ d[:, 1])
    theta = 0.5 * np.arctan2(2.0 * sxy, sxx - syy)  # direction of largest spread
    normal = np.array([-np.sin(theta), np.cos(theta)])
    return np.array([normal[0], normal[1], -float(normal @ c)])


def refine_quad(img: np.ndarray, corners: np.ndarray, camera: PinholeCamera, cells: int) -> np.ndarray:
    """Refine the 4 outer corners (4, 2) of a dark square marker on a light border by fitting its sides.

    ``img`` is the grey image (float32 preferred), ``camera`` the calibration (intrinsics and
    ``distortion``) used to straighten the sides, ``cells`` the marker's width in cells (the black
    border included). Rows that cannot be refined (a NaN corner, a side too short or leaving the
    image) keep their input value.
    """
    corners = np.asarray(corners, dtype=float)
    out = corners.copy()
    if corners.shape != (4, 2) or not np.all(np.isfinite(corners)):
        return out
    img = np.asarray(img, dtype=np.float32)
    side = float(np.mean(np.linalg.norm(np.roll(corners, -1, axis=0) - corners, axis=1)))
    cell = side / cells
    half = float(np.clip(0.45 * cell, 1.5, 6.0))
    sides = _edge_points(img, corners, half)
    counts = [len(p) for p in sides]
    flat = undistort_pixels(np.concatenate(sides), camera) if sum(counts) else np.zeros((0, 2))
    lines = [_fit_line(part) for part in np.split(flat, np.cumsum(counts)[:-1])]
    found = np.full((4, 2), np.nan)
    for i in range(4):
        before, after = lines[(i - 1) % 4], lines[i]
        if before is None or after is None:
            continue
        (a1, b1, c1), (a2, b2, c2) = before, after
        w = a1 * b2 - a2 * b1
        if abs(w) > 1e-9:
            found[i] = ((b1 * c2 - b2 * c1) / w, (a2 * c1 - a1 * c2) / w)
    ok = np.all(np.isfinite(found), axis=1)
    if ok.any():
        found[ok] = distort_pixels(found[ok], camera)
        ok &= np.linalg.norm(found - corners, axis=1) <= max(1.5, 0.5 * cell)
        out[ok] = found[ok]
    return out
