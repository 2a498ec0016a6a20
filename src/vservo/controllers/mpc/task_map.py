"""The MPC's task: the features its cost tracks, computed from the predicted points (``[task] features``).

The models predict the image points ``xy_k`` over the horizon (the exact projection of the camera's
predicted pose for the global models); a :class:`TaskMap` turns each stage's points into the task's
features with their Jacobian, ``s_k = T(xy_k)``, ``ds_k = D_k dxy_k``, so one prediction and one set of
visibility rows serve every task. ``points`` is the identity; ``polar`` gives (rho, theta) of each point
and ``moments`` (x_n, y_n, a_n, alpha) of the point set, as the classic laws' tasks
(:class:`vservo.state.Task`), so that a turn about the optical axis is a straight line in the cost.

Angles are unwrapped about their value now (:meth:`TaskMap.now`): theta_k = theta_0 + wrap(theta(xy_k) −
theta_0), alpha alike modulo pi, continuous over a horizon in which no point turns by pi or more
relative to now; the reference starts at those values, so the residuals never jump by 2 pi.
"""

from __future__ import annotations

import numpy as np

from ...features import moments_error, point_moments, polar_error, polar_features, polar_jacobian, wrap_to
from ...state import Task

__all__ = ["TaskMap"]


class TaskMap:
    """Task features of the predicted points of n targets, and their Jacobian on each stage."""

    def __init__(self, task: Task, n: int) -> None:
        self.kind, self.n = task.kind, n
        self.s_star, _, self.area_star = task.goal(np.arange(n))
        self.z_star = task.z_star
        self._anchor: np.ndarray | None = None

    @property
    def identity(self) -> bool:
        """True for the points task, whose features are the points themselves."""
        return self.kind == "points"

    @property
    def size(self) -> int:
        """Number of task features: 2n for points and polar, 4 for moments."""
        return 4 if self.kind == "moments" else 2 * self.n

    def now(self, xy_now: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(s, e) of the task now from the points (2n,) the model sees now; fixes the angles' branch
        for this step's :meth:`apply` at their values now."""
        xy = np.asarray(xy_now, dtype=float).reshape(self.n, 2)
        if self.kind == "polar":
            s = polar_features(xy)
            self._anchor = s[1::2].copy()
            return s, polar_error(s.copy(), self.s_star)
        if self.kind == "moments":
            s = point_moments(xy, self.z_star, self.area_star).s
            self._anchor = s[3:4].copy()
            return s, moments_error(s.copy(), self.s_star)
        s = xy.ravel()
        return s, s - self.s_star

    def apply(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """Task features (N, size) of the stages' points ``xy`` (N, 2n) and their Jacobian D (N, size, 2n)
        on each stage (None for points: the identity)."""
        if self.identity:
            return xy, None
        if self._anchor is None:
            raise RuntimeError("TaskMap.now() fixes the angles' branch before apply()")
        N, n = xy.shape[0], self.n
        if self.kind == "polar":
            pts = xy.reshape(N * n, 2)
            s = polar_features(pts).reshape(N, n, 2)
            s[..., 1] = self._anchor + wrap_to(s[..., 1] - self._anchor, 2.0 * np.pi)
            D = np.zeros((N, n, 2, n, 2))  # block diagonal: each point's 2 x 2 block
            idx = np.arange(n)
            D[:, idx, :, idx, :] = polar_jacobian(pts).reshape(N, n, 2, 2).transpose(1, 0, 2, 3)
            return s.reshape(N, 2 * n), D.reshape(N, 2 * n, 2 * n)
        s = np.empty((N, 4))
        D = np.empty((N, 4, 2 * n))
        for k in range(N):
            mv = point_moments(xy[k].reshape(n, 2), self.z_star, self.area_star)
            s[k], D[k] = mv.s, mv.grad
        s[:, 3] = self._anchor[0] + wrap_to(s[:, 3] - self._anchor[0], np.pi)
        return s, D

    def chain(self, xy: np.ndarray, J: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The task features of the stages' points ``xy`` (N, 2n) and their Jacobian from ``J`` (N, 2n, k),
        the points' Jacobian on each stage with respect to any k variables."""
        s, D = self.apply(xy)
        return (s, J) if D is None else (s, np.einsum("kab,kbx->kax", D, J))
