"""ServoState: one evaluation per control step, shared by every controller's computation."""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
import pinocchio as pin

from .camera import PinholeCamera
from .features import DepthEstimator, interaction_matrix
from .problem import Limits, Problem
from .robots import Robot


@dataclass
class ServoState:
    """What a controller knows at one step (all in the controller's own, possibly miscalibrated, model).

    ``xy`` are normalised coordinates of the measured pixels, ``depth`` the depths used in ``L``
    (per the problem's depth policy), ``J`` the camera Jacobian (6, nv) at ``q``.
    """

    pixels: np.ndarray  # (n, 2)
    xy: np.ndarray  # (n, 2)
    depth: np.ndarray  # (n,)
    q: np.ndarray
    oMc: pin.SE3
    J: np.ndarray
    L: np.ndarray  # (2n, 6) at (xy, depth)
    e: np.ndarray  # (2n,) xy - xy*, normalised
    t: float  # time since reset, s

    @cached_property
    def LJ(self) -> np.ndarray:  # noqa: N802 (the matrix's usual name)
        """``L @ J`` (2n, nv): feature velocities per unit of the velocity command, computed once."""
        return self.L @ self.J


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
        self.last_depth: np.ndarray | None = None
        if self.estimator is not None:
            self.estimator.reset()

    def observe(self, pixels: np.ndarray, q: np.ndarray, depths: np.ndarray | None = None) -> ServoState:
        """One evaluation: normalised features, depths per the policy, kinematics, interaction matrix."""
        pixels = np.asarray(pixels, dtype=float)
        xy = self.camera.to_normalised(pixels)
        if self.depth_policy == "current":
            if depths is None:
                raise ValueError("depth policy 'current' needs the measured depths (pass depths=...)")
            depth = np.asarray(depths, dtype=float)
        elif self.depth_policy == "desired":
            depth = self.depth_star  # the goal depths, whatever is measured
        else:
            assert self.estimator is not None
            depth = self.estimator.update(xy, self.dt)
        oMc, J = self.robot.pose_and_jacobian(q)
        L = interaction_matrix(xy, depth)
        self.last_depth = depth
        state = ServoState(pixels=pixels, xy=xy, depth=depth, q=np.asarray(q, dtype=float), oMc=oMc, J=J,
                           L=L, e=xy.ravel() - self.s_star, t=self.steps * self.dt)
        self.steps += 1
        return state

    def commanded(self, twist: np.ndarray) -> None:
        """The camera twist applied until the next measurement (feeds the depth estimator)."""
        if self.estimator is not None:
            self.estimator.commanded(twist)
