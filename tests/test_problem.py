"""Problem files: the reference problems, the loader's errors (file + key), and a fuzz of the loader."""

from __future__ import annotations

import copy
import importlib.util
import math
import tomllib
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from vservo.errors import ProblemError
from vservo.problem import SCHEMA, find_problems, load_problem, problem_from_dict

ROOT = Path(__file__).resolve().parents[1]
REFERENCE = sorted(p for d in ("seed", "visp", "rvc") for p in (ROOT / "problems" / d).glob("*.toml"))
FREE = tomllib.loads((ROOT / "problems/seed/rotz-90.toml").read_text())
ARM = {
    "camera": {"width": 640, "height": 480, "fx": 800.0, "fy": 800.0},
    "robot": {"type": "example-robot-data", "name": "ur5", "camera_frame": "tool0",
              "q0": [0.0, -1.2, 1.5, -1.9, -1.57, 0.0]},
    "target": {"points": [[0.45, 0.05, -0.2], [0.55, 0.05, -0.2], [0.55, 0.15, -0.2], [0.45, 0.15, -0.2]]},
    "goal": {"q": [0.1, -1.2, 1.5, -1.9, -1.57, 0.3]},
}


def _toml(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int | float):
        return repr(v) if math.isfinite(v) else ("inf" if v > 0 else "-inf" if v < 0 else "nan")
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, list):
        return "[" + ", ".join(_toml(x) for x in v) + "]"
    return "{ " + ", ".join(f"{k} = {_toml(x)}" for k, x in v.items()) + " }"


def write(tmp_path: Path, data: dict, name: str = "bad.toml") -> Path:
    lines = [f"{k} = {_toml(v)}" for k, v in data.items() if not isinstance(v, dict)]
    for k, v in data.items():
        if isinstance(v, dict):
            lines += [f"[{k}]"] + [f"{kk} = {_toml(vv)}" for kk, vv in v.items()]
    path = tmp_path / name
    path.write_text("\n".join(lines) + "\n")
    return path


# --- the reference problems ------------------------------------------------------------------------
@pytest.mark.parametrize("path", REFERENCE, ids=lambda p: f"{p.parent.name}/{p.stem}")
def test_reference_problems_load(path: Path) -> None:
    p = load_problem(path)
    assert p.name == path.stem and p.description
    assert p.n_points == 4 and p.robot.is_free
    margins = p.camera.margins_px(p.goal_pixels)
    start_px = p.camera.to_pixels(p.camera.project(p.start_pose, p.target_points).xy)
    assert np.all(margins > p.limits.image_margin_px)  # goal and start fully visible, inside the bound
    assert np.all(p.camera.margins_px(start_px) > p.limits.image_margin_px)


def test_find_problems_skips_generators() -> None:
    found = find_problems(ROOT / "problems")
    assert set(REFERENCE) <= set(found)
    assert not any("generate" in p.parts for p in found)


