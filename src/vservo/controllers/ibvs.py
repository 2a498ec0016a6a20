"""Classic image-based law xi = -lambda L^+ e (seed §11.5), with ViSP's choices of L and inverse."""

from __future__ import annotations

import math
from typing import ClassVar

import numpy as np

from ..features import solve_least_squares
from ..state import ServoState
from . import register
from .base import Param, TwistController


def adaptive_gain(norm_e: float, gain_zero: float, gain_inf: float, slope_zero: float) -> float:
    """ViSP's adaptive gain: (l0 - linf) exp(-l0' |e| / (l0 - linf)) + linf."""
    d = gain_zero - gain_inf
    if d <= 0:
        return gain_inf
    return d * math.exp(-slope_zero * norm_e / d) + gain_inf


@register
class IBVS(TwistController):
    """IBVS with the current, desired or mean interaction matrix."""

    name = "ibvs"
    summary = "classic IBVS: xi = -gain L^+ e (current / desired / mean L)"
    PARAMS: ClassVar[dict[str, Param]] = {
        "gain": Param(1.0, "lambda, 1/s (the value at infinity when adaptive)", minimum=0.0),
        "interaction": Param("current", "interaction matrix", ("current", "desired", "mean")),
        "inverse": Param("pinv", "inverse of L", ("pinv", "transpose", "damped")),
        "damping": Param(0.05, "damping mu of the 'damped' inverse (L^T L + mu^2 I)^-1 L^T", minimum=0.0),
        "adaptive": Param(False, "use ViSP's adaptive gain lambda(|e|)"),
        "gain_zero": Param(4.0, "adaptive gain at |e| = 0, 1/s", minimum=0.0),
        "slope_zero": Param(30.0, "slope of the adaptive gain at |e| = 0", minimum=0.0),
        "smooth_start": Param(0.0, "mu, 1/s: remove the initial velocity jump by adding "
                                   "lambda exp(-mu t) L^+ e(0) (0: off)", minimum=0.0),
    }

    def setup(self) -> None:
        self._desired_inverse = self._inverse(self.ctx.L_star) if self.params["interaction"] == "desired" else None
        self._twist0: np.ndarray | None = None

    def _inverse(self, L: np.ndarray) -> np.ndarray:
        kind = self.params["inverse"]
        if kind == "transpose":
            return L.T
        if kind == "damped":
            mu = self.params["damping"]
            return np.linalg.solve(L.T @ L + mu * mu * np.eye(L.shape[1]), L.T)
        return np.linalg.pinv(L)

    def interaction(self, state: ServoState) -> np.ndarray:
        mode = self.params["interaction"]
        if mode == "current":
            return state.L
        L_star = self.ctx.desired_interaction(state.index)  # the goal's rows of the features in this frame
        if mode == "desired":
            return L_star
        return 0.5 * (state.L + L_star)

    def twist(self, state: ServoState) -> np.ndarray:
        p = self.params
        gain = p["gain"]
        if p["adaptive"]:
            gain = adaptive_gain(float(np.linalg.norm(state.e)), p["gain_zero"], p["gain"], p["slope_zero"])
        if self._desired_inverse is not None and state.index.size == self.ctx.n:
            direction = self._desired_inverse @ state.e
        elif p["inverse"] == "pinv":
            direction = solve_least_squares(self.interaction(state), state.e)
        else:
            direction = self._inverse(self.interaction(state)) @ state.e
        twist = -gain * direction
        if p["smooth_start"] > 0:
            if self._twist0 is None:
                self._twist0 = direction.copy()
            twist = twist + gain * math.exp(-p["smooth_start"] * state.t) * self._twist0
        return twist
