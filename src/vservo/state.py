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
from .features import (
    DepthEstimator,
    interaction_matrix,
    moments_error,
    point_moments,
    polar_error,
    polar_features,
    polar_interaction,
)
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
    ``e`` (2m,) over them. ``J`` is the camera Jacobian (6, nv) at ``q``. ``task_s``, ``task_s_star``,
    ``task_e`` and ``task_L`` are the same for the problem's task (``[task] features``, :class:`Task`):
    the points' own arrays for ``points``, (rho, theta) per point for ``polar``, the 4 moment features
    for ``moments``; the controllers' laws and costs use these, the image constraints ``L`` and ``e``.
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
    # The task's features ([task] features; the points' own when None): s, s*, e = s - s* (angles wrapped)
    # and their interaction matrix. ``L`` and ``e`` above stay the points' (the image constraints' rows).
    task_s: np.ndarray | None = None
    task_s_star: np.ndarray | None = None
    task_e: np.ndarray | None = None
    task_L: np.ndarray | None = None

    def __post_init__(self) -> None:
        if self.task_L is None:  # a points task: the same arrays, no copies
            self.task_L, self.task_e = self.L, self.e
            self.task_s = self.xy.reshape(-1)
            self.task_s_star = self.task_s - self.e

    @cached_property
    def LJ(self) -> np.ndarray:  # noqa: N802 (the matrix's usual name)
        """``L @ J`` (2m, nv): feature velocities per unit of the velocity command, computed once."""
        return self.L @ self.J

    @cached_property
    def task_LJ(self) -> np.ndarray:  # noqa: N802
        """``task_L @ J``: the task features' velocities per unit of the velocity command (``LJ`` for points)."""
        assert self.task_L is not None
        return self.LJ if self.task_L is self.L else self.task_L @ self.J


class Task:
    """The features a controller servoes on (``[task] features``): per frame s, s*, e and L.

    ``points``: the image coordinates; ``polar``: (rho, theta) of each point; ``moments``:
    (x_n, y_n, a_n, alpha) of the point set (:func:`~vservo.features.point_moments`). On a frame with
    missing features the goal is that of the same subset of points (its centroid, its area, its angles).
    """

    def __init__(self, kind: str, xy_star: np.ndarray, depth_star: np.ndarray) -> None:
        self.kind = kind
        self.xy_star = np.asarray(xy_star, dtype=float)
        self.depth_star = np.asarray(depth_star, dtype=float)
        self.z_star = float(np.mean(self.depth_star))
        self._goal: dict[bytes, tuple[np.ndarray, np.ndarray, float]] = {}

    def goal(self, index: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
        """(s*, L* at the goal, the goal's area moment a*) of the target points ``index``."""
        key = np.asarray(index, dtype=np.intp).tobytes()
        hit = self._goal.get(key)
        if hit is None:
            xy, z = self.xy_star[index], self.depth_star[index]
            area = 0.0
            if self.kind == "polar":
                s, L = polar_features(xy), polar_interaction(xy, z)
            elif self.kind == "moments":
                mv = point_moments(xy, self.z_star)
                area = mv.area
                s, L = mv.s, mv.grad @ interaction_matrix(xy, z)
            else:
                s, L = xy.ravel(), interaction_matrix(xy, z)
            hit = self._goal[key] = (s, L, area)
        return hit

    def evaluate(self, xy: np.ndarray, depth: np.ndarray, index: np.ndarray, L_points: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(s, s*, e, L) of the task on the usable features ``xy`` (m, 2) with depths (m,) of points ``index``."""
        s_star, _, area_star = self.goal(index)
        if self.kind == "polar":
            s = polar_features(xy)
            return s, s_star, polar_error(s, s_star), polar_interaction(xy, depth)
        if self.kind == "moments":
            mv = point_moments(xy, self.z_star, area_star)
            return mv.s, s_star, moments_error(mv.s, s_star), mv.grad @ L_points
        s = xy.ravel()
        return s, s_star, s - s_star, L_points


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
        self.task = Task(problem.task.features, self.xy_star, self.depth_star)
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

    def task_desired_interaction(self, index: np.ndarray | None = None) -> np.ndarray:
        """The task's interaction matrix at the goal over the target points ``index`` (all when None)."""
        return self.task.goal(np.arange(self.n) if index is None else index)[1]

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
        if self.task.kind == "points":
            return ServoState(pixels=px_m, xy=xy_m, depth=depth, q=q, oMc=oMc, J=J, L=L, e=e, t=t, index=index)
        s, s_star, e_task, L_task = self.task.evaluate(xy_m, depth, index, L)
        return ServoState(pixels=px_m, xy=xy_m, depth=depth, q=q, oMc=oMc, J=J, L=L, e=e, t=t, index=index,
                          task_s=s, task_s_star=s_star, task_e=e_task, task_L=L_task)

    def commanded(self, twist: np.ndarray) -> None:
        """The camera twist applied until the next measurement (feeds the depth estimator)."""
        if self.estimator is not None:
            tw = np.asarray(twist, dtype=float)
            self.estimator.commanded(tw if np.all(np.isfinite(tw)) else np.zeros(6))
