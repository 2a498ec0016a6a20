"""The twin's choice of offscreen OpenGL backend: the user's MUJOCO_GL wins, else one that opens here."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _env(changes: dict[str, str]) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "PYOPENGL_PLATFORM", "DISPLAY")}
    env.update(changes)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT / "src"), env.get("PYTHONPATH", "")])
    return env


def _choose_in_fresh_process(env_changes: dict[str, str]) -> str:
    env = _env(env_changes)
    code = ("import os; from vservo.twin.gl import choose_backend; c = choose_backend(); "
            "print(f\"{c}|{os.environ.get('MUJOCO_GL')}\")")
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=60, check=True)
    return out.stdout.strip()


def test_the_users_choice_is_kept() -> None:
    assert _choose_in_fresh_process({"MUJOCO_GL": "osmesa"}) == "osmesa|osmesa"
    assert _choose_in_fresh_process({"MUJOCO_GL": "glfw"}) == "glfw|glfw"
    assert _choose_in_fresh_process({"PYOPENGL_PLATFORM": "egl"}) == "egl|egl"


def test_unset_picks_egl_first_then_osmesa_as_the_probes_say() -> None:
    probe = ("from vservo.twin import gl; "
             "print('egl' if gl.egl_works() else ('osmesa' if gl.osmesa_works() else ''))")
    expected = subprocess.run([sys.executable, "-c", probe], env=_env({}), capture_output=True, text=True,
                              timeout=60, check=True).stdout.strip()
    chosen = _choose_in_fresh_process({})
    if expected:
        assert chosen == f"{expected}|{expected}"  # and exported, so worker processes inherit it
    else:
        assert chosen == "|None"


def test_a_desktop_keeps_mujocos_own_default() -> None:
    assert _choose_in_fresh_process({"DISPLAY": ":0"}) == "|None"


@pytest.mark.usefixtures("offscreen_gl")
def test_the_probe_agrees_with_mujoco() -> None:
    """Whatever the probes find, MuJoCo itself opens a context with the chosen backend (a fresh process)."""
    env = _env({})
    code = ("import vservo.twin, mujoco, os\n"
            "r = mujoco.Renderer(mujoco.MjModel.from_xml_string('<mujoco><worldbody/></mujoco>'), 8, 8)\n"
            "print(os.environ['MUJOCO_GL'], r.render().shape)\n")
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.split()[0] in ("egl", "osmesa")
