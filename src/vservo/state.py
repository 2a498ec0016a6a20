"""ServoState: one evaluation per control step, shared by every controller's computation.

Missing features (docs/perception.md): a NaN (or infinite) pixel row, and under the ``current`` depth
policy a non-finite or non-positive depth, mean "this feature was not found". The state holds only
the usable features (``index`` says which target points they are); below :data:`MIN_FEATURES` usable
points :meth:`ServoContext.observe` raises :class:`~vservo.errors.InsufficientFeatures`, which
``Controller.step`` turns into a stop for that step.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
import pinocchio as pin

from .camera import PinholeCamera
from .errors import InsufficientFeatures
from .features import DepthEstimator, interaction_matrix
from .problem import Limits, Problem
from .robots import Robot

#: fewest usable points a frame needs: three points fix the camera's six degrees of freedom
MIN_FEATURES = 3


@dataclass
class ServoState:
    """What a controller knows at one step (all in the controller's own, possibly miscalibrated, model).

    Every per-feature array covers the m usable features only: ``index`` (m,) are their target-point
    indices (rows of ``problem.target_points`` and of the goal), ``pixels`` and ``xy`` (normalised) the
    measurements, ``depth`` the depths used in ``L`` (per the problem's depth policy), ``L`` (2m, 6) and
    ``e`` (2m,) over them. ``J`` is the camera Jacobian (6, nv) at ``q``.
    """

    pixels: np.ndarray  # (m, 2)
    xy: np.ndarray  # (m, 2)
    depth: np.ndarray  # (m,)
    q: np.ndarray
    oMc: pin.SE3
    J: np.ndarray
    L: np.ndarray  # (2m, 6) at (xy, depth)
    e: np.ndarray  # (2m,) xy - xy*, normalised
    t: float  # time since reset, s
    index: np.ndarray  # (m,) target-point indices of the usable features, increasing

    @cached_property
    def LJ(self) -> np.ndarray:  # noqa: N802 (the matrix's usual name)
        """``L @ J`` (2m, nv): feature velocities per unit of the velocity command, computed once."""
        return self.L @ self.J


def _array(value: object, shape: tuple[int, ...], what: str, text: str) -> np.ndarray:
    try:
        a = np.array(value, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"{what}: expected numbers of shape {text}, got {type(value).__name__}") from None
    if a.shape != shape:
        raise ValueError(f"{what}: expected shape {text} = {shape}, got {a.shape}")
    return a


class ServoContext:
    """Turns measurements into a ServoState for one problem, and keeps the depth estimate.

    Built by a controller from a problem (robot, camera, goal, limits); usable on a real robot: feed
    it the measured pixels and joint configuration each period.
    """

    def __init__(self, problem: Problem) -> None:
        self.problem = problem
        self.camera: PinholeCamera = problem.controller_camera
        self.robot: Robot = problem.controller_robot
        self.limits: Limits = problem.limits
        self.dt = problem.sim.dt
        self.depth_policy = problem.sim.depth
        self.goal_pixels = problem.goal_pixels
        self.xy_star = self.camera.to_normalised(problem.goal_pixels)
        self.s_star = self.xy_star.ravel()
        self.depth_star = problem.goal_depth.copy()
        self.L_star = interaction_matrix(self.xy_star, self.depth_star)
        self.n = problem.n_points
        self.estimator = DepthEstimator(self.depth_star) if self.depth_policy == "estimated" else None
        self.reset()

    def reset(self) -> None:
        self.steps = 0
        self.last_depth: np.ndarray | None = None  # (n,) depths used at the last step, NaN where unused
        if self.estimator is not None:
            self.estimator.reset()

    def desired_interaction(self, index: np.ndarray | None = None) -> np.ndarray:
        """L* (2m, 6) at the goal, over the target points ``index`` (all when None)."""
        if index is None or index.size == self.n:
            return self.L_star
        return self.L_star.reshape(self.n, 2, 6)[index].reshape(-1, 6)

    def goal_xy(self, index: np.ndarray | None = None) -> np.ndarray:
        """Normalised goal features (m, 2) of the target points ``index`` (all when None)."""
        return self.xy_star if index is None else self.xy_star[index]

    def check_q(self, q: object) -> np.ndarray:
        """``q`` as a float array of the robot's nq values (a list works); ValueError otherwise."""
        nq = self.robot.nq
        qa = _array(q, (nq,), "q", "(nq,)" if not self.robot.is_free else "(7,) (x, y, z, quaternion)")
        if not np.all(np.isfinite(qa)):
            raise ValueError(f"q: expected finite values, got {qa.tolist()}")
        if self.robot.is_free and not np.linalg.norm(qa[3:]) > 1e-9:
            raise ValueError(f"q: expected a non-zero quaternion in q[3:] (x, y, z, w), got {qa[3:].tolist()}")
        return qa

    def observe(self, pixels: np.ndarray, q: np.ndarray, depths: np.ndarray | None = None) -> ServoState:
        """One evaluation: normalised features, depths per the policy, kinematics, interaction matrix.

        ``pixels`` (n, 2), one row per target point (NaN where a feature was not found), ``q`` (nq,),
        ``depths`` (n,) or None. Wrong shapes raise ValueError; too few usable features raise
        InsufficientFeatures (the time still advances, and the depth estimate learns the robot stopped).
        """
        n = self.n
        pixels = _array(pixels, (n, 2), "pixels", "(n, 2)")
        q = self.check_q(q)
        usable = np.isfinite(pixels).all(axis=1)
        xy = self.camera.to_normalised(pixels)
        if self.depth_policy == "current":
            if depths is None:
                raise ValueError("depths: expected the measured depths (n,) under depth policy 'current' "
                                 "(pass depths=...)")
            depth_all = _array(depths, (n,), "depths", "(n,)")
            with np.errstate(invalid="ignore"):
                usable &= np.isfinite(depth_all) & (depth_all > 0)
        elif self.depth_policy == "desired":
            depth_all = self.depth_star  # the goal depths, whatever is measured
        else:
            assert self.estimator is not None
            depth_all = self.estimator.update(np.where(usable[:, None], xy, np.nan), self.dt)
        index = np.flatnonzero(usable)
        t = self.steps * self.dt
        self.steps += 1
        if index.size < MIN_FEATURES:
            self.last_depth = None
            self.commanded(np.zeros(6))  # Controller.step stops the robot for this frame
            raise InsufficientFeatures(int(index.size), MIN_FEATURES,
                                       f"{index.size} of {n} features usable in this frame (found: "
                                       f"{index.tolist()}); at least {MIN_FEATURES} needed")
        oMc, J = self.robot.pose_and_jacobian(q)
        if index.size == n:  # the usual full frame: no gathering copies on the control step's hot path
            xy_m, depth, px_m = xy, np.asarray(depth_all, dtype=float), pixels
            e = xy.ravel() - self.s_star
            self.last_depth = depth.copy()
        else:
            xy_m, depth, px_m = xy[index], np.asarray(depth_all, dtype=float)[index], pixels[index]
            e = (xy_m - self.xy_star[index]).ravel()
            last = np.full(n, np.nan)
            last[index] = depth
            self.last_depth = last
        L = interaction_matrix(xy_m, depth)
        return ServoState(pixels=px_m, xy=xy_m, depth=depth, q=q, oMc=oMc, J=J, L=L, e=e, t=t, index=index)

    def commanded(self, twist: np.ndarray) -> None:
        """The camera twist applied until the next measurement (feeds the depth estimator)."""
        if self.estimator is not None:
            tw = np.asarray(twist, dtype=float)
            self.estimator.commanded(tw if np.all(np.isfinite(tw)) else np.zeros(6))
