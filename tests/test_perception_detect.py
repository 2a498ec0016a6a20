"""Detectors: corners where the true projection is, missing features reported missing, any numpy image."""

from __future__ import annotations

import cv2
import numpy as np
import pinocchio as pin
import pytest

from test_perception_render import SQUARE, make_problem, true_pixels
from vservo.errors import ProblemError
from vservo.perception import Detector, RenderedSensor, Renderer, detectors, distort_pixels, dots, undistort_pixels
from vservo.perception.lens import lens_for
from vservo.perception.refine import cell_widths, fit_quad, start_tolerance_px

# Static views of the marker: turned about the optical axis, tilted, nearer and farther.
VIEWS = [np.r_[0.01, 0.02, 0.1 * np.sin(3 * a), 0.2 * np.sin(a), 0.15 * np.cos(2 * a), a]
         for a in np.linspace(0.0, 3.0, 12)]


def view(problem, twist) -> pin.SE3:
    return problem.start_pose * pin.exp6(pin.Motion(np.asarray(twist, dtype=float)))


def static_errors(problem, detector_name: str, noise: float, seed: int = 0) -> np.ndarray:
    """Distances (px) of the detected corners to the true (lens-distorted) projections over VIEWS."""
    problem = problem.with_overrides({"perception.detector": detector_name, "perception.image_noise": noise})
    renderer = Renderer(problem)
    rng = np.random.default_rng(seed)
    errs = []
    for twist in VIEWS:
        oMc = view(problem, twist)
        img = renderer.render(oMc, rng=rng)
        det = Detector.from_problem(problem)
        truth = renderer.distort_pixels(true_pixels(problem, oMc))
        # the detector starts from a prediction ~1 px off (the last frame's result in a loop)
        found = det.detect(img, predicted=truth + rng.uniform(-1.0, 1.0, truth.shape))
        assert np.isfinite(found).all(), f"{detector_name}: not found at {twist}"
        errs.extend(np.linalg.norm(found - truth, axis=1))
    return np.array(errs)


@pytest.mark.parametrize("detector", ["aruco", "corners"])
def test_static_marker_corners_agree_with_the_true_projection(detector):
    problem = make_problem()
    assert np.median(static_errors(problem, detector, 0.0)) <= 0.1
    assert np.median(static_errors(problem, detector, 2.0)) <= 0.3


@pytest.mark.parametrize("detector", ["aruco", "corners"])
def test_corners_with_defocus_blur_and_a_lens(detector):
    dist = [-0.06, 0.02, 0.0005, -0.0003, 0.0]
    problem = make_problem(distortion=dist, perception={"blur_px": 0.7})
    e = static_errors(problem, detector, 2.0, seed=1)
    assert np.median(e) <= 0.1 and np.max(e) < 0.5


def test_sensor_undistorts_with_the_controllers_calibration():
    dist = [-0.25, 0.08, 0.001, -0.001, 0.0]
    problem = make_problem(distortion=dist, perception={"image_noise": 2.0, "blur_px": 0.7})
    sensor = RenderedSensor(problem)
    for twist in VIEWS[:6]:
        oMc = view(problem, twist)
        m = sensor.measure(oMc)
        assert np.isfinite(m.pixels).all()
        assert np.max(np.linalg.norm(m.pixels - m.true_pixels, axis=1)) < 0.3  # the ideal pinhole pixels
        assert np.allclose(m.depth, problem.camera.transform(oMc, problem.target_points)[:, 2])
        assert m.time_us > 0.0
        # the detections undistorted as undistort_pixels does, to 1e-9 px (a missing row stays NaN)
        assert np.max(np.abs(m.pixels - undistort_pixels(sensor.last_detected, problem.controller_camera))) < 1e-8
    partial = sensor.last_detected.copy()
    partial[2] = np.nan
    expected = undistort_pixels(partial, problem.controller_camera)
    got = sensor._undistort(partial)
    assert np.isnan(got[2]).all() and np.nanmax(np.abs(got - expected)) < 1e-8
    stats = sensor.detection_error_px()
    assert stats is not None and stats["median"] < 0.1 and sensor.frames_missing == 0
    # with a calibration 5 % off, the pixels are the detections undistorted with the wrong model
    off = make_problem(distortion=[1.05 * d for d in dist], perception={"distortion": dist, "image_noise": 2.0,
                                                                         "blur_px": 0.7})
    sensor_off = RenderedSensor(off)
    oMc = view(off, np.r_[0.2, 0.15, -0.2, 0.0, 0.0, 0.5])  # the corners far off-centre, where the lens bends
    m_off = sensor_off.measure(oMc)
    expected = undistort_pixels(sensor_off.renderer.distort_pixels(m_off.true_pixels), off.controller_camera)
    assert np.max(np.linalg.norm(expected - m_off.true_pixels, axis=1)) > 0.25  # the miscalibration matters
    assert np.max(np.linalg.norm(m_off.pixels - expected, axis=1)) < 0.1


