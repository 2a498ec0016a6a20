"""Bad plant input (issue 10.7): each names the file, the key and the expectation, and `vservo run` exits 2."""

from __future__ import annotations

from pathlib import Path

import pytest

from vservo.cli import main

ROOT = Path(__file__).resolve().parents[1]
FREE = (ROOT / "problems/seed/rotz-90.toml").read_text()
ARM = (ROOT / "problems/arms/panda-rotz.toml").read_text()


def _with(text: str, section: str, line: str) -> str:
    """The problem text with ``line`` added to its [section] (created at the end if absent)."""
    header = f"[{section}]\n"
    if header in text:
        return text.replace(header, header + line + "\n", 1)
    return text + f"\n{header}{line}\n"


CASES = [
    (FREE, "robot", "velocity_max = [0.5, 0.5, 0.5]", "robot.velocity_max", "expected 6 values (vx vy vz wx wy wz)"),
    (ARM, "robot", "acceleration_max = [10.0, 10.0]", "robot.acceleration_max", "expected 7 values (one per joint"),
    (ARM, "robot", "jerk_max = [1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0]", "robot.jerk_max", "expected 7 values"),
    (FREE, "robot", "velocity_max = [0.5, 0.5, 0.0, 1.0, 1.0, 1.0]", "robot.velocity_max", "positive numbers"),
    (ARM, "robot", "acceleration_max = [10.0, -1.0, 10.0, 10.0, 10.0, 10.0, 10.0]", "robot.acceleration_max",
     "positive numbers"),
    (FREE, "plant", 'actuator = "saturate"', "plant.actuator", "expected one of 'ideal', 'clip', 'fault'"),
    (FREE, "plant", "latency_steps = -1", "plant.latency_steps", "expected an integer in [0, 1000]"),
    (FREE, "plant", "substeps = 0", "plant.substeps", "expected an integer in [1, 1000]"),
    (FREE, "plant", "tracking_time_constant_s = -0.01", "plant.tracking_time_constant_s",
     "expected a number in [0, 1000]"),
    (FREE, "plant", 'model = "bullet"', "plant.model", "expected one of 'kinematic', 'mujoco'"),
]


@pytest.mark.parametrize(("text", "section", "line", "key", "expectation"), CASES,
                         ids=[c[3] + ":" + c[2].split("=")[1].strip()[:12] for c in CASES])
def test_bad_plant_input_exits_2_naming_file_key_and_expectation(text, section, line, key, expectation, tmp_path,
                                                                 capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text(_with(text, section, line))
    assert main(["run", str(bad), "--controller", "ibvs"]) == 2
    err = capsys.readouterr().err
    assert str(bad) in err and f"'{key}'" in err and expectation in err, err
