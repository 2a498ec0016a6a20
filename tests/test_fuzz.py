"""Property-based fuzz (issue 11.10): problem files, CLI parameters and the step API.

Each property runs a bounded number of examples (see ``settings``) so the whole file takes seconds:
per run it tries 200 problem files, 150 controller parameter sets, 25 ``vservo run`` command lines
and 300 step-API frames (675 inputs). Set ``VSERVO_FUZZ_SCALE`` (e.g. 10) to try more locally.
"""

from __future__ import annotations

import copy
import json
import math
import os
import tomllib
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from vservo import load_problem, make_controller
from vservo.cli import main, parse_param
from vservo.controllers import available_controllers
from vservo.errors import InputError, ProblemError
from vservo.problem import MAX_STEPS, SCHEMA, problem_from_dict

ROOT = Path(__file__).resolve().parents[1]
SCALE = int(os.environ.get("VSERVO_FUZZ_SCALE", "1"))
FREE = tomllib.loads((ROOT / "problems/seed/rotz-90.toml").read_text())
ARM = tomllib.loads((ROOT / "problems/arms/panda-rotz.toml").read_text())
FAST = str(ROOT / "problems/visp/trans-x-pure.toml")


def _settings(n: int):
    return settings(max_examples=n * SCALE, deadline=None, derandomize=SCALE == 1,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much,
                                           HealthCheck.function_scoped_fixture])


# --- values ----------------------------------------------------------------------------------------
_floats = st.one_of(st.floats(allow_nan=True, allow_infinity=True),
                    st.sampled_from([0.0, -0.0, 1e-12, 1e-5, 0.5, 1.0, 240.0, 241.0, 3.0, 1e9, 1e200, 1e308, -1.0]))
_ints = st.one_of(st.integers(-2**63, 2**63 - 1), st.sampled_from([-1, 0, 1, 2, 10**9]))
_scalars = st.one_of(st.booleans(), _ints, _floats, st.text(max_size=6))
_values = st.recursive(_scalars, lambda c: st.one_of(st.lists(c, max_size=8),
                                                     st.dictionaries(st.text(max_size=5), c, max_size=3)),
                       max_leaves=10)
_known = [(s, k) for s, keys in SCHEMA.items() for k in keys]


def _typed_value(section: str, key: str):
    """Values of roughly the right shape for a key, so that range and feasibility checks are reached."""
    base = (FREE if section in FREE or section == "" else ARM).get(section, {}) if section else FREE
    cur = base.get(key) if isinstance(base, dict) else None
    if isinstance(cur, list) and cur and isinstance(cur[0], list):
        return st.lists(st.lists(_floats, min_size=len(cur[0]), max_size=len(cur[0])), min_size=1, max_size=6)
    if isinstance(cur, list):
        return st.lists(_floats, min_size=max(0, len(cur) - 1), max_size=len(cur) + 1)
    if isinstance(cur, dict):
        return st.fixed_dictionaries({k: st.lists(_floats, min_size=3, max_size=3) for k in cur})
    return st.one_of(_floats, _ints)


@st.composite
def problem_dicts(draw) -> dict:
    d = copy.deepcopy(draw(st.sampled_from([FREE, ARM])))
    for _ in range(draw(st.integers(1, 3))):
        section, key = draw(st.sampled_from(_known))
        value = draw(st.one_of(_typed_value(section, key), _values))
        if section == "":
            d[key] = value
        elif isinstance(d.setdefault(section, {}), dict):
            d[section][key] = value
    return d


def _toml(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return repr(v) if math.isfinite(v) else ("nan" if math.isnan(v) else "inf" if v > 0 else "-inf")
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list):
        return "[" + ", ".join(_toml(x) for x in v) + "]"
    return "{ " + ", ".join(f"{json.dumps(k)} = {_toml(x)}" for k, x in v.items()) + " }"


def _file_text(d: dict) -> str:
    lines = [f"{json.dumps(k)} = {_toml(v)}" for k, v in d.items() if not isinstance(v, dict)]
    for k, v in d.items():
        if isinstance(v, dict):
            lines += [f"[{json.dumps(k)}]"] + [f"{json.dumps(kk)} = {_toml(vv)}" for kk, vv in v.items()]
    return "\n".join(lines) + "\n"