def test_dots_are_found_at_the_projected_centres():
    pts = [[-0.1, -0.08, 0.0], [0.1, -0.08, 0.0], [0.1, 0.08, 0.0], [-0.1, 0.08, 0.0], [0.0, 0.0, 0.0]]
    problem = make_problem(points=pts, perception={"pattern": "dots", "detector": "dots", "dot_radius_m": 0.012,
                                                   "image_noise": 2.0, "blur_px": 0.7})
    e = static_errors(problem, "dots", 2.0)
    assert np.median(e) < 0.15 and np.max(e) < 0.5


def _leaving_sequence(problem, steps=60):
    """The camera slides right until the marker's left corners leave the image (0.4 m at 1 m)."""
    return [problem.start_pose * pin.SE3(np.eye(3), np.array([-0.4 * k / steps, 0.0, 0.0]))
            for k in range(steps + 1)]


def test_corner_leaving_the_image_is_missing_not_guessed():
    problem = make_problem(perception={"detector": "corners", "image_noise": 2.0})
    sensor = RenderedSensor(problem)
    seen_partial = False
    for oMc in _leaving_sequence(problem):
        m = sensor.measure(oMc)
        truth = m.true_pixels
        inside = problem.camera.margins_px(truth) > 12.0  # nearer the border, corners cannot be refined
        outside = problem.camera.margins_px(truth) < 0.0
        found = np.isfinite(m.pixels).all(axis=1)
        assert not np.any(found & outside), "a corner outside the image was reported"
        assert np.all(found[inside]), "a corner well inside the image was lost"
        assert np.all(np.linalg.norm(m.pixels[found] - truth[found], axis=1) < 0.5)
        seen_partial |= bool(outside.any() and found.any())
    assert seen_partial  # the corners still inside kept being tracked


def test_marker_leaving_the_image_is_missing_as_a_whole():
    problem = make_problem(perception={"detector": "aruco"})
    sensor = RenderedSensor(problem)
    for oMc in _leaving_sequence(problem):
        m = sensor.measure(oMc)
        outside = problem.camera.margins_px(m.true_pixels) < 0.0
        if outside.any():
            assert np.isnan(m.pixels[outside]).all()
        found = np.isfinite(m.pixels).all(axis=1)
        assert np.all(np.linalg.norm(m.pixels[found] - m.true_pixels[found], axis=1) < 0.5)
    assert sensor.frames_missing > 0


def test_dot_cut_by_the_image_border_is_missing():
    pts = [[-0.1, -0.08, 0.0], [0.1, -0.08, 0.0], [0.1, 0.08, 0.0], [-0.1, 0.08, 0.0]]
    problem = make_problem(points=pts, perception={"pattern": "dots", "detector": "dots", "dot_radius_m": 0.012})
    sensor = RenderedSensor(problem)
    r_px = 0.012 * 800.0
    for oMc in _leaving_sequence(problem):
        m = sensor.measure(oMc)
        margin = problem.camera.margins_px(m.true_pixels)
        found = np.isfinite(m.pixels).all(axis=1)
        assert not np.any(found & (margin < r_px)), "a dot touching the border was reported"
        assert np.all(found[margin > r_px + 10])
        assert np.all(np.linalg.norm(m.pixels[found] - m.true_pixels[found], axis=1) < 0.5)


