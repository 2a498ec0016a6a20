"""The twin's camera: rendered with the problem's intrinsics and lens, detected, hidden features missing; bad input."""

from __future__ import annotations

import os

import numpy as np
import pytest

from test_twin_support import ROOT, ArucoDetector, aruco_texture, mujoco, small_problem
from vservo.errors import ProblemError
from vservo.sensing import Measurement
from vservo.twin import MujocoBody, TwinSensor

pytestmark = pytest.mark.slow


def _measure(problem, q=None, detector=None) -> tuple[Measurement, TwinSensor]:
    body = MujocoBody(problem)  # the perception stream's target texture
    sensor = body.sensor(detector=detector)  # default: the perception stream's detector for the problem
    q = problem.q0 if q is None else q
    body.reset(q)
    sensor.reset()
    return sensor.measure(problem.robot.camera_pose(q), np.zeros(problem.robot.nv)), sensor


@pytest.mark.usefixtures("offscreen_gl")
@pytest.mark.parametrize("name", ["panda-look-down", "ur5-approach"])
def test_rendered_target_is_detected_where_it_projects(name: str) -> None:
    problem = small_problem(name)
    for q in (problem.q0, problem.goal_q):
        m, sensor = _measure(problem, q)
        assert sensor.last_image is not None and sensor.last_image.shape == (240, 320)
        assert sensor.last_image.dtype == np.uint8
        assert np.max(np.linalg.norm(m.pixels - m.true_pixels, axis=1)) < 0.25
        assert np.allclose(m.depth, problem.camera.transform(problem.robot.camera_pose(q),
                                                             problem.target_points)[:, 2])
    # the same with OpenCV's own ArUco detector (independent of the perception stream's)
    m, _ = _measure(problem, detector=ArucoDetector())
    assert np.max(np.linalg.norm(m.pixels - m.true_pixels, axis=1)) < 0.5


@pytest.mark.usefixtures("offscreen_gl")
def test_principal_point_off_centre_is_rendered_by_cropping() -> None:
    problem = small_problem("panda-look-down", **{"camera.cx": 150.5, "camera.cy": 131.0})
    m, sensor = _measure(problem)
    assert sensor.renderer.window.render_width > 320 and sensor.renderer.window.render_height > 240
    assert np.max(np.linalg.norm(m.pixels - m.true_pixels, axis=1)) < 0.5


@pytest.mark.usefixtures("offscreen_gl")
def test_true_lens_distorts_and_the_calibration_undistorts() -> None:
    lens = [-0.2, 0.05, 0.0, 0.0, 0.0]
    problem = small_problem("ur5-approach", **{"perception.distortion": lens, "camera.distortion": lens})
    m, sensor = _measure(problem)
    assert np.max(np.linalg.norm(m.pixels - m.true_pixels, axis=1)) < 0.5
    # the image itself is distorted: the raw detection sits away from the pinhole projection
    raw = ArucoDetector().detect(sensor.last_image)
    assert np.max(np.linalg.norm(raw - m.true_pixels, axis=1)) > 1.0


@pytest.mark.usefixtures("offscreen_gl")
def test_feature_hidden_by_the_arm_is_reported_missing() -> None:
    # Dots at the 4 target points; the camera 1 cm off the hand's axis looks past the (locked, closed)
    # fingers, which hide the two dots on the left of the image.
    problem = small_problem("panda-look-down", **{"robot.camera_mount": {"xyz": [0.01, 0.0, 0.0]},
                                                 "perception.pattern": "dots", "perception.detector": "dots"})
    m, sensor = _measure(problem)
    assert np.all(problem.camera.margins_px(m.true_pixels) > 5.0) and np.all(m.depth > 0)  # all in view
    missing = np.isnan(m.pixels).any(axis=1)
    assert missing.tolist() == [True, False, False, True]
    assert np.max(np.linalg.norm(m.pixels[~missing] - m.true_pixels[~missing], axis=1)) < 0.25
    assert sensor.frames_missing == 1
    # The same frame with the fingers drawn transparent: every dot is found where it projects.
    body = sensor.body
    fingers = [mujoco.mj_name2id(body.model, mujoco.mjtObj.mjOBJ_BODY, n)
               for n in ("panda_leftfinger", "panda_rightfinger")]
    geoms = np.isin(body.model.geom_bodyid, fingers)
    assert geoms.any()
    body.model.geom_rgba[geoms, 3] = 0.0
    sensor.reset()
    m2 = sensor.measure(problem.start_pose, np.zeros(7))
    assert np.max(np.linalg.norm(m2.pixels - m2.true_pixels, axis=1)) < 0.25


@pytest.mark.usefixtures("offscreen_gl")
def test_marker_hidden_by_the_arm_is_missing_as_a_whole() -> None:
    # On the hand's axis the fingers cover the marker's middle: no corner of it can be read.
    problem = small_problem("panda-look-down", **{"robot.camera_mount": {"xyz": [0.0, 0.0, 0.0]}})
    m, _ = _measure(problem)
    assert np.all(problem.camera.margins_px(m.true_pixels) > 5.0)
    assert np.all(np.isnan(m.pixels))


