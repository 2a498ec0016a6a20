"""Helpers for the twin's tests: an ArUco target texture and detector built with cv2 alone.

They stand in for the perception stream's ``patterns.target_texture`` and ``Detector`` where a test
must not depend on them; the tests in this file check the helpers themselves.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

from vservo.problem import Problem, load_problem
from vservo.twin.gl import choose_backend

ROOT = Path(__file__).resolve().parents[1]
MARKER_PX = 240  # marker side in texture pixels
BORDER_PX = 48  # white border around it

pytest.importorskip("mujoco", reason="mujoco is not installed (pip install 'vservo[twin]')")
choose_backend()  # before mujoco is first imported (it picks the GL backend then), as the twin does
mujoco = pytest.importorskip("mujoco")
cv2 = pytest.importorskip("cv2")


def aruco_texture(problem: Problem, px_per_m: float = 0.0) -> tuple[np.ndarray, pin.SE3, tuple[float, float]]:
    """Marker 0 of DICT_APRILTAG_36h11 whose outer corners are the 4 target points (TL, TR, BR, BL)."""
    pts = problem.target_points
    dictionary = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11)
    img = cv2.aruco.generateImageMarker(dictionary, 0, MARKER_PX)
    img = cv2.copyMakeBorder(img, BORDER_PX, BORDER_PX, BORDER_PX, BORDER_PX, cv2.BORDER_CONSTANT, value=255)
    x = pts[1] - pts[0]
    side = float(np.linalg.norm(x))
    x /= side
    y = pts[3] - pts[0]
    y -= x * (x @ y)
    y /= np.linalg.norm(y)
    oMp = pin.SE3(np.column_stack([x, y, np.cross(x, y)]), pts.mean(axis=0))
    size = side * (MARKER_PX + 2 * BORDER_PX) / MARKER_PX
    return img, oMp, (size, size)


class ArucoDetector:
    """Finds marker 0's corners; NaN rows when it is not found (with a partial view, all four)."""

    def __init__(self) -> None:
        dictionary = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11)
        params = cv2.aruco.DetectorParameters()
        params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
        self._detector = cv2.aruco.ArucoDetector(dictionary, params)

    def reset(self) -> None:
        """Nothing to forget: every frame is detected on its own."""

    def detect(self, image: np.ndarray, predicted: np.ndarray | None = None) -> np.ndarray:
        corners, ids, _ = self._detector.detectMarkers(image)
        out = np.full((4, 2), np.nan)
        if ids is not None:
            for c, i in zip(corners, ids.ravel(), strict=True):
                if i == 0:
                    out = c.reshape(4, 2).astype(float)
        return out


def small_problem(name: str = "panda-look-down", **overrides) -> Problem:
    """A twin problem file at 320x240 (problems/twin/)."""
    problem = load_problem(ROOT / "problems" / "twin" / f"{name}.toml")
    return problem.with_overrides(overrides) if overrides else problem


def test_aruco_texture_frame_is_orthonormal_and_centred() -> None:
    problem = small_problem()
    img, oMp, (w, h) = aruco_texture(problem)
    assert img.dtype == np.uint8 and img.shape == (MARKER_PX + 2 * BORDER_PX,) * 2
    R = oMp.rotation
    assert np.allclose(R.T @ R, np.eye(3), atol=1e-12)
    assert np.allclose(oMp.translation, problem.target_points.mean(axis=0))
    # the target points are the marker's corners, inside the plane of size w x h
    local = (problem.target_points - oMp.translation) @ R
    assert np.allclose(local[:, 2], 0.0, atol=1e-9)
    assert np.all(np.abs(local[:, :2]) < w / 2)


def test_aruco_detector_reads_a_flat_marker() -> None:
    img = cv2.aruco.generateImageMarker(cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11), 0, 100)
    img = cv2.copyMakeBorder(img, 20, 20, 20, 20, cv2.BORDER_CONSTANT, value=255)
    found = ArucoDetector().detect(img)
    assert np.allclose(found, [[19.5, 19.5], [119.5, 19.5], [119.5, 119.5], [19.5, 119.5]], atol=1.0)