def test_detect_on_a_plain_numpy_image():
    """A marker pasted into an array by hand (not rendered): corners at the pasted square's corners."""
    dictionary = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11)
    cell = 20
    marker = cv2.aruco.generateImageMarker(dictionary, 0, 8 * cell)
    img = np.full((480, 640), 200, np.uint8)
    x0, y0 = 250, 150
    img[y0 - 2 * cell:y0 + 10 * cell, x0 - 2 * cell:x0 + 10 * cell] = 255
    img[y0:y0 + 8 * cell, x0:x0 + 8 * cell] = marker
    side = 8 * cell
    expected = np.array([[x0, y0], [x0 + side, y0], [x0 + side, y0 + side], [x0, y0 + side]], float) - 0.5
    problem = make_problem()
    for name in ("aruco", "corners"):
        det = Detector.from_problem(problem.with_overrides({"perception.detector": name}))
        found = det.detect(img, predicted=expected + 1.0)
        assert np.max(np.linalg.norm(found - expected, axis=1)) < 0.05, name
    colour = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
    det = Detector.from_problem(problem)
    assert np.max(np.linalg.norm(det.detect(colour) - expected, axis=1)) < 0.05
    assert np.max(np.linalg.norm(det.detect(img.astype(np.float64)) - expected, axis=1)) < 0.05
    with pytest.raises(ValueError, match="480x640"):
        det.detect(img[:100])
    # an image without the marker: every row NaN
    assert np.isnan(Detector.from_problem(problem).detect(np.full((480, 640), 128, np.uint8))).all()


def test_detector_and_pattern_must_fit():
    with pytest.raises(ProblemError) as info:
        Detector.from_problem(make_problem(perception={"detector": "dots"}))
    assert info.value.key == "perception.detector"
    pts = [p for p in SQUARE]
    with pytest.raises(ProblemError):
        Detector.from_problem(make_problem(points=pts, perception={"pattern": "dots", "detector": "corners"}))


def test_an_image_rendered_elsewhere_goes_through_the_same_camera_and_sensor():
    """The MuJoCo twin's path: an ideal pinhole image, the true lens/blur/noise added, then measure_image."""
    dist = [-0.2, 0.05, 0.0, 0.0, 0.0]
    lens = make_problem(distortion=dist, perception={"image_noise": 2.0, "blur_px": 0.7})
    pinhole = make_problem()
    oMc = view(lens, VIEWS[4])
    ideal = Renderer(pinhole).render(oMc)  # what a pinhole renderer (MuJoCo) would give, 8-bit
    sensor = RenderedSensor(lens)
    image = sensor.renderer.apply_camera(ideal, np.random.default_rng(0))
    assert image.dtype == np.uint8 and image.shape == ideal.shape
    m = sensor.measure_image(image, oMc)
    assert np.isfinite(m.pixels).all()
    assert np.max(np.linalg.norm(m.pixels - m.true_pixels, axis=1)) < 0.15
    with pytest.raises(ValueError, match="480x640"):
        sensor.renderer.apply_camera(ideal[:10])


