"""The view angle: the camera stays on the target's visible side, within ``limits.view_angle_max_deg``.

The view angle is the angle between the target plane's normal (on the side the camera sees at the
goal) and the line of sight from the target's centroid to the camera's optical centre
(:class:`~vservo.sensing.TargetPlane`). It depends on the camera's position only, not on where it looks.
The bound is kept on its cosine, ``cos(angle) >= cos(view_angle_max_deg)``, which is smooth head-on
where the angle itself is not.

A planar target seen at 90° or more is not visible (``TargetPlane``), so where a problem gives no
``view_angle_max_deg`` the constraint still keeps a planar target's front in view, at
:data:`VISIBLE_VIEW_ANGLE_DEG`: without it qp's and mpc's visibility rows, which see only where the
features project, let the camera orbit to the target's back (the standard suite's ``seed/rotz-180`` for
qp, ``arms/ur5-elbow-fold`` for mpc, 93° and 113°).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np

from ..sensing import TargetPlane
from .base import RowConstraint

if TYPE_CHECKING:
    from ..problem import Problem
    from ..state import ServoState


#: the view angle qp and mpc keep on a planar target when the problem bounds none: 5° short of edge-on,
#: where its image degenerates to a line and the interaction matrix is singular
VISIBLE_VIEW_ANGLE_DEG = 85.0


class ViewAngleLimit(RowConstraint):
    """The view angle stays below ``view_angle_max_deg`` over the next step (soft; module docstring).

    QP row (1), from the controller's camera pose ``state.oMc`` = (R, c) and the target's plane
    (centroid p, unit normal n, world frame): with d = c − p and cos = n·d/|d|, the camera's centre
    moves as ċ = R v (v the linear part of the twist J u), and d cos/dt = g·ċ with
    g = (n − cos·d/|d|)/|d|. The row keeps the next step's cosine above the bound to first order:
    ``−dt·gᵀ R (J u)_v <= gain·(cos − cos_max)``, in units of the cosine (slack unit 0.01, about 0.7 deg
    near 60 deg).

    MPC expression: the same cosine from the stage's predicted points in the camera frame
    (P_i = Z_i (x_i, y_i, 1)): the normal from the cross product of two edges of the target (rotations
    keep cross products), the line of sight −mean(P_i); bounded below by cos_max.
    """

    name = "view_angle"
    soft = True
    slack_unit = 1e-2
    reads: ClassVar[frozenset[str]] = frozenset({"xy", "depth"})

    def __init__(self, plane: TargetPlane, points: np.ndarray, max_deg: float, nv: int, gain: float = 1.0) -> None:
        if not 0.0 < max_deg < 90.0:
            raise ValueError(f"ViewAngleLimit: max_deg must be in (0, 90), got {max_deg!r}")
        if not 0.0 < gain <= 1.0:
            raise ValueError(f"ViewAngleLimit: gain must be in (0, 1], got {gain!r}")
        self.plane, self.max_deg, self.nv, self.gain = plane, float(max_deg), int(nv), float(gain)
        self.cos_max = math.cos(math.radians(self.max_deg))
        pts = np.asarray(points, dtype=float)
        # The best-conditioned edge pair (a, b, c) of the target for the MPC's normal, and its orientation.
        n = pts.shape[0]
        best, self.tri = -1.0, (0, 1, 2)
        for b in range(1, n):
            for c in range(b + 1, n):
                area = float(np.linalg.norm(np.cross(pts[b] - pts[0], pts[c] - pts[0])))
                if area > best:
                    best, self.tri = area, (0, b, c)
        a, b, c = self.tri
        self.sign = 1.0 if float(np.cross(pts[b] - pts[a], pts[c] - pts[a]) @ plane.normal) >= 0 else -1.0

    @classmethod
    def from_problem(cls, problem: Problem, **options: Any) -> ViewAngleLimit:
        bound = problem.limits.view_angle_max_deg
        return cls(TargetPlane.from_problem(problem), problem.target_points,
                   bound if math.isfinite(bound) else VISIBLE_VIEW_ANGLE_DEG, problem.controller_robot.nv, **options)

    @classmethod
    def applies_to(cls, problem: Problem) -> bool:
        """With ``limits.view_angle_max_deg``, or on a planar target (kept in front at VISIBLE_VIEW_ANGLE_DEG)."""
        return bool(math.isfinite(problem.limits.view_angle_max_deg)) or TargetPlane.from_problem(problem).planar

    @property
    def row_names(self) -> list[str]:
        return [self.name]

    def cosine_gradient(self, position: np.ndarray) -> tuple[float, np.ndarray]:
        """(cos of the view angle, its gradient with respect to the camera centre, world frame)."""
        d = np.asarray(position, dtype=float) - self.plane.centroid
        r = float(np.linalg.norm(d))
        cos = float(d @ self.plane.normal) / r
        return cos, (self.plane.normal - cos * d / r) / r

    def rows(self, state: ServoState, dt: float, out: tuple[np.ndarray, np.ndarray] | None = None
             ) -> tuple[np.ndarray, np.ndarray]:
        G, h = out if out is not None else (np.empty((1, self.nv)), np.empty(1))
        cos, g = self.cosine_gradient(state.oMc.translation)
        a = -dt * (g @ state.oMc.rotation)  # per unit linear velocity of the camera, camera frame
        np.dot(a, state.J[:3], out=G[0])
        h[0] = self.gain * (cos - self.cos_max)
        return G, h

    @property
    def expr_names(self) -> list[str]:
        return [self.name]

    def expr(self, q_k: Any, u_k: Any, pred: Mapping[str, Any]) -> tuple[Any, np.ndarray, np.ndarray]:
        import casadi as cs  # only the MPC needs it

        xy, Z = pred["xy"], pred["depth"]
        n = Z.shape[0]

        def point(i: int) -> Any:
            return cs.vertcat(xy[2 * i] * Z[i], xy[2 * i + 1] * Z[i], Z[i])

        a, b, c = (point(i) for i in self.tri)
        normal = self.sign * cs.cross(b - a, c - a)
        centre = point(0)
        for i in range(1, n):
            centre = centre + point(i)
        centre = centre / n
        # line of sight from the centroid to the optical centre (the origin of the camera frame): -centre
        g = -cs.dot(normal, centre) / (cs.norm_2(normal) * cs.norm_2(centre))
        return g, np.array([self.cos_max]), np.array([np.inf])
