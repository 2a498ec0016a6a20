"""The sensor's noise bank: Gaussian per pixel, windows drawn from the run's generator, runs reproducible."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from test_perception_render import make_problem
from vservo import make_controller, simulate
from vservo.perception import RenderedSensor, Renderer
from vservo.perception.noise import MIN_SHIFT_PX, NoiseBank
from vservo.perception.rendering import BACKGROUND_LEVEL
from vservo.problem import load_problem
from vservo.suites import suite_files


def test_bank_values_are_gaussian_and_follow_the_generator():
    bank = NoiseBank((240, 320), 3.0, np.random.default_rng(5), BACKGROUND_LEVEL)
    assert bank.values.shape == (480, 640)
    v = bank.values.astype(float).ravel()  # 307,200 values: the tolerances are 5 standard errors or more
    assert abs(v.mean()) < 0.03 and abs(v.std() - 3.0) < 0.03
    # the fractions within one and two sigmas are Gaussian's
    assert abs(np.mean(np.abs(v) < 3.0) - 0.6827) < 0.005 and abs(np.mean(np.abs(v) < 6.0) - 0.9545) < 0.003
    same = NoiseBank((240, 320), 3.0, np.random.default_rng(5), BACKGROUND_LEVEL)
    other = NoiseBank((240, 320), 3.0, np.random.default_rng(6), BACKGROUND_LEVEL)
    assert np.array_equal(bank.values, same.values) and not np.array_equal(bank.values, other.values)
    # banks of the same draw share one read-only copy (runs of one seed do not draw it again)
    assert np.shares_memory(bank.values, same.values) and not np.shares_memory(bank.values, other.values)
    assert not bank.values.flags.writeable and not bank.values_u8.flags.writeable
    # the 8-bit background is the rounded sum, as cv2.add(noise, background) gives it
    assert np.array_equal(bank.values_u8, np.clip(np.rint(BACKGROUND_LEVEL + bank.values), 0, 255).astype(np.uint8))
    with pytest.raises(ValueError, match="sigma"):
        NoiseBank((48, 64), 0.0, np.random.default_rng(0), BACKGROUND_LEVEL)


def test_windows_are_uniform_and_consecutive_ones_far_apart():
    rng = np.random.default_rng(1)
    bank = NoiseBank((48, 64), 2.0, rng, BACKGROUND_LEVEL)
    offsets = np.array([bank.offset(rng) for _ in range(4000)])
    assert offsets.min() == 0 and offsets[:, 0].max() == 48 and offsets[:, 1].max() == 64
    steps = np.max(np.abs(np.diff(offsets, axis=0)), axis=1)
    assert bank.min_shift == 16 and steps.min() >= 16  # a quarter of the 65 column offsets
    big = NoiseBank((480, 640), 2.0, rng, BACKGROUND_LEVEL)
    steps = np.max(np.abs(np.diff([big.offset(rng) for _ in range(2000)], axis=0)), axis=1)
    assert big.min_shift == MIN_SHIFT_PX and steps.min() >= MIN_SHIFT_PX
    # the offsets are drawn (in batches) from the generator each call is given, reproducibly
    a, b = np.random.default_rng(9), np.random.default_rng(9)
    first, second = NoiseBank((48, 64), 2.0, a, BACKGROUND_LEVEL), NoiseBank((48, 64), 2.0, b, BACKGROUND_LEVEL)
    assert [first.offset(a) for _ in range(600)] == [second.offset(b) for _ in range(600)]
    untouched, c = np.random.default_rng(10), np.random.default_rng(10)
    first.offset(c)
    assert c.integers(1 << 30) != untouched.integers(1 << 30) and a.integers(1 << 30) == b.integers(1 << 30)
    w = bank.window(tuple(offsets[0]))
    assert w.shape == (48, 64) and np.shares_memory(w, bank.values)
    frame = bank.window_u8(tuple(offsets[0]))
    assert frame.shape == (48, 64) and not np.shares_memory(frame, bank.values_u8)


def test_sensor_frames_carry_the_banks_noise_per_pixel():
    """Background pixels over many frames: mean the background, sigma the requested one, frames differ."""
    problem = make_problem(perception={"image_noise": 2.0})
    sensor = RenderedSensor(problem)
    far = problem.start_pose * pin.SE3(np.eye(3), np.array([5.0, 0.0, 0.0]))  # the target out of view
    assert sensor.noise is None
    sensor.measure(far)
    assert sensor.noise is not None
    frames = [sensor.renderer.render(far, None, sensor.rng, sensor.noise).astype(float) for _ in range(200)]
    stack = np.stack(frames)
    pixel = stack[:, 100, 100]
    assert abs(pixel.mean() - BACKGROUND_LEVEL) < 0.5 and abs(pixel.std() - 2.0) < 0.3
    assert abs(stack[0].std() - 2.0) < 0.1 and not np.array_equal(stack[0], stack[1])
    # without the bank each frame's noise is drawn fresh, with the same statistics
    fresh = RenderedSensor(problem, noise_bank=False)
    fresh.measure(far)
    assert fresh.noise is None
    img = fresh.renderer.render(far, None, fresh.rng).astype(float)
    assert abs(img.std() - 2.0) < 0.1 and abs(img.mean() - BACKGROUND_LEVEL) < 0.1


def test_bank_and_fresh_noise_render_the_same_target():
    """The noiseless part is the same whichever noise is added: only the noise differs, by its sigma."""
    problem = make_problem(perception={"image_noise": 2.0, "blur_px": 0.7})
    r = Renderer(problem)
    oMc = problem.start_pose * pin.exp6(pin.Motion(np.r_[0.02, 0.01, 0.05, 0.1, -0.1, 0.5]))
    clean = r.render_float(oMc)
    rng = np.random.default_rng(0)
    bank = NoiseBank((480, 640), 2.0, rng, BACKGROUND_LEVEL)
    for img in (r.render(oMc, rng=rng, noise=bank), r.render(oMc, rng=rng)):
        diff = img.astype(float) - clean
        assert abs(diff.mean()) < 0.05 and abs(diff.std() - np.sqrt(4.0 + 1.0 / 12.0)) < 0.1  # noise + rounding
    with pytest.raises(ValueError, match="noise"):
        r.render(oMc, rng=rng, noise=NoiseBank((48, 64), 2.0, rng, BACKGROUND_LEVEL))


def test_rendered_runs_with_the_same_seed_are_the_same():
    path = suite_files("perception")[0].parent / "rotz-90-rendered.toml"
    problem = load_problem(path, {"sim.t_max": 0.6})
    a, b = (simulate(problem, make_controller("qp")) for _ in range(2))
    assert np.array_equal(a.q, b.q) and np.array_equal(a.measured_pixels, b.measured_pixels, equal_nan=True)
    c = simulate(problem.with_overrides({"sim.seed": problem.sim.seed + 1}), make_controller("qp"))
    assert not np.array_equal(a.measured_pixels, c.measured_pixels, equal_nan=True)
    # the sensor reset by simulate: a second run on the same sensor object repeats the first
    sensor = RenderedSensor(problem)
    d, e = (simulate(problem, make_controller("qp"), sensor=sensor) for _ in range(2))
    assert np.array_equal(d.measured_pixels, e.measured_pixels, equal_nan=True)
    assert np.array_equal(d.measured_pixels, a.measured_pixels, equal_nan=True)