def test_a_tracked_marker_is_checked_and_detected_again_when_the_check_fails():
    """Tracking refines last frame's corners without OpenCV's detection only when that is the marker
    again: a jump of more than a fraction of a cell, or another marker in its place, is detected anew."""
    problem = make_problem(perception={"image_noise": 2.0})
    renderer = Renderer(problem)
    rng = np.random.default_rng(0)
    det = Detector.from_problem(problem)
    a = view(problem, np.r_[0.0, 0.0, 0.0, 0.0, 0.0, 0.3])
    det.detect(renderer.render(a, rng=rng))
    last = det.last.copy()
    # a small motion: tracked, and as accurate as a detection
    b = view(problem, np.r_[0.002, 0.0, 0.0, 0.0, 0.0, 0.31])
    img_b = renderer.render(b, rng=rng)
    tracked = det._track(img_b, last)
    truth_b = true_pixels(problem, b)
    assert tracked is not None and np.max(np.linalg.norm(tracked - truth_b, axis=1)) < 0.1
    # a jump of 16 px (the cells are 20 px): not tracked, found again by detection
    c = view(problem, np.r_[0.02, 0.0, 0.0, 0.0, 0.0, 0.3])
    img_c = renderer.render(c, rng=rng)
    assert det._track(img_c, last) is None
    det.last = last.copy()
    assert np.max(np.linalg.norm(det.detect(img_c) - true_pixels(problem, c), axis=1)) < 0.1
    # marker 1 where marker 0 was: not tracked, and marker 0 is not in the image
    other = Renderer(problem.with_overrides({"perception.marker_id": 1}))
    img_other = other.render(b, rng=rng)
    assert det._track(img_other, last) is None
    det.last = last.copy()
    assert np.isnan(det.detect(img_other)).all()


def test_a_tracked_marker_is_fitted_again_when_it_moved_farther_than_the_start_tolerance(monkeypatch):
    """The side fit from last frame's corners stands when they moved less than ``start_tolerance_px`` (the
    profiles were centred on the edges); farther (still under the shift bound), it is fitted again from
    the first fit's corners, and as accurate."""
    problem = make_problem(perception={"image_noise": 2.0, "blur_px": 0.7})
    renderer = Renderer(problem)
    rng = np.random.default_rng(2)
    det = Detector.from_problem(problem)
    a = view(problem, np.r_[0.0, 0.0, 0.0, 0.0, 0.0, 0.3])
    det.detect(renderer.render(a, rng=rng))
    last = det.last.copy()
    tolerance = start_tolerance_px(cell_widths(last.tolist(), det.cells), det.blur_px)
    assert 1.0 < tolerance < 3.0  # 20 px cells, 0.7 px blur
    fits = []

    def counted(*args, **kwargs):
        fits.append(1)
        return fit_quad(*args, **kwargs)

    monkeypatch.setattr(detectors, "fit_quad", counted)
    for dx, expected_fits in ((0.001, 1), (0.005, 2)):  # 0.8 px and 4 px (the bound: 0.3 cell, 6 px)
        b = view(problem, np.r_[dx, 0.0, 0.0, 0.0, 0.0, 0.3])
        truth = true_pixels(problem, b)
        moved = np.max(np.linalg.norm(truth - last, axis=1))
        assert (moved < tolerance) == (expected_fits == 1) and moved < detectors.TRACK_SHIFT_CELLS * 20.0
        fits.clear()
        tracked = det._track(renderer.render(b, rng=rng), last)
        assert len(fits) == expected_fits
        assert tracked is not None and np.max(np.linalg.norm(tracked - truth, axis=1)) < 0.1
    # small cells under strong blur: no start is close enough, the fit is always repeated
    assert start_tolerance_px([9.0] * 4, 1.2) < 0.0


def test_a_marker_moving_steadily_is_tracked_from_where_its_motion_carries_it(monkeypatch):
    """8 px a frame is beyond the tracker's shift bound from the last corners (0.3 cell, 6 px), not
    from where the last two frames' motion puts them: after two frames every one is tracked, none
    detected again, and as accurately."""
    problem = make_problem(perception={"image_noise": 2.0})
    renderer = Renderer(problem)
    rng = np.random.default_rng(3)
    det = Detector.from_problem(problem)
    finds = []
    find = det._find

    def counted(*args, **kwargs):
        finds.append(1)
        return find(*args, **kwargs)

    monkeypatch.setattr(det, "_find", counted)
    errors = []
    for k in range(8):
        oMc = view(problem, np.r_[0.01 * k, 0.0, 0.0, 0.0, 0.0, 0.3])
        found = det.detect(renderer.render(oMc, rng=rng))
        errors.append(np.max(np.linalg.norm(found - true_pixels(problem, oMc), axis=1)))
        if k == 1:
            assert 7.0 < np.max(np.linalg.norm(det.last - det.before_last, axis=1)) < 9.0
            finds.clear()
    assert finds == [] and max(errors) < 0.1
    det.reset()
    assert det.last is None and det.before_last is None


