"""The target's texture and the renderer: geometry where the homography says, lens, blur, noise, bad input."""

from __future__ import annotations

import cv2
import numpy as np
import pinocchio as pin
import pytest

from vservo.errors import ProblemError
from vservo.perception import Renderer, planar_target, render, target_texture
from vservo.perception.rendering import BACKGROUND_LEVEL, BLACK_LEVEL, MAX_SIDE_PIECES, WHITE_LEVEL, defocus
from vservo.problem import Problem, problem_from_dict

SQUARE = [[-0.1, -0.1, 0.0], [0.1, -0.1, 0.0], [0.1, 0.1, 0.0], [-0.1, 0.1, 0.0]]


def make_problem(points=SQUARE, perception: dict | None = None, distortion=None, goal_rpy=(0.0, 0.0, 0.0)) -> Problem:
    cam = {"width": 640, "height": 480, "fx": 800.0, "fy": 800.0}
    if distortion is not None:
        cam["distortion"] = list(distortion)
    return problem_from_dict({
        "camera": cam, "robot": {"type": "free"}, "target": {"points": [list(p) for p in points]},
        "start": {"camera": {"xyz": [0.0, 0.0, -1.0], "rpy": [0.0, 0.0, 0.0]}},
        "goal": {"camera": {"xyz": [0.0, 0.0, -1.0], "rpy": list(goal_rpy)}},
        "perception": {"mode": "rendered", **(perception or {})}}, name="square")


def true_pixels(problem: Problem, oMc: pin.SE3) -> np.ndarray:
    return problem.camera.to_pixels(problem.camera.project(oMc, problem.target_points).xy)


def test_marker_texture_puts_the_target_points_at_the_marker_corners():
    problem = make_problem()
    img, oMp, (w, h) = target_texture(problem, px_per_m=2000.0)
    assert img.dtype == np.uint8 and img.shape == (round(h * 2000), round(w * 2000))
    # The points lie in the texture's plane (z = 0 of oMp), inside it.
    local = np.array([oMp.actInv(p) for p in problem.target_points])
    assert np.allclose(local[:, 2], 0.0, atol=1e-12)
    assert np.all(np.abs(local[:, 0]) < w / 2) and np.all(np.abs(local[:, 1]) < h / 2)
    # OpenCV finds marker 0 with its corners (TL, TR, BR, BL) at the points (texel-centre coordinates).
    corners, ids, _ = cv2.aruco.ArucoDetector(
        cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11)).detectMarkers(img)
    assert ids is not None and ids.ravel().tolist() == [0]
    expected = (local[:, :2] + [w / 2, h / 2]) * 2000.0 - 0.5
    assert np.max(np.abs(corners[0].reshape(4, 2) - expected)) < 1.5
    # the border is white
    assert img[0].min() == 255 and img[:, -1].min() == 255


