"""Camera pose from image points and a known target model (PnP), by virtual visual servoing."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
from scipy.linalg import lapack

from .features import interaction_matrix, solve_least_squares

_dgels = lapack.dgels


def se3_from_xyz_rpy(xyz, rpy) -> pin.SE3:
    """Pose from a translation and roll-pitch-yaw angles (rad)."""
    return pin.SE3(pin.rpy.rpyToMatrix(*[float(a) for a in rpy]), np.asarray(xyz, dtype=float))


def _normalise_rows(A: np.ndarray) -> np.ndarray:
    return A / np.linalg.norm(A, axis=-1, keepdims=True)


def _initial_pose(xy: np.ndarray, points_o: np.ndarray) -> pin.SE3:
    """Linear initial guess: plane homography for coplanar targets, DLT otherwise."""
    centroid = points_o.mean(axis=0)
    _, s, Vt = np.linalg.svd(points_o - centroid)
    coplanar = s[-1] < 1e-6 * max(s[0], 1e-12)
    if coplanar or len(points_o) < 6:
        # plane frame oMp: origin at the centroid, z along the plane normal
        Rp = Vt.T.copy()
        if np.linalg.det(Rp) < 0:
            Rp[:, 2] *= -1
        ab = (points_o - centroid) @ Rp[:, :2]
        rows: list = []
        for (a, b), (x, y) in zip(ab, xy, strict=True):
            rows.append([a, b, 1, 0, 0, 0, -x * a, -x * b, -x])
            rows.append([0, 0, 0, a, b, 1, -y * a, -y * b, -y])
        H = np.linalg.svd(np.asarray(rows))[2][-1].reshape(3, 3)
        H /= np.linalg.norm(H[:, 0])
        if H[2, 2] < 0:  # the target lies in front of the camera
            H = -H
        r1, r2, t = H[:, 0], H[:, 1], H[:, 2]
        R = np.column_stack([r1, r2, np.cross(r1, r2)])
        U, _, Vt2 = np.linalg.svd(R)
        R = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt2)]) @ Vt2
        cMp = pin.SE3(R, t * 2.0 / (np.linalg.norm(H[:, 0]) + np.linalg.norm(H[:, 1])))
        oMp = pin.SE3(Rp, centroid)
        return oMp * cMp.inverse()
    rows_dlt: list = []
    for P, (x, y) in zip(points_o, xy, strict=True):
        X = np.append(P, 1.0)
        rows_dlt.append(np.concatenate([X, np.zeros(4), -x * X]))
        rows_dlt.append(np.concatenate([np.zeros(4), X, -y * X]))
    Pm = np.linalg.svd(np.asarray(rows_dlt))[2][-1].reshape(3, 4)
    scale = np.cbrt(np.linalg.det(Pm[:, :3]))
    Pm /= scale
    U, _, Vt2 = np.linalg.svd(Pm[:, :3])
    R = U @ Vt2
    t = Pm[:, 3]
    return pin.SE3(R, t).inverse()


def estimate_pose(xy: np.ndarray, points_o: np.ndarray, guess: pin.SE3 | None = None,
                  iterations: int = 20, tol: float = 1e-12) -> pin.SE3:
    """oMc minimising the reprojection error of ``points_o`` onto the normalised points ``xy``.

    Gauss-Newton on SE(3): the Jacobian of the projections with respect to a camera twist is the
    interaction matrix, so each iteration is one IBVS step on a virtual camera.
    """
    points_o = np.asarray(points_o, dtype=float)
    xy = np.asarray(xy, dtype=float)
    if xy.ndim != 2 or xy.shape[1] != 2 or points_o.shape != (len(xy), 3) or len(xy) < 3:
        raise ValueError(f"estimate_pose: expected xy (m, 2) and points (m, 3) with m >= 3, got {xy.shape} "
                         f"and {points_o.shape}")
    if not (np.all(np.isfinite(xy)) and np.all(np.isfinite(points_o))):
        raise ValueError("estimate_pose: expected finite image points and target points (drop the missing ones)")
    oMc = _initial_pose(xy, points_o) if guess is None else guess.copy()
    R, t = oMc.rotation.copy(), oMc.translation.copy()
    target = xy.ravel()
    for _ in range(iterations):
        pc = (points_o - t) @ R
        z = pc[:, 2]
        if z.min() <= 1e-9:
            if guess is not None:
                return estimate_pose(xy, points_o, None, iterations, tol)
            break
        proj = pc[:, :2] / z[:, None]
        e = proj.ravel() - target
        try:
            step = _gauss_newton_step(interaction_matrix(proj, z), e)
        except np.linalg.LinAlgError:  # a degenerate view: keep the last pose
            break
        if not np.all(np.isfinite(step)):
            break
        M = pin.exp6(step)
        t = t + R @ M.translation
        R = R @ M.rotation
        if float(step @ step) < tol:
            break
    return pin.SE3(R, t)


def _gauss_newton_step(L: np.ndarray, e: np.ndarray) -> np.ndarray:
    """−L⁺e by Householder QR (LAPACK dgels: 2 µs on 8 x 6 here, against 9 µs for ``np.linalg.lstsq``'s SVD), the
    SVD's minimum-norm solution (``features.solve_least_squares``) where QR's triangle is near singular (a
    degenerate view)."""
    if L.shape[0] >= L.shape[1]:
        qr, x, info = _dgels(L, e)
        d = np.abs(np.diag(qr[:L.shape[1]]))
        if info == 0 and d.min() > 1e-10 * d.max():
            return -x[:L.shape[1]]
    return -solve_least_squares(L, e)
