"""Corke-Hutchinson partitioned law (seed §11.7): (v_z, w_z) from image size and angle, the rest by IBVS."""

from __future__ import annotations

import math
from typing import ClassVar

import numpy as np

from ..features import longest_segment, polygon_sigma, segment_angle, wrap_angle
from ..state import ServoState
from . import register
from .base import Param, TwistController

_XY = [0, 1, 3, 4]  # v_x, v_y, w_x, w_y
_Z = [2, 5]  # v_z, w_z


@register
class Partitioned(TwistController):
    """w_z = gain_wz (theta - theta*), v_z = gain_z ln(sigma*/sigma), xi_xy = -L_xy^+ (gain e + L_z xi_z)."""

    name = "partitioned"
    summary = "partitioned (Corke-Hutchinson): z-axis from segment angle and polygon size"
    PARAMS: ClassVar[dict[str, Param]] = {
        "gain": Param(1.0, "lambda of the xy part, 1/s", minimum=0.0),
        "gain_z": Param(1.0, "gamma_vz, m/s per unit of ln(sigma*/sigma)", minimum=0.0),
        "gain_wz": Param(1.0, "gamma_wz, 1/s", minimum=0.0),
    }

    def setup(self) -> None:
        self.sigma_star = polygon_sigma(self.ctx.xy_star)

    def z_twist(self, state: ServoState) -> tuple[float, float, tuple[int, int]]:
        pair = longest_segment(state.xy)
        theta = segment_angle(state.xy, pair)
        theta_star = segment_angle(self.ctx.xy_star, pair)
        w_z = self.params["gain_wz"] * wrap_angle(theta - theta_star)
        sigma = polygon_sigma(state.xy)
        v_z = self.params["gain_z"] * math.log(self.sigma_star / sigma) if sigma > 0 else 0.0
        return v_z, w_z, pair

    def twist(self, state: ServoState) -> np.ndarray:
        v_z, w_z, _ = self.z_twist(state)
        xi_z = np.array([v_z, w_z])
        L = state.L
        rhs = self.params["gain"] * state.e + L[:, _Z] @ xi_z
        xi_xy = -np.linalg.lstsq(L[:, _XY], rhs, rcond=None)[0]
        twist = np.empty(6)
        twist[_XY] = xi_xy
        twist[_Z] = xi_z
        return twist
