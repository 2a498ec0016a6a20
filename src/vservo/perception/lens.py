"""OpenCV's lens model (k1 k2 p1 p2 k3) between ideal pinhole pixels and the pixels of a real image.

``distort_pixels`` / ``undistort_pixels`` take any calibration; ``lens_for(camera)`` gives the
calibration's ``Lens``, its arrays prepared once (cached per calibration), for the per-frame calls of
the detectors and the sensor.
"""

from __future__ import annotations

from collections.abc import Sequence
from functools import lru_cache

import cv2
import numpy as np

from ..camera import PinholeCamera
from .compiled import compiled

_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)
# ``Lens.undistort_inside``: the fewest fixed iterations that agree with _CRITERIA's result to this
# (px) over the image, tried up to _MAX_FIXED_ITERATIONS (else _CRITERIA itself)
_FIXED_TOLERANCE_PX = 1e-9
_MAX_FIXED_ITERATIONS = 40


@compiled()
def distort_xy(x: float, y: float, k1: float, k2: float, p1: float, p2: float, k3: float) -> tuple[float, float]:
    """The lens (k1 k2 p1 p2 k3) on one ideal normalised point: where it is imaged, normalised."""
    xx, yy, xy2 = x * x, y * y, 2.0 * x * y
    r2 = xx + yy
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    return x * radial + p1 * xy2 + p2 * (r2 + 2.0 * xx), y * radial + p1 * (r2 + 2.0 * yy) + p2 * xy2


@compiled()
def _distort_all(xy: np.ndarray, k1: float, k2: float, p1: float, p2: float, k3: float, out: np.ndarray) -> None:
    for i in range(xy.shape[0]):
        out[i, 0], out[i, 1] = distort_xy(xy[i, 0], xy[i, 1], k1, k2, p1, p2, k3)


@compiled()
def _undistort_fixed(uv: np.ndarray, intrinsics: np.ndarray, lens: np.ndarray, iterations: int, out: np.ndarray
                     ) -> None:
    """OpenCV's fixed-point undistortion (``cv2.undistortPoints`` with P = K and a count-only criterion):
    ``iterations`` steps of x = (x_d - tangential(x)) / radial(x), in normalised coordinates
    (``intrinsics`` fx fy cx cy 1/fx 1/fy, ``lens`` k1 k2 p1 p2 k3)."""
    fx, fy, cx, cy, ifx, ify = intrinsics[0], intrinsics[1], intrinsics[2], intrinsics[3], intrinsics[4], intrinsics[5]
    k1, k2, p1, p2, k3 = lens[0], lens[1], lens[2], lens[3], lens[4]
    for i in range(uv.shape[0]):
        x0, y0 = (uv[i, 0] - cx) * ifx, (uv[i, 1] - cy) * ify
        x, y = x0, y0
        for _ in range(iterations):
            r2 = x * x + y * y
            icdist = 1.0 / (1.0 + ((k3 * r2 + k2) * r2 + k1) * r2)
            if icdist < 0.0:  # (where the model folds OpenCV keeps the distorted point)
                x, y = x0, y0
                break
            dx = 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
            dy = p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
            x, y = (x0 - dx) * icdist, (y0 - dy) * icdist
        out[i, 0], out[i, 1] = x * fx + cx, y * fy + cy


def distort_normalised(xy: np.ndarray, dist: Sequence[float] | np.ndarray) -> np.ndarray:
    """Apply the lens to normalised coordinates (n, 2): ideal -> distorted."""
    k1, k2, p1, p2, k3 = (float(d) for d in dist)
    xy = np.ascontiguousarray(xy, dtype=float).reshape(-1, 2)
    out = np.empty_like(xy)
    _distort_all(xy, k1, k2, p1, p2, k3, out)
    return out


