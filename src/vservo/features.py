"""Point features: interaction matrix, derived features of the partitioned law, perceptibility."""

from __future__ import annotations

import numpy as np
from scipy.linalg.lapack import dposv as _dposv


def interaction_matrix(xy: np.ndarray, depth: np.ndarray) -> np.ndarray:
    """Stacked interaction matrix (2n, 6) of n points in normalised coordinates (docs/conventions.md).

    Row pair i maps the camera twist (v, w), in the camera frame, to (x_i', y_i').
    """
    x, y = xy[:, 0], xy[:, 1]
    iz = 1.0 / np.asarray(depth, dtype=float)
    xy_ = x * y
    n = x.shape[0]
    L = np.zeros((n, 2, 6))
    L[:, 0, 0] = L[:, 1, 1] = -iz
    L[:, :, 2] = xy * iz[:, None]
    L[:, 0, 3] = xy_
    L[:, 1, 4] = -xy_
    L[:, 0, 4] = -1.0 - x * x
    L[:, 1, 3] = 1.0 + y * y
    L[:, 0, 5] = y
    L[:, 1, 5] = -x
    return L.reshape(2 * n, 6)


def solve_least_squares(L: np.ndarray, b: np.ndarray) -> np.ndarray:
    """L^+ b: (L^T L)^-1 L^T b for a tall full-rank L (Cholesky), L^-1 b when square, and the
    minimum-norm solution for a wide or rank-deficient L."""
    k, m = L.shape
    if k > m:
        _, x, info = _dposv(L.T @ L, L.T @ b)
        if info == 0:
            return x
    elif k == m:
        try:
            return np.linalg.solve(L, b)
        except np.linalg.LinAlgError:
            pass
    return np.linalg.lstsq(L, b, rcond=None)[0]


def depth_rates(points_c: np.ndarray, twist: np.ndarray) -> np.ndarray:
    """dZ/dt of points fixed in the world for a camera twist: Z' = -v_z - Z (w_x y - w_y x)."""
    v, w = twist[:3], twist[3:]
    X, Y = points_c[:, 0], points_c[:, 1]
    return -v[2] - (w[0] * Y - w[1] * X)


def longest_segment(xy: np.ndarray) -> tuple[int, int]:
    """Indices (i, j), i < j, of the two feature points farthest apart."""
    d = np.linalg.norm(xy[:, None, :] - xy[None, :, :], axis=-1)
    i, j = np.unravel_index(int(np.argmax(d)), d.shape)
    return (int(min(i, j)), int(max(i, j)))


def segment_angle(xy: np.ndarray, pair: tuple[int, int]) -> float:
    """Image angle of the directed segment from point pair[0] to pair[1] (rad)."""
    d = xy[pair[1]] - xy[pair[0]]
    return float(np.arctan2(d[1], d[0]))


def wrap_angle(a: float) -> float:
    """Wrap an angle to (-pi, pi]."""
    w = (a + np.pi) % (2.0 * np.pi) - np.pi
    return float(np.pi if w == -np.pi else w)


def polygon_sigma(xy: np.ndarray) -> float:
    """sigma = sqrt(area) of the polygon through the points in their given order (shoelace)."""
    x, y = xy[:, 0], xy[:, 1]
    area = 0.5 * abs(float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))
    return float(np.sqrt(area))


def perceptibility(L: np.ndarray) -> float:
    """Motion perceptibility sqrt(det(L^T L)) = product of the singular values (seed §11.8)."""
    s = np.linalg.svd(L, compute_uv=False)
    return float(np.prod(s))


def condition_number(L: np.ndarray) -> float:
    """Condition number ||L|| ||L^+|| (ratio of extreme singular values)."""
    s = np.linalg.svd(L, compute_uv=False)
    return float(s[0] / s[-1]) if s[-1] > 0 else float("inf")


