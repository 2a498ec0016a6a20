"""The MPC's reference along the camera's straight path to the goal (``reference = "pose"``).

The image reference ``s* + e·h(t)`` is a straight line in feature space, and the points' error has stationary
points on the way: the π turn's saddle, the local minima of large 3-D rotations (``controllers.rotation_rows``).
A look-ahead that tracks that line stops where it does. Here the reference is instead the image of the camera
moving to the goal as ``pbvs`` would: its centre on the straight line, its orientation on the geodesic, a
fraction ``p = 1 − h(t_k)`` of the way at stage k, with the pose of now and the goal's estimated from the image
(PnP on the target model, ``rotation_rows.PoseEstimate``)::

    c0Mc(p) = (p·t*, exp(p·log R*))      with c0Mc* = (t*, R*) the goal in the camera frame now
    r_k     = π(c0Mc(p_k)⁻¹ X_c0) + (1 − p_k)(s_now − π(X_c0)) + p_k (s* − π(c0Mc*⁻¹ X_c0))

``X_c0`` the target points in the camera frame now; the last two terms make the reference start at the image
the model sees now and end at the goal image exactly whatever the estimate's error. The points' centroid is then
put on the straight image line from now to the goal (both ends are in view: a large tilt's straight camera path
lost the target, 298 px left on one of ``benchmarks/large_rotations.py``'s cases), and a stage whose points
leave the image inside the margin (and ``CLEARANCE_PX`` more) is shrunk about the principal point until they
fit, the image of backing off along the optical axis: a turn in place that the margin blocks otherwise crept
along it without using the retreat budget (the border axis of the standard report at -28 px: 70 px left at
10 s; shrunk, converged). A turn in place is then a turn in the reference, and the constraints (visibility,
retreat, joints) bend the path where they must.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from ...state import ServoContext, ServoState
from ..rotation_rows import PoseEstimate

__all__ = ["PosePath"]

#: nearest depth (m) a reference point is projected at (a path that would pass a point behind the camera)
MIN_DEPTH = 1e-3
#: how far (px) inside the image margin the back-off keeps the reference's points: a plan that rides the margin
#: leaves no room for the robot's tracking lag (on the MuJoCo twin, constrained/xarm7-border-turn reached -0.1 px
#: and ended feature_lost; with 10 px it converged 12.1 px inside, and so did the panda's and the UR5's)
CLEARANCE_PX = 10.0


def _project(P: np.ndarray) -> np.ndarray:
    z = np.maximum(P[..., 2], MIN_DEPTH)
    return P[..., :2] / z[..., None]


def _turns(w: np.ndarray, fractions: np.ndarray) -> np.ndarray:
    """``exp3(f·w)`` (K, 3, 3) for each fraction f (K,): Rodrigues' formula about w's one axis."""
    theta = float(np.linalg.norm(w))
    R = np.broadcast_to(np.eye(3), (fractions.size, 3, 3)).copy()
    if theta < 1e-12:
        return R
    a = w / theta
    K = np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])
    angle = fractions * theta
    return R + np.sin(angle)[:, None, None] * K + (1.0 - np.cos(angle))[:, None, None] * (K @ K)


class PosePath:
    """The reference points along the estimated straight camera path (module docstring)."""

    def __init__(self, ctx: ServoContext, target_points: np.ndarray, margin_px: float = 0.0) -> None:
        self.pose = PoseEstimate(ctx, target_points)
        self.xy_star = np.asarray(ctx.xy_star, dtype=float).reshape(-1)
        cam = ctx.camera
        keep = min(margin_px + CLEARANCE_PX, 0.45 * min(cam.width, cam.height))
        corners = cam.to_normalised(np.array([[keep, keep], [cam.width - keep, cam.height - keep]], dtype=float))
        #: the image inside the margin and the clearance, normalised: (lo, hi) of x and y
        self.inside = (corners[0], corners[1])
        self._goal: pin.SE3 | None = None  # c0Mc* of this step
        self._turn = np.zeros(3)  # log3 of its rotation
        self._points: np.ndarray | None = None  # X_c0 (n, 3)
        self._ends = (np.zeros(0), np.zeros(0))  # π(X_c0) and π(c0Mc*⁻¹ X_c0), flat (2n,)

    def update(self, state: ServoState) -> bool:
        """Estimate this frame's pose; False when it fixes none (the caller falls back to the image reference)."""
        oMc = self.pose.current(state)
        if oMc is None:
            self._goal = self._points = None
            return False
        self._goal = oMc.actInv(self.pose.oMc_star)
        self._turn = pin.log3(self._goal.rotation)
        X = self._points = (self.pose.target_points - oMc.translation) @ oMc.rotation
        self._ends = (_project(X).reshape(-1), _project((X - self._goal.translation) @ self._goal.rotation).reshape(-1))
        return True

    def twist(self) -> np.ndarray:
        """The camera twist (6,) per unit of progress at the path's start (the command direction d of
        ``MPC.task_progress``)."""
        assert self._goal is not None
        return np.concatenate([self._goal.translation, self._turn])

    def reference(self, xy_now: np.ndarray, progress: np.ndarray) -> np.ndarray:
        """The points (N, 2n) at the path's progress ``progress`` (N,) in [0, 1] stage by stage, from the points the
        model sees now ``xy_now`` (2n,) to the goal image."""
        assert self._goal is not None and self._points is not None
        X = self._points
        w = self._turn
        t = self._goal.translation
        N = progress.size
        out = _project(np.einsum("kni,kij->knj", X[None] - progress[:, None, None] * t, _turns(w, progress)))
        start, end = self._ends
        p = progress[:, None]
        ref = out.reshape(N, -1) + (1.0 - p) * (xy_now - start)[None, :] + p * (self.xy_star - end)[None, :]
        # the centroid on the straight image line from now to the goal (module docstring)
        n = X.shape[0]
        pts = ref.reshape(N, n, 2)
        c_now = xy_now.reshape(n, 2).mean(axis=0)
        c_star = self.xy_star.reshape(n, 2).mean(axis=0)
        centre = (1.0 - p) * c_now[None, :] + p * c_star[None, :]
        pts += (centre - pts.mean(axis=1))[:, None, :]
        # a stage beyond the margin shrunk about the principal point: the image of backing off (module docstring)
        # (the bounds widened to the images now and at the goal, which the reference must keep as they are)
        ends = np.vstack([xy_now.reshape(n, 2), self.xy_star.reshape(n, 2)])
        lo, hi = np.minimum(self.inside[0], ends.min(axis=0)), np.maximum(self.inside[1], ends.max(axis=0))
        with np.errstate(divide="ignore", invalid="ignore"):
            room = np.where(pts > hi, hi / pts, np.where(pts < lo, lo / pts, 1.0))
        shrink = room.reshape(N, -1).min(axis=1)
        if np.any(shrink < 1.0):
            pts *= shrink[:, None, None]
        return pts.reshape(N, -1)