class Lens:
    """A calibration's intrinsics and lens, prepared for many small conversions (``lens_for``)."""

    def __init__(self, camera: PinholeCamera) -> None:
        self.camera = camera
        self.K = camera.K
        self.dist = np.asarray(camera.distortion, dtype=float)
        if self.dist.shape != (5,):
            raise ValueError(f"camera.distortion: expected 5 coefficients (k1 k2 p1 p2 k3), got {camera.distortion}")
        self.active = bool(np.any(self.dist != 0.0))  # False: the ideal pinhole, nothing to undo
        self._coeffs = tuple(float(d) for d in self.dist)
        self._intrinsics = (float(camera.fx), float(camera.fy), float(camera.cx), float(camera.cy),
                            1.0 / float(camera.fx), 1.0 / float(camera.fy))
        # the same as arrays, for the compiled kernels (the tuples serve the per-point Python calls)
        self.intrinsics = np.array(self._intrinsics)
        self.coefficients = np.array(self._coeffs)
        self._inside_criteria: tuple[int, int, float] | None = None  # found at the first undistort_inside

    def _fixed_criteria(self) -> tuple[int, int, float]:
        """A fixed iteration count for ``undistort_inside``: OpenCV's stopping test on the reprojection
        error costs as much as the iterations; a fixed count that converges over the image does not."""
        w, h = self.camera.width, self.camera.height
        u, v = np.meshgrid(np.linspace(-0.05 * w, 1.05 * w, 23), np.linspace(-0.05 * h, 1.05 * h, 17))
        grid = np.column_stack([u.ravel(), v.ravel()]).reshape(-1, 1, 2)
        exact = cv2.undistortPoints(grid, self.K, self.dist, R=None, P=self.K, criteria=_CRITERIA)
        for n in range(1, _MAX_FIXED_ITERATIONS + 1):
            criteria = (cv2.TERM_CRITERIA_COUNT, n, 0.0)
            fixed = cv2.undistortPoints(grid, self.K, self.dist, R=None, P=self.K, criteria=criteria)
            if float(np.max(np.abs(fixed - exact))) <= _FIXED_TOLERANCE_PX:
                return criteria
        return _CRITERIA

    def undistort(self, uv: np.ndarray) -> np.ndarray:
        """Image pixels (n, 2), all finite -> ideal pinhole pixels (n, 2) (as ``undistort_pixels``)."""
        if not self.active:
            return np.array(uv, dtype=float).reshape(-1, 2)
        return cv2.undistortPoints(np.asarray(uv, dtype=float).reshape(-1, 1, 2), self.K, self.dist, R=None, P=self.K,
                                   criteria=_CRITERIA).reshape(-1, 2)

    def undistort_inside(self, uv: np.ndarray) -> np.ndarray:
        """``undistort`` for points (n, 2) in the image (or just around it): within 1e-9 px of it, faster."""
        if not self.active:
            return np.array(uv, dtype=float).reshape(-1, 2)
        if self._inside_criteria is None:
            self._inside_criteria = self._fixed_criteria()
        points = np.ascontiguousarray(uv, dtype=float).reshape(-1, 2)
        if self._inside_criteria[0] != cv2.TERM_CRITERIA_COUNT:  # (no fixed count converged: OpenCV's own test)
            return cv2.undistortPoints(points.reshape(-1, 1, 2), self.K, self.dist, R=None, P=self.K,
                                       criteria=self._inside_criteria).reshape(-1, 2)
        out = np.empty_like(points)
        _undistort_fixed(points, self.intrinsics, self.coefficients, self._inside_criteria[1], out)
        return out

    def distort_point(self, u: float, v: float) -> tuple[float, float]:
        """One ideal pixel -> where the lens images it (``distort_pixels``'s arithmetic, on floats)."""
        if not self.active:
            return u, v
        fx, fy, cx, cy, ifx, ify = self._intrinsics
        x, y = distort_xy((u - cx) * ifx, (v - cy) * ify, *self._coeffs)
        return x * fx + cx, y * fy + cy


@lru_cache(maxsize=64)
def _cached_lens(camera: PinholeCamera) -> Lens:
    return Lens(camera)


def lens_for(camera: PinholeCamera) -> Lens:
    """The ``Lens`` of a calibration, built once per distinct calibration."""
    try:
        return _cached_lens(camera)
    except TypeError:  # an unhashable distortion (a list): not cached
        return Lens(camera)


def distort_pixels(uv: np.ndarray, camera: PinholeCamera, dist: Sequence[float] | np.ndarray | None = None
                   ) -> np.ndarray:
    """Ideal pinhole pixels (n, 2) -> where the lens ``dist`` (default ``camera.distortion``) images them."""
    d = camera.distortion if dist is None else dist
    uv = np.asarray(uv, dtype=float).reshape(-1, 2)
    if not np.any(np.asarray(d) != 0.0):
        return uv.copy()
    return camera.to_pixels(distort_normalised(camera.to_normalised(uv), d))


def undistort_pixels(uv: np.ndarray, camera: PinholeCamera, dist: Sequence[float] | np.ndarray | None = None
                     ) -> np.ndarray:
    """Image pixels (n, 2; NaN rows kept) -> ideal pinhole pixels, undoing the lens ``dist`` (default the camera's)."""
    uv = np.asarray(uv, dtype=float).reshape(-1, 2)
    if dist is None:
        lens = lens_for(camera)
        if not lens.active:
            return uv.copy()
        if uv.size and np.isfinite(uv).all():  # (the common case: one call)
            return lens.undistort(uv)
        K, d = lens.K, lens.dist
    else:
        d = np.asarray(dist, dtype=float)
        if not np.any(d != 0.0):
            return uv.copy()
        K = camera.K
    out = uv.copy()
    ok = np.all(np.isfinite(uv), axis=1)
    if ok.any():
        out[ok] = cv2.undistortPoints(uv[ok].reshape(-1, 1, 2), K, d, R=None, P=K,
                                      criteria=_CRITERIA).reshape(-1, 2)
    return out
