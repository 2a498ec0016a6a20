"""The checks a problem file must pass that no single key's type states: targets in front of the cameras, a
goal reachable from the start's side of a planar target, joint values within the model, and the cross-key
ranges (docs/problem-files.md). Each raises ProblemError naming the file and the key."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np
import pinocchio as pin

from .camera import PinholeCamera
from .errors import ProblemError
from .features import point_moments
from .schema import ProblemFile

if TYPE_CHECKING:
    from .robots import Robot

# No run can hang or exhaust memory: control steps (t_max / dt), plant integrations (steps x substeps)
# and the trajectory's estimated size are capped at load time.
MAX_STEPS = 1_000_000
MAX_INTEGRATIONS = 10_000_000
MAX_TRAJECTORY_BYTES = 2 * 1024**3
# Per-step Python overhead of the recording (arrays' headers, the step-info dict); with the payload the
# estimate gives 2.6 kB per step for 4 points on the free camera, where tracemalloc measured a peak of
# 2.3 kB per step (visp/trans-x-pure, 1000 steps).
STEP_OVERHEAD_BYTES = 1500
#: smallest anisotropy sqrt((mu20 - mu02)^2 + 4 mu11^2) / (mu20 + mu02) of the goal image for a 'moments'
#: task: below it the orientation alpha (from the second moments) turns by degrees per pixel of noise
MIN_ANISOTROPY = 0.05


def in_front(camera: PinholeCamera, oMc: pin.SE3, points: np.ndarray, file: str, key: str) -> np.ndarray:
    """The points' depths (n,) in the camera at ``oMc``; ProblemError naming ``key`` if any is not in front."""
    z = camera.transform(oMc, points)[:, 2]
    bad = np.flatnonzero(z <= 1e-6)
    if bad.size:
        raise ProblemError(file, key, f"target point(s) {bad.tolist()} at or behind this camera "
                                      f"(depths {np.round(z[bad], 4).tolist()} m); expected depths > 0")
    return z


def check_same_side(points: np.ndarray, start: pin.SE3, goal: pin.SE3, file: str, key: str) -> None:
    """A planar target is seen from one side of its plane at the start; a goal that sees it from the other
    side has its image mirrored (the points in the opposite cyclic order). A camera reaches that view only
    by crossing the plane, where the target is seen edge-on and then from behind (not visible): refused."""
    centre = points.mean(axis=0)
    _, sv, vt = np.linalg.svd(points - centre)
    if len(points) < 3 or sv[2] > 1e-6 * max(sv[0], 1e-12):
        return  # not planar: the image of a 3D point set has no such mirror
    normal = vt[2]
    side_start = float(normal @ (start.translation - centre))
    side_goal = float(normal @ (goal.translation - centre))
    edge = 1e-9 * max(1.0, float(sv[0]))
    if abs(side_start) > edge and abs(side_goal) > edge and (side_start > 0) != (side_goal > 0):
        raise ProblemError(file, key, "unreachable goal: its image is the mirror image of the target as the start "
                                      "sees it (the points in the opposite cyclic order, as seen only from behind "
                                      "the target's plane); no rigid motion reaches it with the target in view. "
                                      "Expected the goal image with the points in the start's cyclic order")


def check_q(robot: Robot, q: list, file: str, key: str) -> np.ndarray:
    """``q`` as an array of the model's nq values within its position limits, else ProblemError naming ``key``."""
    if len(q) != robot.nq:
        raise ProblemError(file, key, f"expected {robot.nq} values (the model's nq), got {len(q)}")
    qa = np.asarray(q, dtype=float)
    lo, hi = robot.position_lower, robot.position_upper
    out = np.flatnonzero((qa < lo - 1e-12) | (qa > hi + 1e-12))
    if out.size:
        names = robot.joint_names()
        j = int(out[0])
        raise ProblemError(file, key, f"joint {j} ({names[j] if j < len(names) else j}) = {qa[j]:.4f} is outside "
                                      f"the model's limits [{lo[j]:.4f}, {hi[j]:.4f}]")
    return qa


