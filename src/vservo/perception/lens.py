"""OpenCV's lens model (k1 k2 p1 p2 k3) between ideal pinhole pixels and the pixels of a real image."""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np

from ..camera import PinholeCamera

_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)


def distort_normalised(xy: np.ndarray, dist: Sequence[float] | np.ndarray) -> np.ndarray:
    """Apply the lens to normalised coordinates (n, 2): ideal -> distorted."""
    k1, k2, p1, p2, k3 = (float(d) for d in dist)
    xy = np.asarray(xy, dtype=float)
    x, y = xy[:, 0], xy[:, 1]
    xx, yy, xy2 = x * x, y * y, 2.0 * x * y
    r2 = xx + yy
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    out = np.empty_like(xy)
    out[:, 0] = x * radial + p1 * xy2 + p2 * (r2 + 2.0 * xx)
    out[:, 1] = y * radial + p1 * (r2 + 2.0 * yy) + p2 * xy2
    return out


def distort_pixels(uv: np.ndarray, camera: PinholeCamera, dist: Sequence[float] | None = None) -> np.ndarray:
    """Ideal pinhole pixels (n, 2) -> where the lens ``dist`` (default ``camera.distortion``) images them."""
    d = camera.distortion if dist is None else dist
    uv = np.asarray(uv, dtype=float).reshape(-1, 2)
    if not np.any(np.asarray(d) != 0.0):
        return uv.copy()
    return camera.to_pixels(distort_normalised(camera.to_normalised(uv), d))


def undistort_pixels(uv: np.ndarray, camera: PinholeCamera, dist: Sequence[float] | None = None) -> np.ndarray:
    """Image pixels (n, 2; NaN rows kept) -> ideal pinhole pixels, undoing the lens ``dist`` (default the camera's)."""
    d = np.asarray(camera.distortion if dist is None else dist, dtype=float)
    uv = np.asarray(uv, dtype=float).reshape(-1, 2)
    out = uv.copy()
    ok = np.all(np.isfinite(uv), axis=1)
    if not np.any(d != 0.0) or not ok.any():
        return out
    K = camera.K
    out[ok] = cv2.undistortPoints(uv[ok].reshape(-1, 1, 2), K, d, R=None, P=K, criteria=_CRITERIA).reshape(-1, 2)
    return out
