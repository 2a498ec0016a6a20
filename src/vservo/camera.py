"""Pinhole camera: projection of world points, pixel <-> normalised coordinates, image margins."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pinocchio as pin

# Depth below which a point counts as at or behind the camera centre.
MIN_DEPTH_M = 1e-6


@dataclass(frozen=True)
class Projection:
    """Points seen by a camera: camera-frame coordinates, normalised coordinates and depths.

    ``xy`` is NaN for points that are not in front of the camera (``in_front`` False).
    """

    points_c: np.ndarray  # (n, 3) in the camera frame
    xy: np.ndarray  # (n, 2) normalised image coordinates
    depth: np.ndarray  # (n,) z in the camera frame, m
    in_front: np.ndarray  # (n,) bool

    @property
    def all_in_front(self) -> bool:
        return bool(np.all(self.in_front))


@dataclass(frozen=True)
class PinholeCamera:
    """Pinhole camera with pixel intrinsics.

    ``distortion`` (k1 k2 p1 p2 k3, OpenCV's order) is the lens calibration; projection here is the
    ideal pinhole, and the perception package applies or removes the distortion on real images.
    """

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    distortion: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0)
    _c: np.ndarray = field(init=False, repr=False, compare=False)
    _f: np.ndarray = field(init=False, repr=False, compare=False)
    _inv_f: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        # precomputed for the per-step conversions
        object.__setattr__(self, "_c", np.array([self.cx, self.cy]))
        object.__setattr__(self, "_f", np.array([self.fx, self.fy]))
        object.__setattr__(self, "_inv_f", np.array([1.0 / self.fx, 1.0 / self.fy]))

    @property
    def K(self) -> np.ndarray:  # noqa: N802 (the usual name)
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def to_pixels(self, xy: np.ndarray) -> np.ndarray:
        """Normalised (n, 2) -> pixels (n, 2)."""
        return np.asarray(xy, dtype=float) * self._f + self._c

    def to_normalised(self, uv: np.ndarray) -> np.ndarray:
        """Pixels (n, 2) -> normalised (n, 2)."""
        return (np.asarray(uv, dtype=float) - self._c) * self._inv_f

    def transform(self, oMc: pin.SE3, points_o: np.ndarray) -> np.ndarray:
        """World points (n, 3) -> camera frame (n, 3)."""
        R, p = oMc.rotation, oMc.translation
        return (np.asarray(points_o, dtype=float) - p) @ R

    def project(self, oMc: pin.SE3, points_o: np.ndarray) -> Projection:
        """Project world points for a camera at pose ``oMc``; never divides by a zero depth."""
        pc = self.transform(oMc, points_o)
        return self.project_camera_points(pc)

    @staticmethod
    def project_camera_points(points_c: np.ndarray) -> Projection:
        """Project points given in the camera frame."""
        z = points_c[:, 2]
        in_front = z > MIN_DEPTH_M
        safe_z = np.where(in_front, z, 1.0)
        xy = points_c[:, :2] / safe_z[:, None]
        xy[~in_front] = np.nan
        return Projection(points_c=points_c, xy=xy, depth=z.copy(), in_front=in_front)

    def margins_px(self, uv: np.ndarray) -> np.ndarray:
        """Distance in pixels of each feature to the nearest image border (negative outside, -inf if NaN)."""
        uv = np.asarray(uv, dtype=float)
        m = np.minimum.reduce([uv[..., 0], self.width - uv[..., 0], uv[..., 1], self.height - uv[..., 1]])
        return np.where(np.isfinite(m), m, -np.inf)

    def with_errors(self, focal_scale: float = 1.0, principal_offset_px: tuple[float, float] = (0.0, 0.0)
                    ) -> PinholeCamera:
        """A miscalibrated copy: focal lengths scaled, principal point shifted (for robustness studies)."""
        return PinholeCamera(self.width, self.height, self.fx * focal_scale, self.fy * focal_scale,
                             self.cx + principal_offset_px[0], self.cy + principal_offset_px[1], self.distortion)