def check_feasible(f: ProblemFile, camera: PinholeCamera, robot: Robot, n_points: int, file: str) -> None:
    """Cross-key ranges: what each key may hold given the others (docs/problem-files.md, issue 11.2-11.3)."""
    lim, sim = f.limits, f.sim
    half = min(camera.width, camera.height) / 2
    if lim.image_margin_px >= half:
        raise ProblemError(file, "limits.image_margin_px", f"expected a margin below half the image ({half:g} px "
                                                           f"on {camera.width}x{camera.height}), got "
                                                           f"{lim.image_margin_px!r}")
    if not robot.is_free:
        for key in ("v_max", "w_max"):
            if math.isfinite(getattr(lim, key)):
                raise ProblemError(file, f"limits.{key}", "only for the free camera; an arm's speed limits are "
                                                          "robot.velocity_max (per joint; default: the URDF)")
        iq, _ = robot.bounded_joints
        if iq.size:
            halves = (robot.position_upper[iq] - robot.position_lower[iq]) / 2
            j = int(np.argmin(halves))
            if lim.joint_margin_rad >= halves[j]:
                name = robot.joint_names()[j] if j < len(robot.joint_names()) else str(j)
                raise ProblemError(file, "limits.joint_margin_rad",
                                   f"expected a margin below every joint's half-range (smallest: {name}, "
                                   f"{halves[j]:.4f} rad), got {lim.joint_margin_rad!r}")
    for i, (key, size) in enumerate((("cx", camera.width), ("cy", camera.height))):
        if abs(sim.principal_error_px[i]) > size:
            raise ProblemError(file, "sim.principal_error_px", f"expected |error| <= the image size ({size} px "
                                                               f"for {key}), got {sim.principal_error_px[i]!r}")
    if sim.dt > sim.t_max:
        raise ProblemError(file, "sim.dt", f"expected dt <= t_max ({sim.t_max}), got {sim.dt}")
    steps = math.ceil(sim.t_max / sim.dt - 1e-9)
    if steps > MAX_STEPS:
        raise ProblemError(file, "sim.t_max", f"expected t_max / dt <= {MAX_STEPS} control steps, got {steps:.3g} "
                                              f"(sim.t_max = {sim.t_max:g} s, sim.dt = {sim.dt:g} s)")
    if steps * f.plant.substeps > MAX_INTEGRATIONS:
        raise ProblemError(file, "plant.substeps", f"expected t_max / dt * substeps <= {MAX_INTEGRATIONS}, got "
                                                   f"{steps * f.plant.substeps:.3g}")
    # per step the trajectory keeps, in float64, pixels (true and measured), depths (true and used), q,
    # the command, the pose (4x4), the twist, times, and a step-info record; while the run lasts these
    # are lists of small arrays (twice the payload, plus per-object overhead)
    per_step = 2 * 8 * (6 * n_points + robot.nq + 2 * robot.nv + 24) + STEP_OVERHEAD_BYTES
    if steps * per_step > MAX_TRAJECTORY_BYTES:
        raise ProblemError(file, "sim.t_max", f"the trajectory would need about {steps * per_step / 1e9:.1f} GB "
                                              f"({steps} steps x {n_points} points); expected at most "
                                              f"{MAX_TRAJECTORY_BYTES / 1e9:.1f} GB (reduce sim.t_max or "
                                              f"increase sim.dt)")


def check_task(f: ProblemFile, xy_goal: np.ndarray, file: str) -> None:
    """The task's features must be defined at the goal; the view-angle bound must leave the target visible."""
    bound = f.limits.view_angle_max_deg
    if math.isfinite(bound) and bound >= 90.0:
        raise ProblemError(file, "limits.view_angle_max_deg", f"expected an angle below 90 deg (a planar target "
                                                              f"seen at 90 deg or more is not visible) or inf, "
                                                              f"got {bound:g}")
    kind = f.task.features
    if kind == "polar":
        rho = np.hypot(xy_goal[:, 0], xy_goal[:, 1])
        i = int(np.argmin(rho))
        if rho[i] * max(f.camera.fx, f.camera.fy) < 1.0:
            raise ProblemError(file, "task.features", f"'polar': target point {i} lies within 1 px of the principal "
                                                      f"point at the goal, where its angle theta is undefined; "
                                                      f"expected 'points' or 'moments' for this goal")
    elif kind == "moments":
        mv = point_moments(xy_goal, 1.0)
        if mv.anisotropy < MIN_ANISOTROPY:
            raise ProblemError(file, "task.features", f"'moments': the target's centred second moments are "
                                                      f"isotropic at the goal (anisotropy {mv.anisotropy:.2g} < "
                                                      f"{MIN_ANISOTROPY:g}, e.g. a square), so its orientation "
                                                      f"alpha is undefined; expected 'points' or 'polar' for "
                                                      f"this target")
