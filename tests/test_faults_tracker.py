"""Tracker jumps (issue 26, case 11): the corners tracker checks its result against the motion model
(the four corners move as one plane) and falls back to a full detection when a corner is lost or off."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from test_perception_render import make_problem
from vservo.perception import RenderedSensor
from vservo.perception.corners import JUMP_RESIDUAL_PX, motion_residual_px


def _jumps(trials: int, jump: tuple[float, float], seed: int) -> tuple[np.ndarray, int]:
    """Largest corner error (px) on the frame of a sudden jump of the target after 8 frames of slow
    motion, per trial; and how many frames fell back to a full detection."""
    problem = make_problem(perception={"detector": "corners", "image_noise": 2.0, "blur_px": 0.7})
    rng = np.random.default_rng(seed)
    errors, fallbacks = [], 0

    def pose(p: np.ndarray) -> pin.SE3:  # (u px, v px, rotation about the optical axis)
        return problem.start_pose * pin.SE3(pin.rpy.rpyToMatrix(0.0, 0.0, p[2]), np.r_[p[:2] / 800.0, 0.0])

    for _ in range(trials):
        sensor = RenderedSensor(problem)
        p, v = np.zeros(3), np.r_[rng.normal(0.0, 1.5, 2), rng.normal(0.0, 0.01)]
        for _ in range(8):
            p = p + v
            m = sensor.measure(pose(p))
            assert np.isfinite(m.pixels).all()
        angle, size = rng.uniform(0.0, 2 * np.pi), rng.uniform(*jump)
        p = p + np.r_[size * np.cos(angle), size * np.sin(angle), rng.normal(0.0, 0.03)]
        m = sensor.measure(pose(p))
        e = np.linalg.norm(m.pixels - m.true_pixels, axis=1)
        errors.append(float(np.max(e)) if np.isfinite(e).all() else np.inf)
        fallbacks += sensor.detector.full_detections
    return np.array(errors), fallbacks


def test_jumps_of_8_to_12_px_give_exact_corners():
    errors, _ = _jumps(60, (8.0, 12.0), seed=0)
    assert np.all(errors < 0.3), np.sort(errors)[-5:]


def test_a_jump_past_the_tracker_falls_back_to_a_full_detection():
    # 45-70 px in a frame: beyond what Lucas-Kanade's pyramid follows; the marker is found again at once
    errors, fallbacks = _jumps(20, (45.0, 70.0), seed=1)
    assert np.all(errors < 0.3), np.sort(errors)[-5:]
    assert fallbacks >= 10


def test_motion_model_residual():
    rng = np.random.default_rng(2)
    before = np.array([[200.0, 150.0], [380.0, 160.0], [370.0, 330.0], [210.0, 320.0]])
    A = np.array([[0.98, -0.1], [0.1, 0.98]])
    after = before @ A.T + [12.0, -9.0]
    assert motion_residual_px(before, after) < 1e-9
    for _ in range(20):  # one corner 1.7-2.8 px off: well past the threshold
        off = after.copy()
        k, ang = rng.integers(4), rng.uniform(0, 2 * np.pi)
        off[k] += rng.uniform(1.7, 2.8) * np.array([np.cos(ang), np.sin(ang)])
        assert motion_residual_px(before, off) > JUMP_RESIDUAL_PX
    off = after.copy()
    off[0] = np.nan
    assert motion_residual_px(before, off) == np.inf


@pytest.mark.parametrize("k", [0, 40])
def test_smooth_tracking_never_falls_back(k):
    problem = make_problem(perception={"detector": "corners", "image_noise": 2.0, "blur_px": 0.7})
    sensor = RenderedSensor(problem)
    twist = np.r_[0.05, -0.03, 0.02, 0.1, 0.05, 1.5]
    for i in range(k, k + 30):
        sensor.measure(problem.start_pose * pin.exp6(pin.Motion(twist * 0.01 * i)), twist)
    assert sensor.detector.full_detections == (0 if k == 0 else 1)  # k = 40 starts away from the start view
