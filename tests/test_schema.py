"""The declarative problem model: one place per key, its JSON Schema, and shared value checks."""

from __future__ import annotations

import json
import math
import tomllib
from pathlib import Path

import jsonschema
import pytest

from vservo.cli import main
from vservo.controllers.base import Param
from vservo.errors import ParameterError, ProblemError
from vservo.problem import CHOICES, SCHEMA, apply_overrides, check_value, find_problems, key_kind
from vservo.schema_export import json_schema

ROOT = Path(__file__).resolve().parents[1]
SCHEMA_FILE = ROOT / "docs/problem.schema.json"


def test_committed_json_schema_is_current() -> None:
    committed = json.loads(SCHEMA_FILE.read_text())
    assert committed == json_schema(), "regenerate with: vservo schema -o docs/problem.schema.json"


def test_schema_command_prints_strict_json(capsys) -> None:
    assert main(["schema"]) == 0
    out = capsys.readouterr().out
    assert json.loads(out, parse_constant=lambda c: pytest.fail(f"non-JSON constant {c}")) == json_schema()


def test_every_shipped_problem_file_validates_against_the_json_schema() -> None:
    validator = jsonschema.Draft202012Validator(json_schema())
    files = find_problems(ROOT / "problems")
    assert len(files) > 50
    for path in files:
        errors = list(validator.iter_errors(tomllib.loads(path.read_text())))
        assert not errors, (path, errors[0].message)


def test_json_schema_refuses_what_the_loader_refuses() -> None:
    validator = jsonschema.Draft202012Validator(json_schema())
    data = tomllib.loads((ROOT / "problems/seed/rotz-90.toml").read_text())
    for section, key, value in (("camera", "focal", 3.0), ("sim", "depth", "guess"), ("sim", "seed", -1),
                                ("robot", "q0", [0.0])):
        bad = json.loads(json.dumps(data))
        bad.setdefault(section, {})[key] = value
        assert not validator.is_valid(bad), (section, key)


def test_schema_table_lists_every_documented_key() -> None:
    expected = {
        "camera": {"width", "height", "fx", "fy", "cx", "cy", "distortion"},
        "robot": {"type", "name", "urdf", "camera_frame", "camera_mount", "q0", "locked_joints", "velocity_max",
                  "acceleration_max", "jerk_max", "cartesian_velocity_max"},
        "limits": {"image_margin_px", "retreat_max_m", "joint_margin_rad", "v_max", "w_max", "view_angle_max_deg"},
        "task": {"features"},
        "sim": {"dt", "t_max", "tol_px", "noise_px", "depth", "seed", "focal_error", "principal_error_px",
                "mount_error", "max_missing_frames"},
        "plant": {"actuator", "latency_steps", "tracking_time_constant_s", "substeps", "model", "robot_rate_hz"},
        "perception": {"mode", "pattern", "dictionary", "marker_id", "dot_radius_m", "detector", "image_noise",
                       "blur_px", "exposure_s", "distortion"},
    }
    for section, keys in expected.items():
        assert set(SCHEMA[section]) == keys, section
    assert CHOICES["sim.depth"] == ("current", "desired", "estimated")
    assert CHOICES["plant.actuator"] == ("ideal", "clip", "fault")
    assert key_kind("sim.nosie_px") is None and key_kind("limits.retreat_max_m")


@pytest.mark.parametrize(("dotted", "value"), [
    ("sim.seed", -1), ("sim.dt", math.nan), ("sim.dt", 1e-12), ("sim.t_max", math.inf), ("camera.cx", 1e308),
    ("sim.focal_error", 1e300), ("sim.noise_px", math.inf), ("limits.joint_margin_rad", math.inf),
    ("plant.substeps", 10**9), ("plant.actuator", "teleport"), ("robot.velocity_max", [math.nan]),
    ("sim.max_missing_frames", 0), ("camera.width", True), ("target.points", [[1e200, 0.0, 0.0]] * 3),
])
def test_check_value_refuses_out_of_range_values(dotted: str, value) -> None:
    with pytest.raises(ProblemError) as info:
        check_value(dotted, value, "spec.toml")
    assert info.value.key == dotted and info.value.file == "spec.toml" and "expected" in info.value.detail


def test_overrides_store_floats_as_floats() -> None:
    out = apply_overrides({}, {"sim.t_max": 3, "limits.retreat_max_m": math.inf, "sim.mount_error": {"xyz": [0, 0, 1]}})
    assert out["sim"]["t_max"] == 3.0 and isinstance(out["sim"]["t_max"], float)
    assert out["sim"]["mount_error"] == {"xyz": [0, 0, 1]}


def test_params_share_the_value_checks() -> None:
    p = Param(1.0, "a gain", minimum=0.0, maximum=10.0)
    assert p.coerce("c", "gain", 2) == 2.0 and isinstance(p.coerce("c", "gain", 2), float)
    for bad in (math.nan, math.inf, -1.0, 11.0, "1", True):
        with pytest.raises(ParameterError, match=r"expected float \(finite, >= 0.0, <= 10.0\)"):
            p.coerce("c", "gain", bad)
    assert Param(3, "n", minimum=1).coerce("c", "n", 4) == 4
    with pytest.raises(ParameterError, match="expected int"):
        Param(3, "n", minimum=1).coerce("c", "n", 4.0)
    with pytest.raises(ParameterError, match="one of a, b"):
        Param("a", "s", ("a", "b")).coerce("c", "s", "z")
