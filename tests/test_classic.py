"""Textbook behaviour of the classic laws (seed §11.5-11.7, ViSP's cases); closed-loop runs are slow."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

from vservo import load_problem, make_controller, simulate
from vservo.problem import problem_from_dict

ROOT = Path(__file__).resolve().parents[1]
SEED = ROOT / "problems/seed"
VISP = ROOT / "problems/visp"


def max_distance_to_segment_px(traj) -> float:
    """Largest distance of any feature from the straight segment joining its start and goal."""
    a, b = traj.pixels[0], traj.problem.goal_pixels
    d = b - a
    rel = traj.pixels - a
    cross = np.abs(rel[..., 0] * d[:, 1] - rel[..., 1] * d[:, 0]) / np.linalg.norm(d, axis=1)
    return float(np.nanmax(cross))


def radius_spread(traj) -> float:
    """Largest relative spread (max - min) / mean of a feature's distance to the principal point."""
    cam = traj.problem.camera
    r = np.linalg.norm(traj.pixels - np.array([cam.cx, cam.cy]), axis=-1)
    return float(np.max((r.max(axis=0) - r.min(axis=0)) / r.mean(axis=0)))


@pytest.mark.parametrize("gain", [1.0, 2.5])
def test_error_decays_exponentially_at_rate_gain(gain: float) -> None:
    """3 points, true depths, free camera: L is square, so e(t) = e(0) exp(-gain t) componentwise
    (up to the Euler discretisation of the loop)."""
    data = {
        "camera": {"width": 640, "height": 480, "fx": 800.0, "fy": 800.0},
        "target": {"points": [[-0.1, -0.05, 0.0], [0.12, -0.08, 0.02], [0.02, 0.11, -0.03]]},
        "start": {"camera": {"xyz": [0.03, -0.02, -1.0], "rpy": [0.05, -0.04, 0.1]}},
        "goal": {"camera": {"xyz": [0.0, 0.0, -0.9], "rpy": [0.0, 0.0, 0.0]}},
        "sim": {"dt": 0.002, "t_max": 1.5 / gain, "tol_px": 1e-6},
    }
    p = problem_from_dict(data)
    traj = simulate(p, make_controller("ibvs", gain=gain))
    assert traj.status == "timeout"
    e = (traj.pixels - p.goal_pixels).reshape(len(traj.t), -1)
    predicted = e[0] * np.exp(-gain * traj.t)[:, None]
    scale = np.abs(e[0]).max()
    assert scale > 20.0  # a real displacement
    assert np.max(np.abs(e - predicted)) < 0.01 * scale
    assert np.allclose(e[-1] / e[0], np.exp(-1.5), rtol=0.02)


@pytest.mark.slow
def test_rotation_about_the_optical_axis_straight_lines_and_retreat() -> None:
    """Seed Fig. 11.7: the classic law with the current L moves the points on straight lines, and the
    camera retreats along its optical axis."""
    traj = simulate(load_problem(SEED / "rotz-90.toml"), make_controller("ibvs"))
    m = traj.metrics
    assert m.status == "converged"
    assert max_distance_to_segment_px(traj) < 1.0  # straight lines, in a 160 px wide motion
    assert m.max_retreat_m > 0.3  # the camera backs off by more than a third of the distance
    vz = traj.twist[:, 2]
    assert vz.min() < -0.1 and vz.max() > 0.1  # backs away, then comes back (Fig. 11.7 d)
    assert np.abs(traj.twist[:, [0, 1, 3, 4]]).max() < 1e-6  # nothing along or about x and y


@pytest.mark.slow
def test_rotation_by_pi_classic_law_does_not_converge() -> None:
    """Seed Fig. 11.8: the straight lines pass through the image centre, which needs an infinite retreat."""
    traj = simulate(load_problem(SEED / "rotz-180.toml"), make_controller("ibvs"))
    m = traj.metrics
    assert m.status in ("timeout", "diverged", "feature_lost")
    assert m.max_retreat_m > 10.0
    retreat = traj.retreat_m
    assert np.all(np.diff(retreat) >= 0) and retreat[-1] > 100 * retreat[10]  # it grows all along
    assert max_distance_to_segment_px(traj) < 1.0


@pytest.mark.slow
@pytest.mark.parametrize("name", ["seed/rotz-180-partitioned", "seed/rotz-90", "visp/rot-z-pure", "rvc/rotz-pi"])
def test_partitioned_law_turns_without_retreat(name: str) -> None:
    """Seed Figs. 11.9-11.10: the partitioned law converges on a rotation by pi with (almost) no
    retreat, the points moving on circles about the image centre."""
    traj = simulate(load_problem(ROOT / f"problems/{name}.toml"), make_controller("partitioned"))
    m = traj.metrics
    assert m.status == "converged" and m.converged
    assert m.max_retreat_m < 1e-3
    assert radius_spread(traj) < 0.01
    assert np.abs(traj.camera_position - traj.camera_position[0]).max() < 1e-3


