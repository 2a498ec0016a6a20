"""The problem library: generators are deterministic, every generated problem is a sound start, suites resolve."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from vservo.cli import main
from vservo.errors import ProblemError
from vservo.problem import load_problem
from vservo.suites import STANDARD, SUITES, suite_counts, suite_files

ROOT = Path(__file__).resolve().parents[1]
PROBLEMS = ROOT / "problems"
GENERATORS = {"gans.py": "gans", "montecarlo.py": "montecarlo", "arms_extra.py": "arms-extra",
              "constrained.py": "constrained"}


@pytest.mark.parametrize("script, folder", sorted(GENERATORS.items()))
def test_generator_rewrites_the_committed_files_byte_for_byte(script, folder, tmp_path):
    subprocess.run([sys.executable, str(PROBLEMS / "generate" / script), "--out", str(tmp_path)], check=True,
                   capture_output=True, text=True, timeout=300)
    fresh = {p.name: p.read_bytes() for p in (tmp_path / folder).glob("*.toml")}
    committed = {p.name: p.read_bytes() for p in (PROBLEMS / folder).glob("*.toml")}
    assert fresh, f"{script} wrote nothing"
    assert sorted(fresh) == sorted(committed)
    changed = [name for name in fresh if fresh[name] != committed[name]]
    assert not changed, f"{script} changes {changed}: re-run it and commit, or make it deterministic"


def _generated() -> list[Path]:
    return sorted(p for folder in GENERATORS.values() for p in (PROBLEMS / folder).glob("*.toml"))


def test_gans_series_covers_0_to_180_deg_and_optical_axis_translation():
    rot = sorted(p.stem for p in (PROBLEMS / "gans").glob("gans-rotz-*.toml"))
    assert rot == [f"gans-rotz-{a:03d}" for a in range(0, 181, 15)]
    for a in (0, 90, 180):
        p = load_problem(PROBLEMS / "gans" / f"gans-rotz-{a:03d}.toml")
        rel = p.goal_pose.inverse() * p.start_pose
        # A pure rotation about the optical axis by a.
        assert np.allclose(rel.translation, 0.0, atol=1e-9)
        angle = np.degrees(np.arctan2(rel.rotation[1, 0], rel.rotation[0, 0]))
        assert abs((angle - a + 180) % 360 - 180) < 1e-6
        assert np.allclose(rel.rotation[:, 2], [0, 0, 1], atol=1e-9)
    tz = sorted((PROBLEMS / "gans").glob("gans-tz-*.toml"))
    assert len(tz) >= 5
    for path in tz:
        p = load_problem(path)
        rel = p.goal_pose.inverse() * p.start_pose
        assert np.allclose(rel.rotation, np.eye(3)) and np.allclose(rel.translation[:2], 0.0)
        assert abs(rel.translation[2]) > 0.1


@pytest.mark.parametrize("path", _generated(), ids=lambda p: f"{p.parent.name}/{p.stem}")
def test_generated_problem_is_a_sound_start(path):
    p = load_problem(path)
    cam = p.camera
    proj = cam.project(p.start_pose, p.target_points)
    assert proj.all_in_front
    margin = cam.margins_px(cam.to_pixels(proj.xy)).min()
    assert margin >= p.limits.image_margin_px
    assert cam.margins_px(p.goal_pixels).min() >= p.limits.image_margin_px
    iq, _ = p.robot.bounded_joints
    if iq.size:
        lo = p.robot.position_lower[iq] + p.limits.joint_margin_rad
        hi = p.robot.position_upper[iq] - p.limits.joint_margin_rad
        assert np.all(p.q0[iq] >= lo) and np.all(p.q0[iq] <= hi)
        assert np.all(p.goal_q[iq] >= lo) and np.all(p.goal_q[iq] <= hi)


def test_montecarlo_set_is_on_the_free_camera_panda_and_ur5_with_the_benchmark_camera():
    files = sorted((PROBLEMS / "montecarlo").glob("*.toml"))
    kinds = {f.stem.split("-mc-")[0] for f in files}
    assert kinds == {"free", "panda", "ur5"}
    starts = set()
    for f in files:
        p = load_problem(f)
        assert (p.camera.width, p.camera.height) == (640, 480)
        assert p.limits.image_margin_px == 10.0 and np.isfinite(p.limits.retreat_max_m)
        starts.add(tuple(np.round(p.q0, 6)))
    assert len(starts) == len(files)  # every start differs


def test_arm_extra_problems_are_near_a_joint_limit_or_the_image_border_on_three_arms():
    arms = set()
    for f in sorted((PROBLEMS / "arms-extra").glob("*.toml")):
        p = load_problem(f)
        arms.add(p.data["robot"]["name"])
        iq, _ = p.robot.bounded_joints
        if "joint-limit" in p.tags:
            hi = p.robot.position_upper[iq] - p.limits.joint_margin_rad
            lo = p.robot.position_lower[iq] + p.limits.joint_margin_rad
            assert np.min(np.minimum(p.goal_q[iq] - lo, hi - p.goal_q[iq])) < 0.1
        else:
            assert "image-border" in p.tags
            uv = p.camera.to_pixels(p.camera.project(p.start_pose, p.target_points).xy)
            assert p.limits.image_margin_px < p.camera.margins_px(uv).min() <= 25.0
    assert {"panda", "ur5"} <= arms and len(arms) >= 3


def test_suites_resolve_to_existing_problem_files():
    assert {"seed", "visp", "standard", "arms", "full"} <= set(SUITES)
    full = set(suite_files("full", PROBLEMS))
    std = suite_files("standard", PROBLEMS)
    assert [p.relative_to(PROBLEMS).as_posix() for p in std] == list(STANDARD)
    assert 15 <= len(std) <= 20 and set(std) <= full
    for name in SUITES:
        files = suite_files(name, PROBLEMS)
        assert len(files) == len(set(files))
        for f in files:
            load_problem(f)
    arms = suite_files("arms", PROBLEMS)
    assert all(not load_problem(f).robot.is_free for f in arms)
    assert not any("generate" in f.parts for f in full)


def test_suite_errors_name_the_suite_or_the_missing_file(tmp_path):
    with pytest.raises(ProblemError, match="unknown suite 'nope'"):
        suite_files("nope")
    (tmp_path / "seed").mkdir()
    with pytest.raises(ProblemError, match="suite 'standard' names this file but it does not exist"):
        suite_files("standard", tmp_path)
    assert suite_counts(tmp_path)["standard"] == -1 and suite_counts(tmp_path)["seed"] == 0


def test_problems_command_lists_the_suites_with_counts(capsys, monkeypatch):
    monkeypatch.chdir(ROOT)
    assert main(["problems"]) == 0
    out = capsys.readouterr().out
    counts = suite_counts()
    for name in ("seed", "visp", "standard", "arms", "full"):
        assert f"{name} ({counts[name]})" in out
