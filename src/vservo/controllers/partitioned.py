"""Corke-Hutchinson partitioned law (seed §11.7): (v_z, w_z) from image size and angle, the rest by IBVS.

Two details of the implementation matter on small targets (features near the image centre):

* ``L_xy`` is badly conditioned there: the columns of v_x and w_y (and of v_y and w_x) differ only by
  terms of order x^2, their combination being an orbit of the camera about the target. The exact
  least-squares solution of ``L_xy xi_xy = -(gain e + L_z xi_z)`` is unstable along a rotation about
  the optical axis: once the camera tilts slightly, the depths of the points differ, the near-null
  direction of ``L_xy`` turns towards the image rotation that the z-part performs (which no xy motion
  can produce), and ``L_xy^+`` amplifies that by ``1 / sigma_min^2`` into an orbit that tilts the
  camera further. The linearised tilt dynamics of the exact law have eigenvalues of about +100/s on
  a 0.2 m square at 1 m (+280/s on ViSP's ROT_Z case), so pixel noise or rounding makes the camera
  swing about the target. A damped least squares ``(L_xy^T L_xy + mu^2 I)^-1 L_xy^T`` with
  ``mu^2 = damping * |L_wz w_z|`` (the image speed of that rotation) brings those eigenvalues
  below 0.5/s; ``mu`` vanishes when no rotation about the optical axis is commanded (translations,
  and at the goal), where the law is the seed's exact one. The price: while w_z is large the orbit
  direction is slow, so displacements that need both (ViSP's ROT_X and COMPLEX) converge slowly.
* The xy part servoes on the problem's task: ``points`` (the seed's law) or ``polar`` (rho, theta of each
  point, whose L_z columns absorb the z-part's rotation); ``moments`` is refused (``TASKS_WHY``).
* The longest segment of a square is either diagonal; the pair is kept until another becomes clearly
  longer (``hysteresis``), and the angle error is followed continuously so that a rotation by pi
  does not flip the sign of w_z from one step to the next.
"""

from __future__ import annotations

import math
from typing import ClassVar

import numpy as np

from ..features import polygon_sigma, segment_angle, wrap_angle
from ..state import ServoState
from . import register
from .base import Param, TwistController

_XY = [0, 1, 3, 4]  # v_x, v_y, w_x, w_y
_Z = [2, 5]  # v_z, w_z


@register
class Partitioned(TwistController):
    """w_z = gain_wz (theta - theta*), v_z = gain_z ln(sigma*/sigma), xi_xy = -L_xy^+ (gain e + L_z xi_z)."""

    name = "partitioned"
    TASKS: ClassVar[tuple[str, ...]] = ("points", "polar")
    TASKS_WHY: ClassVar[str] = ("the partitioned law's z-part already servoes the area and the orientation, and "
                                "its xy part needs features that fix v_x, v_y, w_x, w_y, which the 4 moment "
                                "features do not")
    summary = "partitioned (Corke-Hutchinson): z-axis from segment angle and polygon size"
    PARAMS: ClassVar[dict[str, Param]] = {
        "gain": Param(1.0, "lambda of the xy part, 1/s", minimum=0.0),
        "gain_z": Param(1.0, "gamma_vz, m/s per unit of ln(sigma*/sigma)", minimum=0.0),
        "gain_wz": Param(1.0, "gamma_wz, 1/s", minimum=0.0),
        "damping": Param(0.3, "c in mu^2 = c |L_wz w_z| of the damped L_xy inverse (L_wz: the w_z column "
                              "of L; 0: the exact pseudo-inverse, unstable on small targets)", minimum=0.0),
        "hysteresis": Param(0.05, "relative margin by which another segment must be longer to replace the "
                                  "current longest segment", minimum=0.0),
    }

    def setup(self) -> None:
        self.sigma_star = polygon_sigma(self.ctx.xy_star)
        self._pair: tuple[int, int] | None = None
        self._angle_error: float | None = None
        self._index: np.ndarray | None = None  # the features of the last step (pair indices refer to them)
        self._xy_star = self.ctx.xy_star

    def select_pair(self, xy: np.ndarray) -> tuple[int, int]:
        """The longest segment between two features, kept until another is longer by ``hysteresis``."""
        d = np.linalg.norm(xy[:, None, :] - xy[None, :, :], axis=-1)
        i, j = np.unravel_index(int(np.argmax(d)), d.shape)
        best = (int(min(i, j)), int(max(i, j)))
        if self._pair is None or d[best] > (1.0 + self.params["hysteresis"]) * d[self._pair]:
            if best != self._pair:
                self._angle_error = None  # another segment: its error starts from its own wrapped value
            self._pair = best
        return self._pair

    def z_twist(self, state: ServoState) -> tuple[float, float, tuple[int, int]]:
        """(v_z, w_z, segment pair) of the z-part of the law."""
        if self._index is None or not np.array_equal(self._index, state.index):
            # another subset of features: the goal's segment and polygon of the same subset
            self._index = state.index.copy()
            self._xy_star = self.ctx.goal_xy(state.index)
            self.sigma_star = polygon_sigma(self._xy_star)
            self._pair, self._angle_error = None, None
        pair = self.select_pair(state.xy)
        raw = segment_angle(state.xy, pair) - segment_angle(self._xy_star, pair)
        if self._angle_error is None:
            err = wrap_angle(raw)
        else:  # continuous in time: a step never jumps between +pi and -pi
            err = self._angle_error + wrap_angle(raw - self._angle_error)
            if abs(err) > 2.0 * math.pi:
                err = wrap_angle(raw)
        self._angle_error = err
        # theta' = -w_z in these conventions (docs/conventions.md), so w_z = gain_wz (theta - theta*)
        w_z = self.params["gain_wz"] * err
        sigma = polygon_sigma(state.xy)
        v_z = self.params["gain_z"] * math.log(self.sigma_star / sigma) if sigma > 0 else 0.0
        return v_z, w_z, pair

    def xy_twist(self, L: np.ndarray, rhs: np.ndarray, w_z: float) -> np.ndarray:
        """xi_xy = -(L_xy^T L_xy + mu^2 I)^-1 L_xy^T rhs with mu^2 = damping |L_wz w_z| (module docstring)."""
        A = L[:, _XY]
        mu2 = self.params["damping"] * abs(w_z) * float(np.linalg.norm(L[:, 5]))
        try:
            return -np.linalg.solve(A.T @ A + mu2 * np.eye(4), A.T @ rhs)
        except np.linalg.LinAlgError:  # rank-deficient L_xy without damping: minimum-norm solution
            return -np.linalg.lstsq(A, rhs, rcond=None)[0]

    def twist(self, state: ServoState) -> np.ndarray:
        v_z, w_z, _ = self.z_twist(state)
        xi_z = np.array([v_z, w_z])
        L, e = state.task_L, state.task_e  # the task's features ('points' or 'polar') for the xy part
        assert L is not None and e is not None
        rhs = self.params["gain"] * e + L[:, _Z] @ xi_z
        twist = np.empty(6)
        twist[_XY] = self.xy_twist(L, rhs, w_z)
        twist[_Z] = xi_z
        return twist
