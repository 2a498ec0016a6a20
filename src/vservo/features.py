"""Point features: interaction matrix, derived features of the partitioned law, perceptibility, and the
task features that see rotation (polar coordinates and point-set moments, each with its interaction matrix)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.linalg.lapack import dgelss as _dgelss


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


#: relative cut-off of the singular values in :func:`solve_least_squares` (``rcond`` as in ``np.linalg.lstsq``):
#: far below the 1/cond of the interaction matrices a servo loop meets (4e8 on seed/rotz-180's retreat
#: under the classic law, before it diverges), so the solution is the exact pseudo-inverse's; a singular
#: value below ``RCOND * s_max`` counts as zero (the minimum-norm solution).
RCOND = 1e-13


def _least_squares(L: np.ndarray, b: np.ndarray, rcond: float) -> tuple[np.ndarray, int, np.ndarray]:
    """(x, numerical rank, singular values) of the minimum-norm min |L x - b| by the SVD (LAPACK dgelss).

    On 8 x 6, measured here in CPU time: 30 us with this function's checks (the LAPACK call 16 us), against
    47 us for ``np.linalg.lstsq`` and 10 us for the normal equations' Cholesky it replaces.
    """
    k, m = L.shape
    total = float(L.sum()) + float(b.sum())
    if not math.isfinite(total):  # LAPACK would print its own complaint and fail
        raise np.linalg.LinAlgError(f"least squares: non-finite entries in L ({k} x {m}) or b")
    rhs = b if k >= m else np.concatenate([b, np.zeros(m - k)])
    _, x, sv, rank, _, info = _dgelss(L, rhs, cond=rcond)
    if info != 0:
        raise np.linalg.LinAlgError(f"least squares: the SVD did not converge (LAPACK dgelss info {info})")
    return np.asarray(x, dtype=float).reshape(-1)[:m], int(rank), sv


def solve_least_squares(L: np.ndarray, b: np.ndarray, rcond: float = RCOND) -> np.ndarray:
    """L^+ b, the least-squares solution of minimum norm, by the SVD (LAPACK dgelss).

    Not the normal equations, which square the condition number of ``L`` (the textbook writes
    L^+ = (L^T L)^-1 L^T; this computes the same matrix applied to ``b``, to rounding of cond(L) eps
    rather than cond(L)^2 eps). Singular values below ``rcond`` times the largest count as zero.
    """
    return _least_squares(L, b, rcond)[0]


def least_squares_rank(L: np.ndarray, b: np.ndarray, rcond: float) -> tuple[np.ndarray, int, float]:
    """(L^+ b, numerical rank, condition number) by the SVD: singular values below ``rcond * s_max`` count
    as zero, so the solution never amplifies b by more than 1 / (rcond s_max) (a truncated pseudo-inverse)."""
    x, rank, sv = _least_squares(L, b, rcond)
    cond = float(sv[0] / sv[-1]) if sv.size and sv[-1] > 0 else math.inf
    return x, rank, cond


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


# --- task features that see rotation (polar coordinates, point-set moments) -----------------------
#: the feature types a task can servo on (``[task] features``)
TASK_FEATURES: tuple[str, ...] = ("points", "polar", "moments")
#: smallest radius used in the polar interaction matrix (normalised units): the angle of a point at the
#: image centre is undefined and its row would be infinite
RHO_MIN = 1e-6


def wrap_to(a: np.ndarray, period: float) -> np.ndarray:
    """Angles (array) wrapped to (-period/2, period/2]."""
    half = 0.5 * period
    w = np.mod(np.asarray(a, dtype=float) + half, period) - half
    return np.where(w == -half, half, w)


def polar_features(xy: np.ndarray) -> np.ndarray:
    """(rho_0, theta_0, rho_1, ...) (2n,) of n points: rho = |(x, y)|, theta = atan2(y, x)."""
    rho = np.hypot(xy[:, 0], xy[:, 1])
    return np.stack([rho, np.arctan2(xy[:, 1], xy[:, 0])], axis=1).ravel()


def polar_jacobian(xy: np.ndarray) -> np.ndarray:
    """(n, 2, 2): the derivatives of each point's (rho, theta) with respect to its (x, y): rows (x, y) / rho and
    (-y, x) / rho^2 (rho floored at :data:`RHO_MIN`)."""
    x, y = xy[:, 0], xy[:, 1]
    rho = np.maximum(np.hypot(x, y), RHO_MIN)
    out = np.empty((xy.shape[0], 2, 2))
    out[:, 0, 0], out[:, 0, 1] = x / rho, y / rho
    out[:, 1, 0], out[:, 1, 1] = -y / (rho * rho), x / (rho * rho)
    return out


def polar_interaction(xy: np.ndarray, depth: np.ndarray) -> np.ndarray:
    """Interaction matrix (2n, 6) of :func:`polar_features` (P. Corke, RVC, the IBVS chapter's polar form).

    From the point rows L_x, L_y (:func:`polar_jacobian`): L_rho = (x L_x + y L_y) / rho,
    L_theta = (x L_y - y L_x) / rho^2. A rotation w_z about the optical axis gives theta' = -w_z and
    rho' = 0: a turn in place is a straight line in this feature space.
    """
    return (polar_jacobian(xy) @ interaction_matrix(xy, depth).reshape(-1, 2, 6)).reshape(-1, 6)


def polar_error(s: np.ndarray, s_star: np.ndarray) -> np.ndarray:
    """s - s* of polar features with the angle errors wrapped on one common branch.

    Each angle error is wrapped to within pi of the errors' circular mean: on a turn by pi every point's
    error is +-pi up to rounding, and wrapping each alone could give some +pi and some -pi, which cancel
    in L^+ e; about their mean they all turn the same way.
    """
    e = s - s_star
    d = e[1::2]
    mean = float(np.arctan2(np.sin(d).sum(), np.cos(d).sum()))
    e[1::2] = mean + wrap_to(d - mean, 2.0 * np.pi)
    return e


@dataclass(frozen=True)
class MomentValues:
    """Centred second moments of a point set and the task's moment features (Tahri-Chaumette 2005).

    ``grad`` (4, 2n): derivatives of (x_n, y_n, a_n, alpha) with respect to (x_0, y_0, x_1, ...).
    """

    s: np.ndarray  # (x_n, y_n, a_n, alpha)
    area: float  # a = mu20 + mu02 (the point set's "area" moment)
    anisotropy: float  # sqrt((mu20 - mu02)^2 + 4 mu11^2) / a: 0 for isotropic sets, where alpha is undefined
    grad: np.ndarray


def point_moments(xy: np.ndarray, depth_star: float, area_star: float | None = None) -> MomentValues:
    """Moment features of n points: x_n = a_n x_g, y_n = a_n y_g, a_n = Z* sqrt(a*/a),
    alpha = 1/2 atan2(2 mu11, mu20 - mu02).

    (x_g, y_g) is the centroid, mu_pq = mean((x - x_g)^p (y - y_g)^q) the centred moments, a = mu20 + mu02;
    ``depth_star`` Z* and ``area_star`` a* are the goal's (a* = a when None: the goal itself), so that a_n
    is the depth of a target parallel to the image, x_n and y_n its lateral position (O. Tahri and F.
    Chaumette, T-RO 2005; F. Chaumette, T-RO 2004 for alpha). alpha is defined modulo pi.
    """
    n = xy.shape[0]
    x, y = xy[:, 0], xy[:, 1]
    xg, yg = float(x.mean()), float(y.mean())
    dx, dy = x - xg, y - yg
    mu20, mu02, mu11 = float(dx @ dx) / n, float(dy @ dy) / n, float(dx @ dy) / n
    a = mu20 + mu02
    a_ref = a if area_star is None else area_star
    an = depth_star * np.sqrt(a_ref / a) if a > 0 else np.inf
    dm = mu20 - mu02
    r2 = dm * dm + 4.0 * mu11 * mu11
    alpha = 0.5 * float(np.arctan2(2.0 * mu11, dm))
    g = np.zeros((4, n, 2))
    # d mu20 = 2 dx/n (x), d mu02 = 2 dy/n (y), d mu11 = (dy, dx)/n: the centroid's own terms cancel
    d_a = np.stack([2.0 * dx, 2.0 * dy], axis=1) / n
    d_an = -0.5 * an / a * d_a if a > 0 else np.zeros((n, 2))
    g[0] = xg * d_an
    g[0, :, 0] += an / n
    g[1] = yg * d_an
    g[1, :, 1] += an / n
    g[2] = d_an
    d_mu11 = np.stack([dy, dx], axis=1) / n
    d_dm = np.stack([2.0 * dx, -2.0 * dy], axis=1) / n
    # d alpha = (dm d mu11 - mu11 d dm) / (dm^2 + 4 mu11^2); floored where the set is (nearly) isotropic
    g[3] = (dm * d_mu11 - mu11 * d_dm) / max(r2, (1e-9 * a) ** 2, 1e-300)
    return MomentValues(s=np.array([an * xg, an * yg, an, alpha]), area=a,
                        anisotropy=float(np.sqrt(r2) / a) if a > 0 else 0.0, grad=g.reshape(4, 2 * n))


def moments_interaction(xy: np.ndarray, depth: np.ndarray, depth_star: float, area_star: float) -> np.ndarray:
    """Interaction matrix (4, 6) of :func:`point_moments`: the chain rule through the points' rows,
    L_s = (ds/d(x, y)) L_points, exact for moments of a point set whatever the target's shape."""
    return point_moments(xy, depth_star, area_star).grad @ interaction_matrix(xy, depth)


def moments_error(s: np.ndarray, s_star: np.ndarray) -> np.ndarray:
    """s - s* of moment features, the orientation's error wrapped to (-pi/2, pi/2] (alpha is modulo pi)."""
    e = s - s_star
    e[3] = float(wrap_to(e[3], np.pi))
    return e