def test_texture_edges_are_box_filtered_at_the_geometric_position():
    problem = make_problem()
    ppm = 1000.0 / 0.3 * 1.37  # the marker's edges fall inside texels
    t = planar_target(problem)
    img = target_texture(problem, px_per_m=ppm)[0].astype(float)
    w, _ = t.size_m(ppm)
    edge = (t.points_p[0, 0] + w / 2) * ppm  # left edge of the marker, in texel-edge coordinates
    row = img[img.shape[0] // 2]
    # the white fraction summed across the edge equals the distance from the row start to the edge
    i = int(edge)
    whites = row[i - 3:i + 4] / 255.0
    assert abs((i - 3) + whites.sum() - edge) < 0.01


def test_dots_texture_has_a_disc_centred_on_each_point():
    pts = [[-0.1, -0.05, 0.0], [0.1, -0.05, 0.0], [0.0, 0.1, 0.0]]
    problem = make_problem(points=pts, perception={"pattern": "dots", "dot_radius_m": 0.02})
    ppm = 1500.0
    img, oMp, (w, h) = target_texture(problem, px_per_m=ppm)
    dark = 255.0 - img.astype(float)
    jj, ii = np.mgrid[0:img.shape[0], 0:img.shape[1]]
    for p in problem.target_points:
        c = (oMp.actInv(p)[:2] + [w / 2, h / 2]) * ppm - 0.5
        win = (np.abs(ii - c[0]) < 0.03 * ppm) & (np.abs(jj - c[1]) < 0.03 * ppm)
        wgt = dark * win
        centroid = np.array([(wgt * ii).sum(), (wgt * jj).sum()]) / wgt.sum()
        assert np.linalg.norm(centroid - c) < 0.02
        assert abs(wgt.sum() / 255.0 - np.pi * (0.02 * ppm) ** 2) / (np.pi * (0.02 * ppm) ** 2) < 0.01


def test_non_planar_target_is_bad_input():
    bent = [[-0.1, -0.1, 0.0], [0.1, -0.1, 0.0], [0.1, 0.1, 0.05], [-0.1, 0.1, 0.0]]
    problem = make_problem(points=bent)
    with pytest.raises(ProblemError) as info:
        Renderer(problem)
    assert info.value.key == "target.points" and "coplanar" in str(info.value)
    with pytest.raises(ProblemError):
        render(problem, problem.start_pose)


def test_marker_corners_listed_counter_clockwise_are_bad_input():
    mirrored = [SQUARE[0], SQUARE[3], SQUARE[2], SQUARE[1]]
    with pytest.raises(ProblemError, match="counter-clockwise"):
        target_texture(make_problem(points=mirrored))


def test_unknown_dictionary_and_marker_id_name_their_key():
    with pytest.raises(ProblemError) as info:
        target_texture(make_problem(perception={"dictionary": "DICT_NOPE"}))
    assert info.value.key == "perception.dictionary"
    with pytest.raises(ProblemError) as info:
        target_texture(make_problem(perception={"dictionary": "DICT_4X4_50", "marker_id": 50}))
    assert info.value.key == "perception.marker_id"


def _edge_offsets(img: np.ndarray, corners: np.ndarray) -> np.ndarray:
    """Signed distance (px) of the rendered outer edges from the true sides, from 50 % crossings."""
    from scipy.ndimage import map_coordinates

    offs = []
    mid = 0.5 * (BLACK_LEVEL + WHITE_LEVEL)
    for a, b in zip(corners, np.roll(corners, -1, axis=0), strict=True):
        t = (b - a) / np.linalg.norm(b - a)
        n = np.array([t[1], -t[0]])
        if n @ (0.5 * (a + b) - corners.mean(axis=0)) < 0:
            n = -n
        for s in np.linspace(0.2, 0.8, 9):
            q = a + s * (b - a)
            tau = np.linspace(-2.5, 2.5, 501)
            pts = q + tau[:, None] * n
            prof = map_coordinates(img.astype(float), [pts[:, 1], pts[:, 0]], order=1)
            k = np.flatnonzero(np.diff(np.sign(prof - mid)))[0]
            offs.append(tau[k])
    return np.array(offs)


@pytest.mark.parametrize("angle", [0.0, 0.3, 0.8, 2.0])
def test_rendered_marker_edges_lie_on_the_projected_sides(angle):
    problem = make_problem()
    r = Renderer(problem)
    oMc = problem.start_pose * pin.exp6(pin.Motion(np.r_[0.02, -0.01, 0.1, 0.15, -0.1, angle]))
    offs = _edge_offsets(r.render_float(oMc), true_pixels(problem, oMc))
    assert abs(offs.mean()) < 0.02
    assert np.max(np.abs(offs)) < 0.12


def test_lens_moves_the_marker_where_the_distortion_model_says():
    dist = [-0.25, 0.08, 0.001, -0.001, 0.0]
    problem = make_problem(distortion=dist)
    r = Renderer(problem)
    oMc = problem.start_pose * pin.exp6(pin.Motion(np.r_[0.15, 0.1, -0.2, 0.0, 0.0, 0.4]))
    uv = true_pixels(problem, oMc)
    img = r.render_float(oMc)
    moved = r.distort_pixels(uv)
    assert np.max(np.linalg.norm(moved - uv, axis=1)) > 2.0  # the lens matters here
    # the distorted edges are curved: check crossings near the distorted corners instead of straight sides
    for c in moved:
        x, y = int(round(c[0])), int(round(c[1]))
        patch = img[y - 1:y + 2, x - 1:x + 2]
        assert patch.min() < 0.5 * (BLACK_LEVEL + WHITE_LEVEL) < patch.max()  # a corner of the marker is here
    undistorted = Renderer(make_problem()).render_float(oMc)
    assert np.abs(img - undistorted).max() > 100.0


def test_noise_has_the_requested_sigma_and_follows_the_generator():
    problem = make_problem(perception={"image_noise": 4.0})
    r = Renderer(problem)
    a = r.render(problem.start_pose, rng=np.random.default_rng(3)).astype(float)
    b = r.render(problem.start_pose, rng=np.random.default_rng(3)).astype(float)
    c = r.render(problem.start_pose, rng=np.random.default_rng(4)).astype(float)
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    corner = a[:100, :100]  # background only
    assert abs(corner.std() - 4.0) < 0.3 and abs(corner.mean() - BACKGROUND_LEVEL) < 0.3
    clean = Renderer(make_problem()).render(problem.start_pose)
    assert np.all(clean[:100, :100] == BACKGROUND_LEVEL)


def test_defocus_blur_spreads_edges_without_moving_them():
    sharp = Renderer(make_problem())
    blurred = Renderer(make_problem(perception={"blur_px": 1.5}))
    oMc = make_problem().start_pose
    a, b = sharp.render_float(oMc), blurred.render_float(oMc)
    inner = (slice(150, 330), slice(230, 410))  # the marker and its white border, no background
    grey = lambda img: np.sum((img[inner] > BLACK_LEVEL + 10) & (img[inner] < WHITE_LEVEL - 10))  # noqa: E731
    assert grey(b) > 2 * grey(a)
    offs = _edge_offsets(b, true_pixels(make_problem(), oMc))
    assert abs(offs.mean()) < 0.03


def test_motion_blur_averages_the_poses_over_the_exposure():
    problem = make_problem(perception={"exposure_s": 0.02})
    r = Renderer(problem)
    oMc = problem.start_pose
    twist = np.r_[0.0, 0.0, 0.0, 0.0, 0.0, 3.0]  # 3 rad/s about the optical axis: ~7 px at the corners
    poses = r.exposure_poses(oMc, twist)
    assert len(poses) > 4
    blurred = r.render_float(oMc, twist)
    mean_of_poses = np.mean([r.render_float(p) for p in poses], axis=0)
    assert np.allclose(blurred, mean_of_poses, atol=1e-3)
    assert np.abs(blurred - r.render_float(oMc)).max() > 50.0
    # without a twist or exposure the frame is sharp
    assert np.array_equal(Renderer(make_problem()).render_float(oMc, twist), Renderer(make_problem()).render_float(oMc))


def test_target_behind_or_through_the_camera_does_not_crash():
    problem = make_problem()
    r = Renderer(problem)
    behind = pin.SE3(pin.rpy.rpyToMatrix(np.pi, 0.0, 0.0), np.array([0.0, 0.0, -1.0]))  # looking away
    img = r.render(behind)
    assert np.all(img == BACKGROUND_LEVEL)
    grazing = pin.SE3(pin.rpy.rpyToMatrix(np.pi / 2, 0.0, 0.0), np.array([0.0, 0.0, -0.001]))  # in the plane
    img = r.render(grazing)
    assert img.shape == (480, 640) and img.dtype == np.uint8
    tilted = pin.SE3(pin.rpy.rpyToMatrix(1.2, 0.0, 0.0), np.array([0.0, 0.05, -0.05]))  # the plane crosses the view
    img = r.render_float(tilted)
    assert np.isfinite(img).all()


@pytest.mark.parametrize("dist", [None, [-0.06, 0.02, 0.0005, -0.0003, 0.0], [-0.25, 0.08, 0.001, -0.001, 0.0]])
def test_the_region_drawn_holds_the_whole_target(dist):
    """Only the region the target covers is drawn: drawing the whole frame instead changes no pixel."""
    problem = make_problem(distortion=dist, perception={"blur_px": 0.7})
    r = Renderer(problem)
    twists = [np.r_[0.0, 0.0, 0.0, 0.0, 0.0, 0.8], np.r_[0.35, 0.25, -0.3, 0.1, -0.2, 0.4],  # turned; tilted
              np.r_[0.25, 0.2, 0.0, 0.0, 0.0, 0.4], np.r_[-0.45, 0.0, 0.0, 0.0, 0.0, 0.0],  # partly out of the image
              np.r_[0.0, 0.0, 0.5, 0.0, 0.0, 0.3]]  # near: the marker 320 px wide
    for twist in twists:
        oMc = problem.start_pose * pin.exp6(pin.Motion(twist))
        full = defocus(r._draw(oMc, (0, 0, 640, 480)), 0.7)
        img = r.render_float(oMc)
        assert np.abs(img - BACKGROUND_LEVEL).max() > 50.0  # the target is in view
        assert np.abs(img - full).max() < 1e-3, twist


SKEWED = [[-0.1, -0.1, 0.0], [0.12, -0.09, 0.0], [0.1, 0.11, 0.0], [-0.09, 0.1, 0.0]]


def sampled_area_average(r: Renderer, oMc: pin.SE3, roi: tuple[int, int, int, int]) -> np.ndarray:
    """The renderer's other path over ``roi``: s² samples of the texture at the pixels an edge may touch."""
    view = r._view(oMc)
    texture = r._texture(view.z_near)
    H = r.homography(oMc, texture.texel_to_plane)
    levels, band = r._classify_by_image(oMc, H, texture, roi)
    r._sample_area(levels, band, roi, H, texture.grey)
    return levels


@pytest.mark.parametrize("pattern,points", [("aruco", SQUARE), ("aruco", SKEWED), ("dots", SQUARE)])
@pytest.mark.parametrize("dist", [None, [-0.06, 0.02, 0.0005, -0.0003, 0.0], [-0.25, 0.08, 0.001, -0.001, 0.0],
                                  [0.1, 0.0, 0.0, 0.0, 0.0]])
def test_exact_area_path_is_what_finer_area_sampling_converges_to(pattern, points, dist):
    """The fast path's exact pixel areas (``coverage.py``) against the sampled path with 4² and 8² samples a
    pixel, over turned, tilted, near, far and partly visible views: the sampled image approaches it
    (about half the difference for twice the samples a side), flat pixels agree, and edge pixels
    differ by a few grey levels at most. (The texture rounds the pattern's outer rectangle to whole
    texels, so the pixels along it are left out.)"""
    problem = make_problem(points=points, distortion=dist, perception={"pattern": pattern})
    exact, coarse, fine = Renderer(problem), Renderer(problem, supersample=4), Renderer(problem, supersample=8)
    rng = np.random.default_rng(7)
    used, mean_diff, worst = 0, np.zeros(2), 0.0
    for _ in range(12):
        twist = np.r_[rng.normal(0.0, 0.25, 3), rng.normal(0.0, 0.35, 3)]
        twist[2] = rng.uniform(-0.3, 0.6)
        oMc = problem.start_pose * pin.exp6(pin.Motion(twist))
        roi = exact._region(oMc)
        view = exact._view(oMc)
        if roi is None or view.outline is None:
            continue
        used += 1
        image = exact._draw(oMc, roi)
        x0, y0 = roi[:2]
        rectangle = view.outline[:view.polygons.rectangle] - np.array([x0, y0])
        near = np.zeros(image.shape, np.uint8)
        cv2.polylines(near, [np.rint(rectangle * 16).astype(np.int32)], True, 1, 1, cv2.LINE_8, 4)
        keep = cv2.dilate(near, np.ones((5, 5), np.uint8)) == 0
        keep[[0, -1], :] = keep[:, [0, -1]] = False  # (the sampled path cannot see an edge on the region's border)
        for i, r in enumerate((coarse, fine)):
            diff = np.abs(image - sampled_area_average(r, oMc, roi))[keep]
            edge = diff > 1e-3
            mean_diff[i] += diff[edge].mean() if edge.any() else 0.0
            if r is fine:
                worst = max(worst, float(diff.max(initial=0.0)))
    assert used >= 6
    assert worst < 6.0  # grey levels, of a contrast of 190
    assert mean_diff[1] < 0.7 * used
    assert mean_diff[1] < 0.65 * mean_diff[0]


def test_the_lens_bend_bounds_how_far_chords_stray_from_the_curved_sides():
    from vservo.perception.lens import distort_normalised
    from vservo.perception.lensmap import bend_within, lens_maps

    rng = np.random.default_rng(11)
    for dist in ([-0.06, 0.02, 0.0005, -0.0003, 0.0], [-0.25, 0.08, 0.001, -0.001, 0.0], [0.1, 0.0, 0.0, 0.0, 0.0]):
        maps = lens_maps(Renderer(make_problem(distortion=dist)).camera, np.array(dist))
        assert 0.0 < maps.r2_bend <= maps.r2_outline and np.all(np.diff(maps.bends) >= 0.0) and maps.bends[0] > 0.0
        assert bend_within(maps, 1.01 * maps.r2_bend) == np.inf
        worst = 0.0
        for _ in range(400):  # chords between points of discs the bounds hold in
            r2_disc = maps.r2_bend * rng.uniform(0.05, 1.0)
            r = np.sqrt(r2_disc * rng.uniform(0.0, 1.0, 2))
            angle = rng.uniform(0.0, 2.0 * np.pi, 2)
            a, b = r[:, None] * np.column_stack([np.cos(angle), np.sin(angle)])
            t = np.linspace(0.0, 1.0, 101)[:, None]
            curve = distort_normalised(a + t * (b - a), dist)
            chord = curve[0] + t * (curve[-1] - curve[0])
            bound = bend_within(maps, r2_disc) * float(np.sum((b - a) ** 2)) / 8.0
            worst = max(worst, float(np.max(np.linalg.norm(curve - chord, axis=1))) / bound)
        assert 0.1 < worst <= 1.0  # a bound, and not a loose one


def test_sides_are_cut_as_finely_as_the_lens_needs():
    """No lens: sides uncut. A lens: more pieces near the camera and near the image's edge, and the
    image is the one drawn with the most pieces to a fraction of a grey level (chords within 0.01 px
    of the curves)."""
    views = [np.r_[0.0, 0.0, 0.0, 0.0, 0.0, 0.3], np.r_[0.0, 0.0, 0.6, 0.1, 0.1, 0.2],
             np.r_[0.3, 0.2, 0.3, 0.0, 0.0, 0.5], np.r_[0.0, 0.0, -0.8, 0.0, 0.0, 0.0]]
    plain = Renderer(make_problem())
    for twist in views:
        view = plain._view(make_problem().start_pose * pin.exp6(pin.Motion(twist)))
        assert view.polygons is not None and view.polygons.pieces == 1 and view.polygons.rectangle == 4 * 12  # a cell
    for dist in ([-0.06, 0.02, 0.0005, -0.0003, 0.0], [-0.25, 0.08, 0.001, -0.001, 0.0]):
        problem = make_problem(distortion=dist)
        r, finest = Renderer(problem), Renderer(problem)
        finest._pieces = lambda z_near, r2: MAX_SIDE_PIECES  # type: ignore[method-assign]
        used = []
        for twist in views:
            oMc = problem.start_pose * pin.exp6(pin.Motion(twist))
            view = r._view(oMc)
            assert view.polygons is not None
            used.append(view.polygons.pieces)
            roi = r._region(oMc)
            assert np.abs(r._draw(oMc, roi) - finest._draw(oMc, roi)).max() < 0.02 * (WHITE_LEVEL - BLACK_LEVEL)
        assert used[1] > used[0] >= used[3] and used[2] > used[0], used  # nearer, or farther out: more pieces
        assert min(used) < MAX_SIDE_PIECES


def test_renderers_of_one_camera_share_its_lens_maps():
    from vservo.perception.lensmap import lens_maps
    mild = [-0.06, 0.02, 0.0005, -0.0003, 0.0]
    a, b = Renderer(make_problem(distortion=mild)), Renderer(make_problem(distortion=mild))
    assert a._lens_maps() is b._lens_maps()  # undistorting the frame once per camera, not per run
    assert not a.undistorted_grid().flags.writeable
    other = Renderer(make_problem(distortion=[-0.25, 0.08, 0.001, -0.001, 0.0]))
    assert other._lens_maps() is not a._lens_maps()
    # the map is the lens's inverse where it converges
    maps = lens_maps(a.camera, a.dist)
    uv = np.array([[5.0, 7.0], [320.0, 240.0], [633.0, 471.0]])
    ideal = maps.grid[uv[:, 1].astype(int), uv[:, 0].astype(int)].astype(float)
    assert np.allclose(a.distort_pixels(ideal), uv, atol=0.01)