def test_a_marker_turned_nearly_edge_on_is_tracked_from_its_last_corners_not_their_motion():
    """Where a corner is sharper than MIN_CORNER_SINE the side fits are poorly conditioned: following their
    motion let the tracker drift with its own errors (to 4 px over 5 frames on a marker turning edge-on
    in rotz-180-harsh), so the start is the last corners themselves."""
    from vservo.perception.refine import MIN_CORNER_SINE, has_sharp_corner

    det = Detector.from_problem(make_problem())
    square = np.array([[100.0, 100.0], [200.0, 100.0], [200.0, 200.0], [100.0, 200.0]])
    angle = 0.4 * np.arcsin(MIN_CORNER_SINE)  # a sliver: corners 0 and 2 at 0.8 of the sharpest angle allowed
    sliver = np.array([[100.0, 100.0], [200.0, 100.0 + 100.0 * np.tan(angle)], [300.0, 100.0],
                       [200.0, 100.0 - 100.0 * np.tan(angle)]])
    assert not has_sharp_corner(square.tolist()) and has_sharp_corner(sliver.tolist())
    assert has_sharp_corner([[0.0, 0.0], [0.0, 0.0], [1.0, 1.0], [0.0, 1.0]])  # a side of no length
    step = np.array([3.0, -1.0])
    for quad, expected in ((square, square + 2 * step), (sliver, sliver + step)):
        det.before_last, det.last = quad.copy(), quad + step
        assert np.allclose(det._guesses(np.zeros((480, 640), np.uint8), None), expected)


@pytest.mark.parametrize("dist", [[-0.06, 0.02, 0.0005, -0.0003, 0.0], [-0.25, 0.08, 0.001, -0.001, 0.0],
                                  [-0.4, 0.2, 0.0, 0.0, -0.05], [0.0] * 5])
def test_the_prepared_lens_agrees_with_the_lens_functions(dist):
    """``Lens.undistort_inside`` (a fixed iteration count) matches the converged undistortion over the image,
    and ``Lens.distort_point`` is ``distort_pixels``."""
    cam = make_problem(distortion=dist).controller_camera
    lens = lens_for(cam)
    assert lens is lens_for(cam) and lens.active == any(dist)
    uv = np.random.default_rng(0).uniform([0.0, 0.0], [640.0, 480.0], (500, 2))
    ideal = undistort_pixels(uv, cam)
    assert np.max(np.abs(lens.undistort_inside(uv) - ideal)) < 1e-8
    assert np.max(np.abs(lens.undistort(uv) - ideal)) == 0.0
    back = np.array([lens.distort_point(u, v) for u, v in ideal])
    assert np.max(np.abs(back - distort_pixels(ideal, cam))) < 1e-12
    assert np.max(np.abs(back - uv)) < 1e-6
    with_nan = uv[:3].copy()
    with_nan[1] = np.nan
    out = undistort_pixels(with_nan, cam)
    assert np.isnan(out[1]).all() and np.allclose(out[[0, 2]], ideal[[0, 2]], atol=1e-12)


def test_dots_percentiles_from_the_histogram_are_numpys():
    rng = np.random.default_rng(3)
    for shape in [(7, 9), (120, 161), (1, 1)]:
        values = rng.integers(0, 256, shape, dtype=np.uint8)
        for view_ in (values, values[::2, ::2]):
            expected = np.percentile(view_, [1.0, 50.0, 99.0])
            got = dots._percentiles_u8(view_, np.array([1.0, 50.0, 99.0]))
            assert np.allclose(got, expected, rtol=0, atol=1e-9)