class DepthEstimator:
    """Online estimate of each point's depth from measured feature motion and the commanded twist.

    For a point, s' - L_w(s) w = (1/Z) A(s) v with A = [[-1, 0, x], [0, -1, y]], so the inverse depth
    is a scalar least-squares unknown. A recursive least-squares estimate with forgetting starts from
    the prior (the desired depth) with weight ``prior_weight``; it is only informed by translation.
    Between measurements the estimate is carried along with the known twist (the inverse depth rho
    moves as rho' = rho^2 v_z + rho (w_x y - w_y x)), so it tracks a depth that changes, e.g. while
    the camera approaches the target, instead of averaging the past depths.
    """

    def __init__(self, prior_depth: np.ndarray, prior_weight: float = 1e-4, forgetting: float = 0.995,
                 min_depth: float = 0.05, max_depth: float = 100.0) -> None:
        self.prior = 1.0 / np.asarray(prior_depth, dtype=float)
        self.prior_weight = prior_weight
        self.forgetting = forgetting
        self.min_depth, self.max_depth = min_depth, max_depth
        self.reset()

    def reset(self) -> None:
        n = self.prior.shape[0]
        self.info = np.full(n, self.prior_weight)
        self.moment = self.prior * self.prior_weight
        self._prev_xy: np.ndarray | None = None
        self._last_xy = np.full((n, 2), np.nan)  # last position each point was seen at
        self._prev_twist: np.ndarray | None = None

    @property
    def depth(self) -> np.ndarray:
        inv = self.moment / self.info
        return 1.0 / np.clip(inv, 1.0 / self.max_depth, 1.0 / self.min_depth)

    def update(self, xy: np.ndarray, dt: float) -> np.ndarray:
        """Fold in the motion from the previous measurement under the previous twist; return depths.

        A NaN row is a point not seen in this frame: it gives no sample (nor does the frame after it),
        and its estimate is carried along with the twist from where it was last seen.
        """
        xy = np.asarray(xy, dtype=float)
        seen = np.isfinite(xy).all(axis=1)
        if self._prev_xy is not None and self._prev_twist is not None and dt > 0:
            v, w = self._prev_twist[:3], self._prev_twist[3:]
            both = seen & np.isfinite(self._prev_xy).all(axis=1)
            if both.any():
                prev, cur = self._prev_xy[both], xy[both]
                xm = 0.5 * (cur + prev)  # midpoint: second-order accurate over the step
                Lw = interaction_matrix(xm, np.ones(len(xm)))[:, 3:].reshape(-1, 2, 3)
                b = (cur - prev) / dt - Lw @ w
                a = np.stack([-v[0] + xm[:, 0] * v[2], -v[1] + xm[:, 1] * v[2]], axis=-1)
                self._predict(prev, v, w, 0.5 * dt, both)  # to the midpoint, where the sample applies
                self.info[both] = self.forgetting * self.info[both] + np.sum(a * a, axis=1)
                self.moment[both] = self.forgetting * self.moment[both] + np.sum(a * b, axis=1)
                self._predict(xm, v, w, 0.5 * dt, both)
            others = ~both & np.isfinite(self._last_xy).all(axis=1)
            if others.any():  # not seen in both frames: carried along from the last known position
                self._predict(self._last_xy[others], v, w, dt, others)
        self._prev_xy = xy.copy()
        self._last_xy[seen] = xy[seen]
        return self.depth

    def _predict(self, xy: np.ndarray, v: np.ndarray, w: np.ndarray, dt: float, rows: np.ndarray) -> None:
        rho = self.moment[rows] / self.info[rows]
        rho = rho + dt * rho * (rho * v[2] + w[0] * xy[:, 1] - w[1] * xy[:, 0])
        self.moment[rows] = rho * self.info[rows]

    def commanded(self, twist: np.ndarray) -> None:
        """Record the camera twist applied until the next measurement (a non-finite twist counts as zero)."""
        tw = np.asarray(twist, dtype=float).copy()
        self._prev_twist = tw if np.all(np.isfinite(tw)) else np.zeros_like(tw)
