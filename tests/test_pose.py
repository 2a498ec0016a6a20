"""PnP by virtual visual servoing (``vservo.pose``): the pose recovered, its Gauss–Newton step, bad input."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from vservo.pose import _gauss_newton_step, estimate_pose

SQUARE = np.array([[-0.25, -0.25, 0.0], [0.25, -0.25, 0.0], [0.25, 0.25, 0.0], [-0.25, 0.25, 0.0]])


def _image(oMc: pin.SE3, points: np.ndarray) -> np.ndarray:
    pc = (points - oMc.translation) @ oMc.rotation
    return pc[:, :2] / pc[:, 2:3]


@pytest.mark.parametrize("warm", [False, True])
def test_the_pose_is_recovered_from_exact_projections(warm: bool) -> None:
    oMc = pin.SE3(pin.rpy.rpyToMatrix(np.pi - 0.2, 0.15, 2.4), np.array([0.1, -0.05, 1.6]))
    rng = np.random.default_rng(0)
    points = np.vstack([SQUARE, rng.uniform(-0.2, 0.2, (3, 3))]) if warm else SQUARE
    guess = oMc * pin.exp6(0.05 * rng.standard_normal(6)) if warm else None
    est = estimate_pose(_image(oMc, points), points, guess)
    assert np.abs(est.rotation - oMc.rotation).max() < 1e-9
    assert np.abs(est.translation - oMc.translation).max() < 1e-9


def test_the_step_is_the_least_squares_one_and_the_minimum_norm_one_when_singular() -> None:
    rng = np.random.default_rng(1)
    L, e = rng.standard_normal((8, 6)), rng.standard_normal(8)
    np.testing.assert_allclose(_gauss_newton_step(L, e), -np.linalg.lstsq(L, e, rcond=None)[0], atol=1e-12)
    L[:, 5] = L[:, 4]  # a degenerate view: two directions move the image alike (QR's triangle is singular)
    step = _gauss_newton_step(L, e)
    np.testing.assert_allclose(step, -np.linalg.lstsq(L, e, rcond=None)[0], atol=1e-10)
    assert abs(step[4] - step[5]) < 1e-10  # the minimum-norm split of the shared direction


def test_bad_input_is_refused_with_the_shapes() -> None:
    with pytest.raises(ValueError, match=r"expected xy \(m, 2\)"):
        estimate_pose(np.zeros((2, 2)), SQUARE[:2])
    with pytest.raises(ValueError, match="finite"):
        estimate_pose(np.full((4, 2), np.nan), SQUARE)