def _visp_module():
    spec = importlib.util.spec_from_file_location("visp_gen", ROOT / "problems/generate/visp.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_visp_generator_reproduces_the_committed_files(tmp_path: Path) -> None:
    mod = _visp_module()
    for path in mod.write_all(tmp_path):
        assert path.read_text() == (ROOT / "problems/visp" / path.name).read_text(), path.name


@pytest.mark.parametrize("name", ["trans-z-pure", "trans-x-pure", "rot-z-pure", "rot-x-pure", "complex", "problem"])
def test_visp_files_hold_the_inverse_of_cmo(name: str) -> None:
    mod = _visp_module()
    _, _, cMo, cdMo = mod.CASES[name]
    p = load_problem(ROOT / f"problems/visp/{name}.toml")
    for pose, oMc in ((cMo, p.start_pose), (cdMo, p.goal_pose)):
        expected = pin.SE3(pin.exp3(np.radians(pose[3:])), np.array(pose[:3], dtype=float))
        assert oMc.inverse().isApprox(expected, 1e-9)
    assert (p.camera.width, p.camera.height, p.camera.fx, p.camera.cx, p.camera.cy) == (300, 300, 500.0, 150.0, 160.0)


def test_rvc_goal_pixels_are_the_unrotated_view_from_one_metre() -> None:
    for name in ("rotz-2rad", "rotz-pi"):
        p = load_problem(ROOT / f"problems/rvc/{name}.toml")
        assert p.goal_pose.isApprox(pin.SE3(np.eye(3), np.array([0.0, 0.0, -1.0])), 1e-9)
        proj = p.camera.to_pixels(p.camera.project(p.goal_pose, p.target_points).xy)
        np.testing.assert_allclose(proj, p.goal_pixels, atol=1e-6)  # same correspondence order
    start = load_problem(ROOT / "problems/rvc/rotz-2rad.toml").start_pose
    assert pin.log3(start.rotation)[2] == pytest.approx(2.0)


# --- bad input: every error names the file and the key ---------------------------------------------
def _mutated(base: dict, edit) -> dict:
    d = copy.deepcopy(base)
    edit(d)
    return d


BAD_FREE = {
    "unknown top-level key": (lambda d: d.update(colour="red"), "colour"),
    "unknown section key": (lambda d: d["camera"].update(focal=3.0), "camera.focal"),
    "wrong type": (lambda d: d["camera"].update(fx="800"), "camera.fx"),
    "wrong type of a list": (lambda d: d["target"].update(points=[[0, 0], [1, 1], [2, 2]]), "target.points"),
    "section not a table": (lambda d: d.update(limits=3), "limits"),
    "target behind the start camera": (
        lambda d: d["start"].update(camera={"xyz": [0.0, 0.0, 1.0], "rpy": [0.0, 0.0, 0.0]}), "start.camera"),
    "target behind the goal camera": (
        lambda d: d["goal"].update(camera={"xyz": [0.0, 0.0, 0.5], "rpy": [0.0, 0.0, 0.0]}), "goal.camera"),
    "goal given zero times": (lambda d: d.update(goal={}), "goal"),
    "goal given two times": (lambda d: d["goal"].update(pixels=[[1.0, 2.0]] * 4), "goal"),
    "unknown depth policy": (lambda d: d.setdefault("sim", {}).update(depth="guess"), "sim.depth"),
    "unknown robot type": (lambda d: d["robot"].update(type="hexapod"), "robot.type"),
    "goal pixels of the wrong count": (lambda d: d.update(goal={"pixels": [[1.0, 2.0]] * 3}), "goal.pixels"),
    "arm key on the free camera": (lambda d: d["robot"].update(q0=[0.0]), "robot.q0"),
}
BAD_ARM = {
    "wrong length of q0": (lambda d: d["robot"].update(q0=[0.0] * 5), "robot.q0"),
    "unknown robot": (lambda d: d["robot"].update(name="no-such-robot"), "robot.name"),
    "unknown frame": (lambda d: d["robot"].update(camera_frame="no_such_frame"), "robot.camera_frame"),
    "unknown locked joint": (lambda d: d["robot"].update(locked_joints=["no_such_joint"]), "robot.locked_joints"),
    "q0 outside the joint limits": (lambda d: d["robot"]["q0"].__setitem__(0, 7.0), "robot.q0"),
    "goal.q outside the joint limits": (lambda d: d["goal"]["q"].__setitem__(2, -4.0), "goal.q"),
    "start camera on an arm": (lambda d: d.update(start={"camera": {"xyz": [0.0, 0.0, 0.0]}}), "start.camera"),
    "goal.q of the wrong length": (lambda d: d["goal"].update(q=[0.0]), "goal.q"),
}


def test_arm_base_problem_is_valid() -> None:
    p = problem_from_dict(copy.deepcopy(ARM))
    assert not p.robot.is_free and p.goal_q is not None


@pytest.mark.parametrize("case", sorted(BAD_FREE) + sorted(BAD_ARM))
def test_bad_input_names_file_and_key(tmp_path: Path, case: str) -> None:
    edit, key = BAD_FREE.get(case) or BAD_ARM[case]
    path = write(tmp_path, _mutated(FREE if case in BAD_FREE else ARM, edit))
    with pytest.raises(ProblemError) as info:
        load_problem(path)
    err = info.value
    assert err.file == str(path) and err.key == key, str(err)
    assert str(path) in str(err) and f"'{key}'" in str(err)
    assert err.detail  # says what was expected


def test_unreadable_and_invalid_toml(tmp_path: Path) -> None:
    with pytest.raises(ProblemError, match="cannot read"):
        load_problem(tmp_path / "missing.toml")
    bad = tmp_path / "broken.toml"
    bad.write_text("[camera\nwidth = 3\n")
    with pytest.raises(ProblemError, match="not valid TOML") as info:
        load_problem(bad)
    assert info.value.file == str(bad)


def test_overrides_are_validated_like_the_file() -> None:
    p = load_problem(ROOT / "problems/seed/rotz-90.toml", {"limits.retreat_max_m": 0.2, "sim.t_max": 3})
    assert p.limits.retreat_max_m == 0.2 and p.sim.t_max == 3.0
    assert p.with_overrides({"sim.noise_px": 1.0}).sim.noise_px == 1.0
    with pytest.raises(ProblemError) as info:
        p.with_overrides({"sim.nosie_px": 1.0})
    assert info.value.key == "sim.nosie_px"
    with pytest.raises(ProblemError) as info:
        p.with_overrides({"limits.retreat_max_m": -1.0})
    assert info.value.key == "limits.retreat_max_m"


def test_content_hash_ignores_the_path(tmp_path: Path) -> None:
    a = load_problem(write(tmp_path, FREE, "a.toml"))
    b = load_problem(write(tmp_path, FREE, "b.toml"))
    assert a.content_hash() == b.content_hash()
    assert a.content_hash() != a.with_overrides({"sim.dt": 0.02}).content_hash()


# --- fuzz: mutated problem dicts raise ProblemError or load, nothing else ---------------------------
_scalars = st.one_of(st.booleans(), st.integers(-10**6, 10**6), st.floats(allow_nan=True, allow_infinity=True),
                     st.text(max_size=8), st.none())
_values = st.recursive(_scalars, lambda c: st.one_of(st.lists(c, max_size=5),
                                                     st.dictionaries(st.text(max_size=6), c, max_size=3)),
                       max_leaves=12)
_known_keys = [(s, k) for s, keys in SCHEMA.items() for k in keys]


@st.composite
def mutated_problems(draw) -> dict:
    d = copy.deepcopy(FREE)
    for _ in range(draw(st.integers(1, 4))):
        op = draw(st.sampled_from(["set_known", "set_random", "delete", "perturb_points"]))
        if op == "set_known":
            section, key = draw(st.sampled_from(_known_keys))
            table = d if section == "" else d.setdefault(section, {}) if isinstance(d.get(section, {}), dict) else d
            table[key] = draw(_values)
        elif op == "set_random":
            target = d if draw(st.booleans()) else d.setdefault(draw(st.sampled_from(list(SCHEMA)[1:])), {})
            if isinstance(target, dict):
                target[draw(st.text(min_size=1, max_size=8))] = draw(_values)
        elif op == "delete":
            section = draw(st.sampled_from(sorted(d)))
            if isinstance(d[section], dict) and d[section] and draw(st.booleans()):
                d[section].pop(draw(st.sampled_from(sorted(d[section]))))
            else:
                d.pop(section)
        else:  # geometric edge cases: degenerate, collinear or far targets, goal pixels
            pts = draw(st.lists(st.lists(st.floats(-3, 3), min_size=3, max_size=3), min_size=3, max_size=6))
            d["target"] = {"points": pts}
            if draw(st.booleans()):
                d["goal"] = {"pixels": draw(st.lists(st.lists(st.floats(-1e4, 1e4), min_size=2, max_size=2),
                                                     min_size=len(pts), max_size=len(pts)))}
    return d


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(mutated_problems())
def test_fuzz_loader_raises_only_problem_error(data: dict) -> None:
    try:
        p = problem_from_dict(data)
    except ProblemError as exc:
        assert exc.key is None or isinstance(exc.key, str)
        return
    assert np.all(np.isfinite(p.goal_pixels)) and np.all(p.goal_depth > 0)