@pytest.mark.slow
def test_partitioned_law_is_robust_to_pixel_noise_on_a_small_target() -> None:
    """Regression: with the exact L_xy^+ the camera tilt grows at ~100/s on this case, so noise made
    the camera swing about the target (path ~3 m) and the run time out; the damped inverse holds."""
    p = load_problem(SEED / "rotz-180-partitioned.toml", {"sim.noise_px": 0.5})
    m = simulate(p, make_controller("partitioned")).metrics
    assert m.status == "converged" and m.camera_path_m < 0.1 and m.max_retreat_m < 5e-3
    exact = simulate(p, make_controller("partitioned", damping=0.0)).metrics
    assert exact.camera_path_m > 1.0  # what the damping prevents


def test_partitioned_tilt_dynamics_are_damped() -> None:
    """Linearised orbit (tilt) dynamics halfway through the pi rotation: the exact pseudo-inverse has an
    unstable pair of eigenvalues of order +100/s, the damped law below 1/s."""
    p = load_problem(SEED / "rotz-180-partitioned.toml")
    base = p.goal_pose * pin.SE3(pin.rpy.rpyToMatrix(0, 0, np.pi / 2), np.zeros(3))
    depth = p.camera.transform(base, p.target_points.mean(axis=0)[None])[0, 2]

    def orbit_rates(ctrl, oMc):
        ctrl.reset(p)
        proj = p.camera.project(oMc, p.target_points)
        return ctrl.step(p.camera.to_pixels(proj.xy), pin.SE3ToXYZQUAT(oMc), proj.depth)[3:5]

    def max_real_eig(ctrl) -> float:
        J = np.zeros((2, 2))
        h = 1e-6
        for k in range(2):  # orbit about the target centre: w = e_k, v = -w x (0, 0, Z)
            w = np.eye(3)[k]
            xi = np.concatenate([-np.cross(w, [0, 0, depth]), w])
            J[:, k] = (orbit_rates(ctrl, base * pin.exp6(pin.Motion(h * xi))) - orbit_rates(ctrl, base)) / h
        return float(np.linalg.eigvals(J).real.max())

    assert max_real_eig(make_controller("partitioned", damping=0.0)) > 50.0
    assert max_real_eig(make_controller("partitioned")) < 1.0


@pytest.mark.slow
def test_mean_interaction_matrix_turns_a_pure_rotation_without_retreat() -> None:
    traj = simulate(load_problem(SEED / "rotz-90.toml"), make_controller("ibvs", interaction="mean"))
    m = traj.metrics
    assert m.status == "converged" and m.converged
    assert m.max_retreat_m < 1e-6 and m.camera_path_m < 1e-6  # a pure rotation of the camera
    assert radius_spread(traj) < 1e-6  # the points move on circles


@pytest.mark.slow
def test_pbvs_converges_on_visp_complex() -> None:
    m = simulate(load_problem(VISP / "complex.toml"), make_controller("pbvs")).metrics
    assert m.status == "converged" and m.converged


@pytest.mark.slow
def test_pbvs_moves_the_camera_on_a_straight_line() -> None:
    traj = simulate(load_problem(VISP / "trans-x-pure.toml"), make_controller("pbvs"))
    pos = traj.camera_position
    chord = pos[-1] - pos[0]
    off = np.linalg.norm(np.cross(pos - pos[0], chord), axis=1) / np.linalg.norm(chord)
    assert traj.status == "converged" and off.max() < 1e-6


@pytest.mark.slow
@pytest.mark.parametrize("name, prior_error", [("trans-x-pure", 0.0), ("trans-z-pure", 1 / 3), ("complex", 0.23)])
def test_depth_estimator_converges_to_the_true_depths(name: str, prior_error: float) -> None:
    """sim.depth = "estimated": started from the desired depths, the estimate reaches the true depths
    within a few steps once the camera translates, and follows them as they change."""
    p = load_problem(VISP / f"{name}.toml", {"sim.depth": "estimated"})
    traj = simulate(p, make_controller("ibvs"))
    assert traj.status == "converged"
    rel = np.abs(traj.depth_used / traj.depth[:-1] - 1.0).max(axis=1)
    assert rel[0] == pytest.approx(prior_error, abs=0.01)
    assert rel[10:].max() < 5e-3
