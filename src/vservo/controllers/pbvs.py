"""Position-based law for reference: the pose is estimated from the measured points by PnP."""

from __future__ import annotations

from typing import ClassVar

import numpy as np
import pinocchio as pin

from ..features import TASK_FEATURES
from ..pose import estimate_pose
from ..state import ServoState
from . import register
from .base import Param, TwistController


@register
class PBVS(TwistController):
    """e = (t, theta u) of c*Mc (estimated); v = -gain R^T t, w = -gain theta u: a straight camera path."""

    name = "pbvs"
    #: its error is the estimated pose, whatever features the task names: every task is accepted
    TASKS: ClassVar[tuple[str, ...]] = TASK_FEATURES
    summary = "PBVS on the PnP pose estimate (straight-line camera path)"
    PARAMS: ClassVar[dict[str, Param]] = {
        "gain": Param(1.0, "lambda, 1/s", minimum=0.0),
    }

    def setup(self) -> None:
        ctx = self.ctx
        # The desired pose as the controller sees it: from the goal image and its own intrinsics.
        self.oMc_star = estimate_pose(ctx.xy_star, self.problem.target_points)
        self._estimate: pin.SE3 | None = None

    def twist(self, state: ServoState) -> np.ndarray:
        guess = self._estimate
        if guess is None and state.index.size < 4:  # too few points for the linear initial pose
            guess = self.oMc_star
        oMc = estimate_pose(state.xy, self.problem.target_points[state.index], guess)
        self._estimate = oMc
        cdMc = self.oMc_star.actInv(oMc)
        t, R = cdMc.translation, cdMc.rotation
        gain = self.params["gain"]
        return np.concatenate([-gain * (R.T @ t), -gain * pin.log3(R)])
