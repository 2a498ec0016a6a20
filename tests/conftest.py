"""Shared test fixtures: paths to the repository's problem files."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest

from vservo.problem import Problem, problem_from_dict

ROOT = Path(__file__).resolve().parents[1]
PROBLEMS = ROOT / "problems"


@pytest.fixture(scope="session")
def problems_dir() -> Path:
    return PROBLEMS


def free_rotation_problem(angle: float, t_max: float) -> Problem:
    """0.5 m square at 2 m, 800 px, margin 10 px, retreat bound 0.1 m; goal: the view turned by ``angle``."""
    return problem_from_dict({
        "camera": {"width": 640, "height": 480, "fx": 800.0, "fy": 800.0},
        "robot": {"type": "free"},
        "target": {"points": [[-0.25, -0.25, 0.0], [0.25, -0.25, 0.0], [0.25, 0.25, 0.0], [-0.25, 0.25, 0.0]]},
        "start": {"camera": {"xyz": [0.0, 0.0, -2.0], "rpy": [0.0, 0.0, 0.0]}},
        "goal": {"camera": {"xyz": [0.0, 0.0, -2.0], "rpy": [0.0, 0.0, angle]}},
        "limits": {"image_margin_px": 10.0, "retreat_max_m": 0.1},
        "sim": {"dt": 0.01, "t_max": t_max, "tol_px": 0.5}}, name=f"rotz-{angle}")


@contextmanager
def compile_cache(directory: Path) -> Iterator[None]:
    """Point the MPC's code-generation cache at ``directory`` (memory cache cleared on entry and exit)."""
    from vservo import mpc_codegen

    mp = pytest.MonkeyPatch()
    mp.setenv("VSERVO_CACHE_DIR", str(directory))
    mpc_codegen.clear_memory_cache()
    try:
        yield
    finally:
        mp.undo()
        mpc_codegen.clear_memory_cache()


@pytest.fixture(scope="session")
def chromium_available() -> str:
    """The headless Chromium of the browser tests (Debian's package), or skip."""
    from test_browser import _chromium

    exe = _chromium()
    if exe is None:
        pytest.skip("Chromium is not installed (apt-get install chromium): the browser test needs /usr/bin/chromium")
    pytest.importorskip("websocket", reason="websocket-client is not installed (pip install -e '.[test]')")
    return exe


@pytest.fixture(scope="session")
def offscreen_gl() -> None:
    """Skip unless MuJoCo can open an offscreen OpenGL context: the backend the twin picks itself
    (EGL, then OSMesa) unless MUJOCO_GL is set, as on a user's machine."""
    import os

    pytest.importorskip("mujoco", reason="mujoco is not installed (pip install 'vservo[twin]')")
    from vservo.twin.gl import INSTALL_HINT, choose_backend

    choose_backend()  # before mujoco is first imported
    import mujoco

    try:
        renderer = mujoco.Renderer(mujoco.MjModel.from_xml_string("<mujoco><worldbody/></mujoco>"), 8, 8)
    except Exception as exc:  # noqa: BLE001 (the GL bindings raise their own types)
        pytest.skip(f"MuJoCo cannot render offscreen (MUJOCO_GL={os.environ.get('MUJOCO_GL', '<unset>')}): "
                    f"{type(exc).__name__}; {INSTALL_HINT}")
    renderer.close()