def test_non_planar_rendered_target_is_refused() -> None:
    problem = small_problem("ur5-approach", **{"target.points": [[0.3996, 0.1591, 0.0091], [0.3996, 0.0591, 0.05],
                                                                 [0.2996, 0.0591, 0.0091], [0.2996, 0.1591, 0.0091]]})
    with pytest.raises(ProblemError) as err:
        MujocoBody(problem)
    assert err.value.key == "target.points" and "coplanar" in str(err.value)


def test_camera_the_twin_cannot_render_is_refused() -> None:
    with pytest.raises(ProblemError) as err:
        MujocoBody(small_problem("panda-look-down", **{"camera.fx": 310.0}), texture=aruco_texture)
    assert err.value.key == "camera.fx"
    with pytest.raises(ProblemError) as err:
        MujocoBody(small_problem("panda-look-down", **{"camera.cx": 150.3}), texture=aruco_texture)
    assert err.value.key == "camera.cx" and "half-pixel" in str(err.value)


def test_without_mujoco_the_plant_says_how_to_install_it(monkeypatch: pytest.MonkeyPatch) -> None:
    import vservo.twin.model as model

    monkeypatch.setattr(model, "mujoco", None)
    with pytest.raises(ProblemError) as err:
        MujocoBody(small_problem("panda-look-down"))
    assert err.value.key == "plant.model" and "pip install mujoco" in str(err.value)
    assert err.value.file is not None and err.value.file.endswith("panda-look-down.toml")


@pytest.mark.usefixtures("offscreen_gl")
def test_renders_offscreen_when_mujoco_was_imported_first(tmp_path) -> None:
    # MuJoCo picks its GL backend at import; without MUJOCO_GL and a display, the twin still renders.
    import subprocess
    import sys

    script = tmp_path / "first.py"
    script.write_text(
        "import mujoco\n"
        "import sys\n"
        f"sys.path.insert(0, {str(ROOT / 'tests')!r})\n"
        "import numpy as np\n"
        "from test_twin_support import ArucoDetector, small_problem\n"
        "from vservo.twin import MujocoBody\n"
        "p = small_problem('panda-look-down')\n"
        "m = MujocoBody(p).sensor(detector=ArucoDetector()).measure(p.start_pose, np.zeros(7))\n"
        "print(float(np.max(np.abs(m.pixels - m.true_pixels))))\n")
    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "DISPLAY", "PYOPENGL_PLATFORM")}
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT / "src"), env.get("PYTHONPATH", "")])
    out = subprocess.run([sys.executable, str(script)], env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    assert float(out.stdout.strip().splitlines()[-1]) < 0.5


@pytest.mark.usefixtures("offscreen_gl")
def test_free_camera_sees_the_target_in_front_of_its_backdrop() -> None:
    from vservo.problem import problem_from_dict

    problem = problem_from_dict({
        "camera": {"width": 320, "height": 240, "fx": 300.0, "fy": 300.0},
        "robot": {"type": "free"},
        "target": {"points": [[-0.1, -0.1, 0.0], [0.1, -0.1, 0.0], [0.1, 0.1, 0.0], [-0.1, 0.1, 0.0]]},
        "start": {"camera": {"xyz": [0.05, 0.0, -1.0], "rpy_deg": [5.0, 0.0, 30.0]}},
        "goal": {"camera": {"xyz": [0.0, 0.0, -0.8]}},
        "perception": {"mode": "rendered"}})
    m, sensor = _measure(problem)
    assert np.max(np.linalg.norm(m.pixels - m.true_pixels, axis=1)) < 0.5


@pytest.mark.usefixtures("offscreen_gl")
def test_sensor_noise_and_blur_apply_and_motion_blur_is_refused() -> None:
    problem = small_problem("panda-look-down", **{"perception.image_noise": 3.0, "perception.blur_px": 0.8})
    m, sensor = _measure(problem)
    first = sensor.last_image.copy()
    assert np.max(np.linalg.norm(m.pixels - m.true_pixels, axis=1)) < 1.0  # still found, a little less exactly
    sensor.measure(problem.start_pose, np.zeros(7))
    assert np.any(sensor.last_image != first)  # fresh noise every frame
    sensor.reset()
    sensor.measure(problem.start_pose, np.zeros(7))
    assert np.array_equal(sensor.last_image, first)  # seeded by sim.seed
    with pytest.raises(ProblemError) as err:
        _measure(small_problem("panda-look-down", **{"perception.exposure_s": 0.01}))
    assert err.value.key == "perception.exposure_s"


def test_a_machine_without_an_offscreen_gl_context_gets_a_clear_error(monkeypatch: pytest.MonkeyPatch) -> None:
    from vservo.errors import SetupError
    from vservo.twin import scene

    def no_context(*args: object, **kwargs: object) -> None:
        raise RuntimeError("Attempt to call an undefined function OSMesaCreateContextExt")

    monkeypatch.setattr(mujoco, "Renderer", no_context)
    with pytest.raises(SetupError, match=r"libegl-mesa0.*libosmesa6"):
        scene.TwinRenderer(MujocoBody(small_problem("ur5-approach")).model, small_problem("ur5-approach"))