# --- problem files -----------------------------------------------------------------------------------
@_settings(170)
@given(problem_dicts())
def test_fuzz_problem_files_load_sane_or_raise_problem_error_naming_a_key(tmp_path_factory, data: dict) -> None:
    path = tmp_path_factory.mktemp("fuzz") / "p.toml"
    path.write_text(_file_text(data))
    try:
        p = load_problem(path)
    except ProblemError as exc:
        assert exc.file == str(path)
        assert exc.key is None or exc.key.split(".")[0] in SCHEMA or exc.key in SCHEMA[""] or "." not in exc.key
        assert exc.detail
        event("refused")
        return
    event("loaded")
    assert np.all(np.isfinite(p.goal_pixels)) and np.all(p.goal_depth > 0) and np.all(np.isfinite(p.q0))
    assert p.sim.t_max / p.sim.dt <= MAX_STEPS + 1
    assert p.limits.image_margin_px < min(p.camera.width, p.camera.height) / 2
    assert 0 <= p.camera.cx <= p.camera.width and math.isfinite(p.sim.focal_error)
    assert p.sim.seed >= 0 and np.all(np.abs(p.target_points) <= 1e4)
    # the loaded problem runs a few steps of the classic law with a finite command
    c = make_controller("ibvs")
    c.reset(p)
    proj = p.camera.project(p.start_pose, p.target_points)
    u = c.step(p.camera.to_pixels(proj.xy), p.q0, proj.depth)
    assert u.shape == (p.robot.nv,) and np.all(np.isfinite(u))


@_settings(30)
@given(st.binary(min_size=1, max_size=6), st.integers(0, 400))
def test_fuzz_bytes_in_a_problem_file(tmp_path_factory, junk: bytes, at: int) -> None:
    raw = (ROOT / "problems/seed/rotz-90.toml").read_bytes()
    at = min(at, len(raw))
    path = tmp_path_factory.mktemp("bytes") / "p.toml"
    path.write_bytes(raw[:at] + junk + raw[at:])
    try:
        load_problem(path)
    except ProblemError as exc:
        assert exc.file == str(path)


# --- controller parameters ---------------------------------------------------------------------------
_CONTROLLERS = sorted(available_controllers())
_param_text = st.one_of(_floats.map(_toml), _ints.map(str), st.sampled_from(["true", "fast", '"osqp"', "[1]", "",
                                                                             "nan", "-inf", "1e400", "{a=1}"]))


@_settings(150)
@given(st.sampled_from(_CONTROLLERS), st.data())
def test_fuzz_controller_parameters_are_valid_or_refused(name: str, data) -> None:
    spec = available_controllers()[name].param_spec()
    keys = data.draw(st.lists(st.sampled_from(sorted(spec) + ["nosuch"]), min_size=1, max_size=3, unique=True))
    try:
        params = dict(parse_param(f"{k}={data.draw(_param_text)}") for k in keys)
        c = make_controller(name, **params)
    except InputError:
        return
    for k, v in c.params.items():
        if isinstance(v, float):
            assert math.isfinite(v), (k, v)
        p = spec[k]
        if p.minimum is not None and isinstance(v, int | float):
            assert v >= p.minimum


@_settings(25)
@given(st.sampled_from(["ibvs", "partitioned", "pbvs"]), st.sampled_from(["gain", "gain_z", "damping", "smooth_start",
                                                                         "max_failures", "nosuch"]), _param_text)
def test_fuzz_run_command_line_exits_0_or_2_with_strict_json(capsys, name: str, key: str, text: str) -> None:
    code = main(["run", FAST, "-c", name, "-p", f"{key}={text}", "--json"])
    out, err = capsys.readouterr()
    assert code in (0, 2), err
    if code == 0:
        json.loads(out, parse_constant=lambda c: pytest.fail(f"non-JSON constant {c}"))
    else:
        assert err.startswith("vservo: error: ") and len(err.strip().splitlines()) == 1


