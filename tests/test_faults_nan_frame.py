"""One frame of NaN measurements under ``depth = "estimated"`` (issue 26, case 10): the robot brakes
within its limits, the depth estimate keeps track, the next finite frame gives a finite non-zero
command and the run converges as the same run without the bad frame does."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from vservo import load_problem, make_controller, simulate
from vservo.sensing import Measurement
from vservo.simulate import make_sensor

ROOT = Path(__file__).resolve().parents[1]
BAD_FRAME = 20


class NaNFrame:
    """The problem's own sensor, except that frame ``k`` finds nothing."""

    def __init__(self, problem, k: int | None) -> None:
        self.inner, self.k, self.i = make_sensor(problem), k, 0

    def reset(self) -> None:
        self.inner.reset()
        self.i = 0

    def measure(self, oMc, twist) -> Measurement:
        m = self.inner.measure(oMc, twist)
        self.i += 1
        if self.i - 1 == self.k:
            return Measurement(np.full_like(m.pixels, np.nan), m.true_pixels, m.depth, m.time_us)
        return m


def _pair(problem_file: str, name: str):
    problem = load_problem(ROOT / problem_file, {"sim.depth": "estimated"})
    clean = simulate(problem, make_controller(name), sensor=NaNFrame(problem, None))
    hit = simulate(problem, make_controller(name), sensor=NaNFrame(problem, BAD_FRAME))
    return problem, clean, hit


def _check(problem, clean, hit) -> None:
    assert clean.status == "converged"
    assert hit.status == "converged", hit.message
    assert hit.step_info[BAD_FRAME].get("unusable")
    after = hit.qdot[BAD_FRAME + 1]
    assert np.all(np.isfinite(after)) and np.linalg.norm(after) > 1e-3 * np.linalg.norm(clean.qdot[BAD_FRAME + 1])
    assert not hit.step_info[BAD_FRAME + 1].get("failed"), hit.step_info[BAD_FRAME + 1]
    # the braking command on the bad frame kept to the acceleration limits
    acc = np.asarray(problem.actuator_limits.acceleration, dtype=float)
    change = np.abs(hit.qdot[BAD_FRAME] - hit.qdot[BAD_FRAME - 1])
    assert np.all(change <= acc * problem.sim.dt * (1 + 1e-9) + 1e-12)
    assert np.all(np.isfinite(hit.depth_used[BAD_FRAME + 2:]))
    assert abs(hit.steps - clean.steps) <= 0.05 * clean.steps  # it recovers: about as fast as without the frame


@pytest.mark.parametrize("name", ["ibvs", "partitioned", "pbvs", "qp", "mpc"])
def test_free_camera_recovers_after_a_nan_frame(name):
    _check(*_pair("problems/seed/rotz-90.toml", name))


@pytest.mark.parametrize("name", ["qp", "mpc"])
def test_arm_with_acceleration_limits_recovers_after_a_nan_frame(name):
    # the panda brakes within its acceleration limits: the MPC's next QP starts from what the robot does
    # (panda-rotz with the finger camera: with the D435 mount and estimated depth qp times out at 15 px even
    # without the NaN frame, measured)
    _check(*_pair("tests/data/panda-rotz-finger-camera.toml", name))


def test_braking_command_from_rest_is_zero_and_brakes_within_limits():
    problem = load_problem(ROOT / "problems/arms/panda-rotz.toml")
    c = make_controller("qp")
    c.reset(problem)
    assert np.all(c.braking_command() == 0.0)
    c.last_command = np.full(problem.robot.nv, 1.0)
    u = c.braking_command()
    acc = np.asarray(problem.actuator_limits.acceleration) * problem.sim.dt
    assert np.all(np.abs(u - c.last_command) <= acc * (1 + 1e-9))
    assert np.all(np.abs(u) < 1.0) and np.all(u >= 0.0)
    np.testing.assert_allclose(u / np.linalg.norm(u), c.last_command / np.linalg.norm(c.last_command), atol=1e-9)
