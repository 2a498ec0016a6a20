"""The plant (docs/plant.md): actuator modes, the kinematic body, the ideal sensor, latency, the loop's stops."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import ClassVar

import numpy as np
import pytest

from vservo import load_problem, make_controller, simulate
from vservo.controllers.base import Controller, Param, StepInfo
from vservo.errors import InsufficientFeatures
from vservo.plant import Actuator, KinematicBody, rate_scale, velocity_scale
from vservo.problem import ActuatorLimits
from vservo.sensing import IdealSensor
from vservo.simulate import make_body

ROOT = Path(__file__).resolve().parents[1]
ROTZ = ROOT / "problems/seed/rotz-90.toml"
PANDA = ROOT / "problems/arms/panda-rotz.toml"
DT = 0.01


def limits(v, a=np.inf, j=np.inf, n=3) -> ActuatorLimits:
    full = [np.broadcast_to(np.asarray(x, dtype=float), (n,)).copy() for x in (v, a, j)]
    return ActuatorLimits(*full)


# -- actuator -----------------------------------------------------------------------------------------
def test_ideal_passes_any_command() -> None:
    act = Actuator("ideal", limits(1.0, 1.0, 1.0), DT)
    u = np.array([100.0, -50.0, 3.0])
    np.testing.assert_array_equal(act.apply(u), u)
    assert not act.saturated and act.fault is None


def test_clip_scales_the_whole_command_to_the_velocity_limits() -> None:
    act = Actuator("clip", limits([1.0, 2.0, 4.0]), DT)
    out = act.apply(np.array([4.0, 2.0, -1.0]))  # component 0 is 4x its limit, the worst
    np.testing.assert_allclose(out, [1.0, 0.5, -0.25])
    assert act.saturated
    np.testing.assert_allclose(act.apply(np.array([0.5, 1.0, 2.0])), [0.5, 1.0, 2.0])
    assert not act.saturated


def test_clip_rate_limits_each_component_to_its_acceleration() -> None:
    act = Actuator("clip", limits(10.0, [10.0, 100.0, 1000.0]), DT)
    out = act.apply(np.array([1.0, 1.0, 1.0]))  # from rest: at most a dt = 0.1, 1, 10
    np.testing.assert_allclose(out, [0.1, 1.0, 1.0])
    out = act.apply(np.array([1.0, 1.0, 1.0]))
    np.testing.assert_allclose(out, [0.2, 1.0, 1.0])
    # Ramps to the command within the limit, never past it.
    for _ in range(20):
        out = act.apply(np.array([1.0, 1.0, 1.0]))
    np.testing.assert_allclose(out, [1.0, 1.0, 1.0])


def test_clip_limits_the_jerk() -> None:
    act = Actuator("clip", limits(10.0, 100.0, 1000.0, n=1), DT)
    rates = []
    prev = 0.0
    for _ in range(6):
        out = float(act.apply(np.array([5.0]))[0])
        rates.append((out - prev) / DT)
        prev = out
    # the acceleration grows by j dt = 10 per period until it meets a_max = 100 (not reached in 6 periods)
    np.testing.assert_allclose(rates, [10.0, 20.0, 30.0, 40.0, 50.0, 60.0])


def test_fault_names_the_component_and_the_limit() -> None:
    act = Actuator("fault", limits([1.0, 1.0, 1.0], 50.0), DT, labels=["j1", "j2", "j3"])
    out = act.apply(np.array([0.1, 1.5, 0.0]))
    assert act.fault is not None and act.fault.component == "j2" and act.fault.limit == "velocity"
    assert "j2" in act.fault.message and "velocity" in act.fault.message and "1.5" in act.fault.message
    np.testing.assert_array_equal(out, 0.0)
    act.reset()
    act.apply(np.array([0.6, 0.0, 0.0]))  # 60 rad/s^2 from rest
    assert act.fault is not None and act.fault.limit == "acceleration" and act.fault.component == "j1"
    act.reset()
    act.apply(np.array([0.5, 0.0, 0.0]))  # exactly at the acceleration limit: no fault
    assert act.fault is None


def test_scales_keep_the_direction() -> None:
    assert velocity_scale(np.array([3.0, -1.0]), np.array([1.0, 1.0])) == pytest.approx(1 / 3)
    assert velocity_scale(np.array([0.5, 0.0]), np.array([1.0, np.inf])) == 1.0
    assert rate_scale(np.array([1.0, 1.0]), np.array([0.0, 0.5]), np.array([0.5, 0.5])) == pytest.approx(0.5)


# -- body ---------------------------------------------------------------------------------------------
def test_kinematic_body_without_lag_is_the_robots_integration() -> None:
    p = load_problem(PANDA)
    body = KinematicBody(p.robot)
    body.reset(p.q0)
    u = np.linspace(-0.3, 0.3, p.robot.nv)
    body.advance(u, DT)
    np.testing.assert_array_equal(body.q, p.robot.integrate(p.q0, u, DT))
    np.testing.assert_array_equal(body.velocity, u)


def test_tracking_lag_is_first_order() -> None:
    p = load_problem(PANDA)
    tau, n = 0.05, 200
    body = KinematicBody(p.robot, tracking_time_constant_s=tau, substeps=n)
    body.reset(p.q0)
    u = np.full(p.robot.nv, 0.2)
    body.advance(u, DT)
    # mean over the period of 1 - exp(-t / tau) (the discrete lag converges to it with the substeps)
    expected = 1.0 - tau / DT * (1.0 - np.exp(-DT / tau))
    np.testing.assert_allclose(body.velocity / 0.2, expected, rtol=2e-2)
    assert np.all(body.velocity < u)


def test_substeps_alone_keep_the_free_camera_motion() -> None:
    p = load_problem(ROTZ)
    one, many = KinematicBody(p.robot), KinematicBody(p.robot, substeps=7)
    one.reset(p.q0)
    many.reset(p.q0)
    u = np.array([0.1, -0.2, 0.05, 0.3, 0.1, -0.4])
    one.advance(u, DT)
    many.advance(u, DT)
    np.testing.assert_allclose(many.q, one.q, atol=1e-12)


def test_mujoco_model_without_the_twin_names_the_key(monkeypatch) -> None:
    from vservo.errors import MissingExtra

    p = load_problem(PANDA, {"plant.model": "mujoco"})
    monkeypatch.setitem(sys.modules, "mujoco", None)  # an import of it fails as if it were not installed
    with pytest.raises(MissingExtra, match=r"plant\.model.*pip install 'vservo\[twin\]'"):
        make_body(p)


# -- sensor and measure -------------------------------------------------------------------------------
def test_problem_measure_is_the_projection() -> None:
    p = load_problem(PANDA)
    pixels, depth = p.measure(p.q0)
    proj = p.camera.project(p.robot.camera_pose(p.q0), p.target_points)
    np.testing.assert_array_equal(pixels, p.camera.to_pixels(proj.xy))
    np.testing.assert_array_equal(depth, p.start_depth)


def test_ideal_sensor_noise_is_seeded_per_frame() -> None:
    p = load_problem(ROTZ, {"sim.noise_px": 0.5, "sim.seed": 7})
    sensor = IdealSensor(p)
    rng = np.random.default_rng(7)
    exact, _ = p.measure(p.q0)
    for _ in range(3):
        m = sensor.measure(p.start_pose, np.zeros(6))
        np.testing.assert_array_equal(m.pixels, exact + rng.normal(0.0, 0.5, exact.shape))
        np.testing.assert_array_equal(m.true_pixels, exact)
    sensor.reset()
    first = sensor.measure(p.start_pose, np.zeros(6)).pixels
    np.testing.assert_array_equal(first, exact + np.random.default_rng(7).normal(0.0, 0.5, exact.shape))


# -- the loop -----------------------------------------------------------------------------------------
def _reference_loop(p, name: str, steps: int, **params) -> np.ndarray:
    """The textbook loop as it was before the plant: exact projection, q += u dt."""
    c = make_controller(name, **params)
    c.reset(p)
    q = p.q0.copy()
    qs = [q.copy()]
    for _ in range(steps):
        pixels, depth = p.measure(q)
        q = p.robot.integrate(q, c.step(pixels, q, depth), p.sim.dt)
        qs.append(q.copy())
    return np.array(qs)


@pytest.mark.parametrize("name", ["ibvs", "partitioned", "pbvs", "qp"])
def test_the_ideal_plant_is_the_textbook_loop_bit_for_bit(name) -> None:
    p = load_problem(ROTZ, {"plant.actuator": "ideal", "sim.t_max": 0.3})
    traj = simulate(p, make_controller(name))
    np.testing.assert_array_equal(traj.q, _reference_loop(p, name, traj.steps))
    np.testing.assert_array_equal(traj.qdot_executed, traj.qdot)
    assert not traj.saturated.any()


class Recorder(Controller):
    """Test double: records the pixels it is given, commands a constant twist."""

    name = "recorder"
    PARAMS: ClassVar[dict[str, Param]] = {}

    def __init__(self, u, **params) -> None:
        super().__init__(**params)
        self.u, self.seen = np.asarray(u, dtype=float), []

    def compute(self, state) -> np.ndarray:
        self.seen.append(state.pixels.copy())
        self.last_info = StepInfo()
        return self.u.copy()


@pytest.mark.parametrize("delay", [0, 1, 3])
def test_latency_gives_the_controller_the_frame_of_step_k_minus_d(delay) -> None:
    p = load_problem(ROTZ, {"plant.latency_steps": delay, "sim.t_max": 0.1})
    c = Recorder([0.02, 0.0, 0.0, 0.0, 0.0, 0.05])
    traj = simulate(p, c)
    assert traj.steps == 10
    for k, seen in enumerate(c.seen):
        np.testing.assert_array_equal(seen, traj.pixels[max(0, k - delay)])
        np.testing.assert_array_equal(traj.measured_pixels[k], traj.pixels[max(0, k - delay)])


def test_a_command_beyond_a_limit_faults_and_names_it() -> None:
    p = load_problem(ROTZ, {"plant.actuator": "fault", "robot.velocity_max": [0.5, 0.5, 0.5, 1.0, 1.0, 1.0]})
    traj = simulate(p, Recorder([0.0, 0.0, 0.0, 0.0, 0.0, 1.5]))
    assert traj.status == "actuator_fault" and traj.steps == 1
    assert "wz" in traj.message and "velocity" in traj.message
    np.testing.assert_array_equal(traj.q[-1], traj.q[0])
    assert traj.metrics.status == "actuator_fault"
    assert traj.metrics.peak_velocity_ratio == pytest.approx(1.5)


def test_clip_records_saturation_and_the_executed_motion() -> None:
    p = load_problem(ROTZ, {"plant.actuator": "clip", "sim.t_max": 0.2,
                            "robot.velocity_max": [0.5, 0.5, 0.5, 1.0, 1.0, 1.0],
                            "robot.acceleration_max": [2.0, 2.0, 2.0, 6.0, 6.0, 6.0]})
    traj = simulate(p, Recorder([0.0, 0.0, 0.0, 0.0, 0.0, 3.0]))
    assert traj.saturated.all()
    # rate-limited from rest at 6 rad/s^2, then held at the 1 rad/s limit
    wz = traj.twist_executed[:, 5]
    np.testing.assert_allclose(wz[:5], 0.06 * np.arange(1, 6))
    assert wz.max() == pytest.approx(1.0)
    m = traj.metrics
    assert m.saturated_fraction == 1.0 and m.peak_velocity_ratio == pytest.approx(3.0)
    assert m.peak_acceleration_ratio == pytest.approx(3.0 / 0.01 / 6.0)
    assert m.peak_angular_speed_rad_s == pytest.approx(1.0) and m.peak_speed_m_s == pytest.approx(0.0, abs=1e-12)


def test_unusable_frames_end_the_run_as_feature_lost(monkeypatch) -> None:
    p = load_problem(ROTZ, {"sim.max_missing_frames": 4})
    c = make_controller("ibvs")
    original = Controller.reset

    def reset(self, problem):
        original(self, problem)
        observe = self.ctx.observe
        calls = {"n": 0}

        def flaky(*args, **kwargs):
            calls["n"] += 1
            if calls["n"] > 3:
                raise InsufficientFeatures(2, 3)
            return observe(*args, **kwargs)

        self.ctx.observe = flaky

    monkeypatch.setattr(Controller, "reset", reset)
    traj = simulate(p, c)
    assert traj.status == "feature_lost" and "4 consecutive frames" in traj.message
    assert "2 usable feature(s)" in traj.message
    assert traj.steps == 3 + 4
    assert [i["unusable"] for i in traj.step_info] == [False] * 3 + [True] * 4
    np.testing.assert_array_equal(traj.qdot[3:], 0.0)


def test_max_failures_is_an_argument_of_simulate() -> None:
    with pytest.raises(ValueError, match="max_failures"):
        simulate(load_problem(ROTZ), make_controller("ibvs"), max_failures=0)
    assert "max_failures" not in make_controller("ibvs").params


@pytest.mark.parametrize("name", ["ibvs", "partitioned", "pbvs"])
def test_classic_laws_scale_to_the_velocity_limits_and_limit_their_change(name) -> None:
    v = np.array([0.5, 0.5, 0.5, 1.5, 1.5, 1.5])
    a = np.array([2.0, 2.0, 2.0, 6.0, 6.0, 6.0])
    p = load_problem(ROOT / "problems/visp/complex.toml", {"robot.velocity_max": v.tolist(),
                                                          "robot.acceleration_max": a.tolist(),
                                                          "plant.actuator": "fault", "sim.t_max": 2.0})
    traj = simulate(p, make_controller(name, gain=2.0))
    assert traj.status != "actuator_fault", traj.message
    u = traj.qdot
    assert np.all(np.abs(u) <= v * (1 + 1e-9))
    change = np.diff(np.vstack([np.zeros(6), u]), axis=0)
    assert np.all(np.abs(change) <= a * p.sim.dt * (1 + 1e-9))
    assert traj.metrics.peak_velocity_ratio <= 1 + 1e-9 and traj.metrics.peak_acceleration_ratio <= 1 + 1e-9
    # Unsaturated, the same law asks for more than the robot can do; saturated, the first step keeps
    # the direction of the law's own twist (a scaled change from rest).
    raw = simulate(p.with_overrides({"plant.actuator": "ideal"}), make_controller(name, gain=2.0, saturate=False))
    assert raw.metrics.peak_acceleration_ratio > 1.0
    first = raw.qdot[0]
    assert np.allclose(u[0] / np.linalg.norm(u[0]), first / np.linalg.norm(first))


def test_detection_metrics_of_the_ideal_sensor_are_its_noise() -> None:
    clean = simulate(load_problem(ROTZ, {"sim.t_max": 0.2}), make_controller("ibvs"))
    assert clean.metrics.detection_error_px == {"median": 0.0, "p99": 0.0, "max": 0.0}
    assert clean.metrics.frames_missing == 0
    noisy = simulate(load_problem(ROTZ, {"sim.t_max": 0.5, "sim.noise_px": 0.5}), make_controller("ibvs"))
    d = noisy.metrics.detection_error_px
    # |N(0, 0.5^2 I_2)| is Rayleigh: median 0.5 sqrt(2 ln 2) = 0.589 px
    assert d["median"] == pytest.approx(0.589, rel=0.15) and d["max"] >= d["p99"] >= d["median"]
    np.testing.assert_array_equal(noisy.detected_pixels, noisy.measured_pixels)  # no latency: the same frames


def test_latency_keeps_each_frames_detection_apart_from_what_the_controller_got() -> None:
    p = load_problem(ROTZ, {"plant.latency_steps": 2, "sim.t_max": 0.1, "sim.noise_px": 0.3})
    traj = simulate(p, make_controller("ibvs"))
    np.testing.assert_array_equal(traj.measured_pixels[2:], traj.detected_pixels[:-2])


def test_a_body_with_its_own_sensor_renders_when_perception_is_rendered() -> None:
    """The MuJoCo twin's body brings the sensor that renders its scene (``body.sensor()``)."""
    p = load_problem(ROTZ, {"perception.mode": "rendered", "sim.t_max": 0.05})

    class Seen(IdealSensor):
        frames = 0

        def measure(self, oMc, twist):
            Seen.frames += 1
            return super().measure(oMc, twist)

    class OwnSensorBody(KinematicBody):
        def sensor(self):
            return Seen(p)

    traj = simulate(p, make_controller("ibvs"), body=OwnSensorBody(p.robot))
    assert Seen.frames == traj.steps + 1
