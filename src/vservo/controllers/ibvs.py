"""Classic image-based law xi = -lambda L^+ e (seed §11.5), with ViSP's choices of L and inverse.

L and e are the problem's task ([task] features: points, polar or moments). The ``pinv`` inverse is the
minimum-norm least-squares solution by the SVD (``features.solve_least_squares``, LAPACK dgelss), never
the normal equations, which square cond(L). A singular value below
``singular_tol`` times the largest counts as zero; a step with a singular L reports it in
``last_info.extra`` (``singular``, ``rank``, ``condition_number``) and, when no command reduces the
error (e outside the range of L: the mean L at a turn by pi), stops the robot as a failed step.
"""

from __future__ import annotations

import math
from typing import ClassVar

import numpy as np

from ..features import TASK_FEATURES, least_squares_rank
from ..state import ServoState
from . import register
from .base import Param, TwistController


def adaptive_gain(norm_e: float, gain_zero: float, gain_inf: float, slope_zero: float) -> float:
    """ViSP's adaptive gain: (l0 - linf) exp(-l0' |e| / (l0 - linf)) + linf."""
    d = gain_zero - gain_inf
    if d <= 0:
        return gain_inf
    return d * math.exp(-slope_zero * norm_e / d) + gain_inf


#: a singular step whose command moves the features by less than this fraction of |e| is a stall (module doc)
STALL_RATIO = 1e-6


@register
class IBVS(TwistController):
    """IBVS with the current, desired or mean interaction matrix."""

    name = "ibvs"
    TASKS: ClassVar[tuple[str, ...]] = TASK_FEATURES
    summary = "classic IBVS: xi = -gain L^+ e (current / desired / mean L)"
    PARAMS: ClassVar[dict[str, Param]] = {
        "gain": Param(1.0, "lambda, 1/s (the value at infinity when adaptive)", minimum=0.0),
        "interaction": Param("current", "interaction matrix", ("current", "desired", "mean")),
        "inverse": Param("pinv", "inverse of L", ("pinv", "transpose", "damped")),
        "singular_tol": Param(1e-10, "'pinv': singular values below singular_tol x the largest count as zero "
                                     "(a truncated SVD pseudo-inverse; the step's info reports the singularity)",
                              minimum=0.0, maximum=1.0),
        "damping": Param(0.05, "damping mu of the 'damped' inverse (L^T L + mu^2 I)^-1 L^T", minimum=0.0),
        "adaptive": Param(False, "use ViSP's adaptive gain lambda(|e|)"),
        "gain_zero": Param(4.0, "adaptive gain at |e| = 0, 1/s", minimum=0.0),
        "slope_zero": Param(30.0, "slope of the adaptive gain at |e| = 0", minimum=0.0),
        "smooth_start": Param(0.0, "mu, 1/s: remove the initial velocity jump by adding "
                                   "lambda exp(-mu t) L^+ e(0) (0: off)", minimum=0.0),
    }

    def setup(self) -> None:
        desired = self.params["interaction"] == "desired"
        self._desired_inverse = self._inverse(self.ctx.task_desired_interaction()) if desired else None
        self._twist0: np.ndarray | None = None

    def _inverse(self, L: np.ndarray) -> np.ndarray:
        kind = self.params["inverse"]
        if kind == "transpose":
            return L.T
        if kind == "damped":
            mu = self.params["damping"]
            return np.linalg.solve(L.T @ L + mu * mu * np.eye(L.shape[1]), L.T)
        return np.linalg.pinv(L)

    def _singular_step(self, L: np.ndarray, e: np.ndarray, direction: np.ndarray, rank: int, cond: float) -> None:
        """A singular L: the truncated pseudo-inverse still moves the features when e has a part in L's range
        (the mean L at a turn by pi/2); when it has none (the mean L at a turn by pi: its v_z and w_z columns
        vanish, and e lies outside the range of the rest) the law commands nothing and only rounding would
        move the robot, into an unstable loop: the robot is stopped and the step fails, saying why."""
        info = {"singular": True, "condition_number": cond, "rank": rank}
        moved = float(np.linalg.norm(L @ direction))
        if moved <= STALL_RATIO * float(np.linalg.norm(e)):
            self._stop = (f"singular interaction matrix (rank {rank} of {min(L.shape)}, condition number {cond:.3g}) "
                          f"and the error outside its range: no command reduces it; robot stopped", info)
        else:
            self._note = info

    def interaction(self, state: ServoState) -> np.ndarray:
        """The task's interaction matrix of this step: current, desired (the goal's rows of the features in
        this frame) or their mean."""
        mode = self.params["interaction"]
        L = state.task_L
        assert L is not None
        if mode == "current":
            return L
        L_star = self.ctx.task_desired_interaction(state.index)
        if mode == "desired":
            return L_star
        return 0.5 * (L + L_star)

    def twist(self, state: ServoState) -> np.ndarray:
        p = self.params
        gain = p["gain"]
        e = state.task_e
        assert e is not None
        if p["adaptive"]:
            gain = adaptive_gain(float(np.linalg.norm(e)), p["gain_zero"], p["gain"], p["slope_zero"])
        if self._desired_inverse is not None and state.index.size == self.ctx.n:
            direction = self._desired_inverse @ e
        elif p["inverse"] == "pinv":
            L = self.interaction(state)
            direction, rank, cond = least_squares_rank(L, e, p["singular_tol"])
            if rank < min(L.shape):
                self._singular_step(L, e, direction, rank, cond)
                if self._stop is not None:
                    return np.zeros(6)
        else:
            direction = self._inverse(self.interaction(state)) @ e
        twist = -gain * direction
        if p["smooth_start"] > 0:
            if self._twist0 is None:
                self._twist0 = direction.copy()
            twist = twist + gain * math.exp(-p["smooth_start"] * state.t) * self._twist0
        return twist