# --- the step API ------------------------------------------------------------------------------------
PROBLEMS = {"free": load_problem(ROOT / "problems/visp/complex.toml"), "panda": problem_from_dict(ARM)}
PROBLEMS["free-estimated"] = PROBLEMS["free"].with_overrides({"sim.depth": "estimated"})
_CONTROLLERS_SERVED = {(n, k): None for n in ("ibvs", "partitioned", "pbvs") for k in PROBLEMS}


def _controller(name: str, key: str):
    c = _CONTROLLERS_SERVED.get((name, key))
    if c is None:
        c = make_controller(name)
        _CONTROLLERS_SERVED[(name, key)] = c
    c.reset(PROBLEMS[key])
    return c


_cell = st.one_of(st.floats(-1e4, 1e4), st.just(math.nan), st.just(math.inf), st.just(-math.inf))


@st.composite
def frames(draw):
    key = draw(st.sampled_from(sorted(PROBLEMS)))
    p = PROBLEMS[key]
    n = p.n_points
    proj = p.camera.project(p.start_pose, p.target_points)
    px = p.camera.to_pixels(proj.xy)
    depth = proj.depth.copy()
    kind = draw(st.sampled_from(["perturb", "random", "shape", "q"]))
    q: object = p.q0.copy()
    if kind == "perturb":  # some rows lost, noisy, or with bad depths
        for i in draw(st.lists(st.integers(0, n - 1), max_size=n)):
            px[i] = draw(st.sampled_from([[math.nan, math.nan], [math.nan, 1.0], [px[i][0] + 5, px[i][1]]]))
        for i in draw(st.lists(st.integers(0, n - 1), max_size=2)):
            depth[i] = draw(st.sampled_from([0.0, -1.0, math.nan, math.inf, 1e-9]))
    elif kind == "random":
        px = np.array(draw(st.lists(st.lists(_cell, min_size=2, max_size=2), min_size=n, max_size=n)))
        depth = np.array(draw(st.lists(_cell, min_size=n, max_size=n)))
    elif kind == "shape":
        rows = draw(st.integers(0, n + 2))
        px = np.zeros((rows, draw(st.integers(1, 3))))
    else:
        q = draw(st.one_of(st.lists(st.floats(-3, 3), min_size=p.robot.nq - 1, max_size=p.robot.nq + 1),
                           st.just(list(p.q0)), st.just([math.nan] * p.robot.nq)))
    return key, px, depth, q


@_settings(300)
@given(st.sampled_from(["ibvs", "partitioned", "pbvs"]), frames())
def test_fuzz_step_api_returns_finite_commands_or_a_value_error(name: str, frame) -> None:
    key, px, depth, q = frame
    p = PROBLEMS[key]
    c = _controller(name, key)
    try:
        u = c.step(px, q, depth)
    except ValueError as exc:
        assert "expected" in str(exc)
        event("ValueError")
        return
    event("unusable frame" if c.last_info.unusable else "command")
    assert u.shape == (p.robot.nv,) and np.all(np.isfinite(u))
    if p.sim.depth == "estimated" or name == "partitioned" or np.isfinite(p.actuator_limits.acceleration).any():
        # the depth estimate, the partitioned law's segment (hysteresis) and the acceleration limit (the
        # change from the last command) carry history: a good frame gives a finite command
        proj = p.camera.project(p.start_pose, p.target_points)
        assert np.all(np.isfinite(c.step(p.camera.to_pixels(proj.xy), p.q0, proj.depth)))
        assert c.ctx.estimator is None or np.all(np.isfinite(c.ctx.estimator.depth))
        return
    # a good frame after this one gives the command of a fresh controller on that frame
    proj = p.camera.project(p.start_pose, p.target_points)
    good = p.camera.to_pixels(proj.xy)
    u_good = c.step(good, p.q0, proj.depth)
    ref = make_controller(name)
    ref.reset(p)
    np.testing.assert_allclose(u_good, ref.step(good, p.q0, proj.depth), rtol=1e-5, atol=1e-8)