def test_dots_components_from_contours_are_the_labelled_components():
    """``_components`` (outer boundaries) gives connectedComponents' boxes and first pixels (in the first
    pixels' order), nested components (a blob in a ring's hole) and components touching the image's edge
    included."""
    rng = np.random.default_rng(4)
    images = [(rng.random((60, 80)) < p).astype(np.uint8) for p in (0.1, 0.3, 0.5)]
    ring = np.zeros((40, 40), np.uint8)
    cv2.circle(ring, (20, 20), 14, 1, thickness=3)
    ring[18:23, 18:23] = 1  # a blob inside the ring's hole
    ring[0, :5] = 1
    images.append(ring)
    for img in images:
        count, labels, stats, _ = cv2.connectedComponentsWithStats(img, connectivity=8)
        expected = []
        for k in range(1, count):
            v, u = np.argwhere(labels == k)[0]  # the first pixel row by row
            x, y, w, h, _ = stats[k].tolist()
            if w * h >= 3:
                expected.append((x, y, w, h, (int(u), int(v))))
        expected.sort(key=lambda c: (c[4][1], c[4][0]))
        assert len(expected) >= 3 and dots._components(img, 3) == expected


def _dot_centroids_by_labelling(patch: np.ndarray, dark_max: int, weight: np.ndarray, area_lo: float,
                                area_hi: float, x0: int, y0: int, width: int, height: int, border: int) -> list:
    """``dots._dot_candidates``'s rule written with OpenCV: labelled components, their stats, a 5x5 dilation."""
    dark = (patch <= dark_max).astype(np.uint8)
    count, labels, stats, _ = cv2.connectedComponentsWithStats(dark, connectivity=8)
    ph, pw = patch.shape
    found = []
    for k in range(1, count):
        x, y, w, h, area = stats[k].tolist()
        if w * h < area_lo or not area_lo <= area <= area_hi:
            continue
        if x == 0 or y == 0 or x + w >= pw or y + h >= ph:
            continue
        if x0 + x < border or y0 + y < border or x0 + x + w > width - border or y0 + y + h > height - border:
            continue
        mask = cv2.dilate((labels == k).astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
        wgt = np.where(mask, weight[patch], 0.0)
        total = wgt.sum()
        if total > 0.0:
            v, u = np.argwhere(labels == k)[0]  # the first pixel row by row
            found.append(((int(v), int(u)), [float((wgt.sum(axis=0) @ np.arange(pw)) / total + x0),
                                             float((wgt.sum(axis=1) @ np.arange(ph)) / total + y0)]))
    return [c for _, c in sorted(found)]


def test_dot_centroids_are_those_of_the_labelled_components():
    """The compiled flood fills and centroids against OpenCV's labelling: components of every size (the
    area bounds), at the patch's edge and at the image border (both cut), a blob in a ring's hole."""
    rng = np.random.default_rng(4)
    weight = np.clip(200.0 - np.arange(256.0), 0.0, 180.0)
    patches = []
    for p in (0.05, 0.2, 0.45):  # random dark speckle on a light ground, blurred into blobs
        speckle = np.where(rng.random((70, 90)) < p, 20.0, 220.0)
        patches.append(np.clip(cv2.GaussianBlur(speckle, (0, 0), 1.2) + rng.normal(0, 3, (70, 90)), 0, 255
                               ).astype(np.uint8))
    ring = np.full((50, 50), 220, np.uint8)
    cv2.circle(ring, (25, 25), 14, 20, thickness=3)
    ring[23:28, 23:28] = 20  # a blob inside the ring's hole
    ring[0, :5] = 20  # at the patch's edge
    patches.append(ring)
    compared = 0
    for patch in patches:
        for area_lo, area_hi in ((3.0, 400.0), (10.0, 60.0)):
            for x0, y0, border in ((100, 100, 0), (2, 3, 8)):  # the second cuts the components near the border
                args = (patch, 120, weight, area_lo, area_hi, x0, y0, 640, 480, border)
                expected = _dot_centroids_by_labelling(*args)
                got = dots._dot_candidates(*args)
                assert len(got) == len(expected)
                np.testing.assert_allclose(np.array(got).reshape(-1, 2), np.array(expected).reshape(-1, 2),
                                           rtol=0, atol=1e-9)
                compared += len(expected)
    assert compared > 50
