"""The free camera as a six-joint arm: its pose in exponential coordinates about the pose now.

The camera's pose at stage k is ``c_now · Exp(q_k)`` (Exp: the SE(3) exponential of the twist coordinates
``q_k = (ρ, φ)``), with ``q_0 = 0`` and ``q_(k+1) = q_k + Tp u_k``. The inputs are the rates of that chart, so the
model has the arm's stage form: the features at stage k depend on the inputs before it only through q_k, block
(k, j) of their Jacobian is one matrix for every j <= k, and the banded route (``banded.py``, O(N)) applies.
:class:`~vservo.controllers.mpc.models.FreeGlobal` chains the body twists instead; its sensitivities
multiply from stage to stage and its condensed Hessian is dense (O(N³)).

The first input is the camera's body twist itself: at ``q = 0`` the chart's Jacobian is the identity, and a
constant rate ``u_0`` from ``q = 0`` is the screw motion of the twist ``u_0`` (``Exp(t u_0)``), exactly what the
free camera executes. Later inputs are rates of the chart; the twist they stand for is ``Jr(q_k) u_k`` (Jr: the
right Jacobian of Exp), which differs from ``u_k`` at second order in ``q_k`` and not at all for a turn about one
fixed axis. The twist limits bound ``u_k`` at every stage, so they hold exactly where they are executed (the first
input) and approximately over the rest of the plan. The chart is singular only at a rotation of 2π within one
horizon.
"""

from __future__ import annotations

import casadi as cs
import numpy as np

from ...casadi_kinematics import project_points, se3_exp
from ...robots import Robot
from ...state import ServoState
from .models import ArmGlobal, in_frame, points_now
from .rows import StageRows

CHART_DIM = 6  # (ρ, φ): the twist coordinates of the camera's displacement from its pose now


class FreeChart(ArmGlobal):
    """Free camera, global model in the exponential chart about the pose now (module docstring)."""

    kind = "global"

    def __init__(self, robot: Robot, rows: StageRows, horizon: int, Tp: float, dt: float) -> None:
        super().__init__(robot, rows, horizon, Tp, dt)
        self.nq = CHART_DIM  # the chart's coordinates, not the free camera's pose (position, quaternion)

    def model_params(self, state: ServoState, history: np.ndarray | None = None) -> np.ndarray:
        return np.concatenate([np.zeros(CHART_DIM), points_now(state, history, self.dt).ravel()])

    def features(self, P: np.ndarray) -> np.ndarray:
        Pc = P[CHART_DIM:self.n_model_params].reshape(self.n, 3)
        return (Pc[:, :2] / Pc[:, 2:3]).ravel()

    def rows_q(self, q: cs.SX) -> cs.SX:
        return cs.SX.zeros(self.robot.nq)  # the free camera's rows read no configuration (StageRows checks)

    def observe(self, q: cs.SX, Pw: cs.SX) -> tuple[cs.SX, cs.SX]:
        """Features and depths of the points Pw (3n, 1), given in the camera frame now, seen from Exp(q)."""
        R, t = se3_exp(q[:3], q[3:])
        return project_points(in_frame(R, t, Pw, self.n))

    def structure_parts(self) -> dict[str, object]:
        return {**super().structure_parts(), "chart": "se3-exp"}
