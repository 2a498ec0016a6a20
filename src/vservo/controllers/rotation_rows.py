"""The camera's rotation error from the image, as extra task rows: what lets an image-based law leave the
stationary points of the points' error (the π turn about the optical axis, large 3-D rotations).

The points' error ``e`` has stationary points away from the goal, ``(L J)ᵀ e = 0`` with ``e ≠ 0``: at a turn by
π about the optical axis (a saddle: the straight image lines through the centre need an infinite retreat) and
after large 3-D rotations (a local minimum, 7-13 px from the goal in ``benchmarks/large_rotations.py``). Any law
that descends that error alone stops there, however far it looks ahead. The rows here add the rotation error
``θu`` of the camera, ``c*Rc`` estimated from the image as ``pbvs`` does (PnP on the target model; the goal's from
the goal image), with ``d(θu)/dt = Jlog3(c*Rc) ω``::

    rows  w·r·Jlog3(c*Rc) [0 I] J u ,   error  w·r·θu

``r`` (normalised image units) is the norm of the goal points about their centroid, so that ``r·θ`` is the arc
the points sweep in a turn by θ about the optical axis: ``weight`` = 1 weighs the rotation as the points' own
motion. Both errors vanish at the goal image only (the estimate is a function of the image), so the rows never
move the law's fixed point; between, they keep the camera turning towards the goal's orientation, where the
points' error alone would retreat or stall.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from ..pose import estimate_pose
from ..state import ServoContext, ServoState

__all__ = ["PoseEstimate", "RotationRows"]


#: the per-frame estimate stops once a Gauss–Newton step is below 1e-4 (squared: 1e-8): from the last frame's pose
#: the steps shrink quadratically (9e-3, 4e-5, 1.6e-9 on seed/rotz-90 under the mpc, measured), so the third
#: iteration, which estimate_pose's default 1e-12 waits for, moves the pose by about 1e-9 (pixel noise is 1e-4)
FRAME_TOL = 1e-8


class PoseEstimate:
    """The camera pose estimated from each frame's points (PnP, warm-started from the last frame's estimate) and
    the goal pose estimated once from the goal image, both in the controller's own (possibly miscalibrated)
    camera model."""

    def __init__(self, ctx: ServoContext, target_points: np.ndarray) -> None:
        self.target_points = np.asarray(target_points, dtype=float)
        self.oMc_star = estimate_pose(ctx.xy_star, self.target_points)
        self._last: pin.SE3 | None = None

    def reset(self) -> None:
        """Forget the warm start (a new run)."""
        self._last = None

    def current(self, state: ServoState) -> pin.SE3 | None:
        """oMc of this frame's usable points (None when they cannot fix a pose: fewer than 3, or a failed fit)."""
        if state.index.size < 3:
            return None
        guess = self._last if self._last is not None or state.index.size >= 4 else self.oMc_star
        try:
            oMc = estimate_pose(state.xy, self.target_points[state.index], guess, tol=FRAME_TOL)
        except (ValueError, np.linalg.LinAlgError, FloatingPointError):  # a degenerate view: no pose this frame
            return None
        if not (np.all(np.isfinite(oMc.translation)) and np.all(np.isfinite(oMc.rotation))):
            return None
        self._last = oMc
        return oMc

    def to_goal(self, state: ServoState) -> pin.SE3 | None:
        """c*Mc, the current camera in the goal camera's frame (None: no estimate this frame)."""
        oMc = self.current(state)
        return None if oMc is None else self.oMc_star.actInv(oMc)


class RotationRows:
    """The rotation error's rows of a controller's task (module docstring)."""

    def __init__(self, ctx: ServoContext, target_points: np.ndarray, weight: float) -> None:
        self.pose = PoseEstimate(ctx, target_points)
        xs = np.asarray(ctx.xy_star, dtype=float)
        self.scale = float(weight) * float(np.linalg.norm(xs - xs.mean(axis=0)))
        #: θu (3,) of the last frame (rad), None before one or when the pose could not be estimated
        self.theta_u: np.ndarray | None = None

    def rows(self, state: ServoState) -> tuple[np.ndarray, np.ndarray] | None:
        """(A (3, nv), e (3,)): the rows' rate per unit of the command and their error, both scaled by w·r;
        None when this frame fixes no pose (the law then servoes on its task alone)."""
        cMg = self.pose.to_goal(state)
        if cMg is None:
            self.theta_u = None
            return None
        R = cMg.rotation
        theta_u = pin.log3(R)
        self.theta_u = theta_u
        A = self.scale * (pin.Jlog3(R) @ state.J[3:])
        return A, self.scale * theta_u


def stacked_task(state: ServoState, rotation: RotationRows | None) -> tuple[np.ndarray, np.ndarray]:
    """The task's (A, e) with the rotation rows below it when they apply: ``A u`` is the rate of ``e``."""
    A, e = state.task_LJ, state.task_e
    assert e is not None
    extra = None if rotation is None else rotation.rows(state)
    if extra is None:
        return A, e
    return np.vstack([A, extra[0]]), np.concatenate([e, extra[1]])
