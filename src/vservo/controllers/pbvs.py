"""Position-based law for reference: the pose is estimated from the measured points by PnP."""

from __future__ import annotations

from typing import ClassVar

import numpy as np
import pinocchio as pin

from ..features import TASK_FEATURES
from ..state import ServoState
from . import register
from .base import Param, TwistController
from .rotation_rows import PoseEstimate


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
        # The desired pose as the controller sees it: from the goal image and its own intrinsics.
        self.pose = PoseEstimate(self.ctx, self.problem.target_points)

    def twist(self, state: ServoState) -> np.ndarray:
        cdMc = self.pose.to_goal(state)
        if cdMc is None:  # no pose from this frame's points: stop for this step
            self._stop = ("pbvs: no pose estimate from this frame's points", {})
            return np.zeros(6)
        t, R = cdMc.translation, cdMc.rotation
        gain = self.params["gain"]
        return np.concatenate([-gain * (R.T @ t), -gain * pin.log3(R)])
