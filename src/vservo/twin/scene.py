"""The twin's scene: floor, lights, the target as a textured plane, the camera with the problem's intrinsics.

Arms stand on a floor at z = 0 (lowered below the target if it is lower); the free camera's target
hangs 2 cm in front of a backdrop parallel to it.

The target texture is the rendered perception's pattern of ``vservo.perception.patterns.target_texture``: an image,
the plane's pose ``oMp`` and its size. The plane frame has its x axis along the image's columns,
y along its rows (downwards in the picture) and the printed side towards -z (the side a camera at
the goal sees). MuJoCo draws a plane on its +z side, so the plane geom sits at ``oMp * Rx(pi)``.

MuJoCo's cameras are square-pixel pinholes centred on the image. The twin takes fovy from fy and
the image height; a principal point off the centre is served by rendering a larger image centred on
the principal point and cropping the problem's image out of it. fx != fy, or a principal point
not on a half-pixel grid, is refused (ProblemError: exit 2).
"""

from __future__ import annotations

import atexit
import math
import os
import weakref
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import pinocchio as pin

from ..errors import ProblemError, SetupError
from ..problem import Problem
from .gl import INSTALL_HINT, choose_backend
from .model import require_mujoco

TEXTURE_PX_PER_M = 2000.0  # resolution of the target texture handed to MuJoCo...
TEXTURE_MAX_TEXELS = 2048  # ...unless its longer side would exceed this many texels
CAMERA_NAME = "vservo_camera"
# vservo's camera frame has z forward and y down; MuJoCo's looks along -z with y up.
CV_TO_GL = pin.SE3(np.diag([1.0, -1.0, -1.0]), np.zeros(3))

TextureFn = Callable[[Problem, float], tuple[np.ndarray, pin.SE3, tuple[float, float]]]


def _wxyz(R: np.ndarray) -> list[float]:
    q = pin.Quaternion(R)
    return [q.w, q.x, q.y, q.z]


def default_texture(problem: Problem, px_per_m: float) -> tuple[np.ndarray, pin.SE3, tuple[float, float]]:
    """The rendered pattern (docs/perception.md); a target that is not planar is a ProblemError there."""
    from ..perception.patterns import target_texture

    image, oMp, size = target_texture(problem, px_per_m=px_per_m)
    return image, oMp, (float(size[0]), float(size[1]))


@dataclass(frozen=True)
class CameraWindow:
    """How the problem's image is cut out of MuJoCo's centred render."""

    render_width: int
    render_height: int
    x0: int  # crop origin in the render
    y0: int
    fovy_deg: float


def camera_window(problem: Problem) -> CameraWindow:
    """Render size and crop that give the problem's intrinsics (fovy from fy and the render height)."""
    cam = problem.camera
    if abs(cam.fx - cam.fy) > 1e-9 * cam.fy:
        raise ProblemError(problem.source, "camera.fx", f"the twin renders square pixels; expected fx = fy, "
                                                        f"got fx={cam.fx}, fy={cam.fy}")
    # In pixel-centre coordinates the optical axis of a centred W-wide render is at (W - 1) / 2.
    dims = []
    for c, size, key in ((cam.cx, cam.width, "camera.cx"), (cam.cy, cam.height, "camera.cy")):
        s = c + 0.5  # principal point measured from the image's edge
        if abs(2 * s - round(2 * s)) > 1e-6:
            raise ProblemError(problem.source, key, f"the twin needs the principal point on a half-pixel grid "
                                                    f"(e.g. {round(2 * s) / 2 - 0.5}), got {c}")
        half = s + math.ceil(max(s, size - s) - s - 1e-9)
        dims.append((int(round(2 * half)), int(round(half - s))))
    (rw, x0), (rh, y0) = dims
    return CameraWindow(rw, rh, x0, y0, math.degrees(2.0 * math.atan(rh / 2.0 / cam.fy)))


def add_camera(spec: Any, body: Any, bMc: pin.SE3, window: CameraWindow) -> None:
    """The camera on ``body`` at ``bMc`` (vservo camera frame), fovy from the window."""
    gl = bMc * CV_TO_GL
    body.add_camera(name=CAMERA_NAME, pos=gl.translation, quat=_wxyz(gl.rotation), fovy=window.fovy_deg)
    g = spec.visual.global_
    g.offwidth = max(int(g.offwidth), window.render_width)
    g.offheight = max(int(g.offheight), window.render_height)


def add_environment(spec: Any, problem: Problem, texture: TextureFn | None = None) -> None:
    """Floor, lights and the textured target plane."""
    mj = require_mujoco()
    pts = problem.target_points
    span = float(np.max(np.linalg.norm(pts[:, None, :] - pts[None, :, :], axis=2)))
    ppm = min(TEXTURE_PX_PER_M, TEXTURE_MAX_TEXELS / (2.0 * span))  # the pattern's border adds < 1 span
    image, oMp, (w, h) = (texture or default_texture)(problem, ppm)
    image = np.asarray(image)
    if image.ndim != 2 or image.dtype != np.uint8:
        raise ProblemError(problem.source, "perception.pattern", "the target texture must be a grey uint8 image")
    rgb = np.repeat(image[:, :, None], 3, axis=2)
    tex = spec.add_texture(name="vservo_target", type=mj.mjtTexture.mjTEXTURE_2D, width=image.shape[1],
                           height=image.shape[0], nchannel=3)
    tex.data = rgb.tobytes()
    mat = spec.add_material(name="vservo_target", texrepeat=[1.0, 1.0], texuniform=False, specular=0.0,
                            shininess=0.0, reflectance=0.0)
    mat.textures[mj.mjtTextureRole.mjTEXROLE_RGB] = "vservo_target"
    geom_pose = oMp * pin.SE3(np.diag([1.0, -1.0, -1.0]), np.zeros(3))
    spec.worldbody.add_geom(name="vservo_target", type=mj.mjtGeom.mjGEOM_PLANE, size=[w / 2, h / 2, 0.01],
                            pos=geom_pose.translation, quat=_wxyz(geom_pose.rotation), material="vservo_target",
                            contype=0, conaffinity=0)
    floor = spec.add_texture(name="vservo_floor", type=mj.mjtTexture.mjTEXTURE_2D,
                             builtin=mj.mjtBuiltin.mjBUILTIN_CHECKER, width=64, height=64,
                             rgb1=[0.35, 0.35, 0.38], rgb2=[0.45, 0.45, 0.48])
    fmat = spec.add_material(name="vservo_floor", texrepeat=[8.0, 8.0], texuniform=True, reflectance=0.0)
    fmat.textures[mj.mjtTextureRole.mjTEXROLE_RGB] = floor.name
    if problem.robot.is_free:
        # No floor for a camera flying anywhere: a backdrop 2 cm behind the target, parallel to it.
        back = geom_pose * pin.SE3(np.eye(3), np.array([0.0, 0.0, -0.02]))
        pos, quat = back.translation, _wxyz(back.rotation)
    else:
        # The floor lies under the lowest point of the target plane (and at the arm's base, z = 0, if lower).
        corners = np.array([[sx * w / 2, sy * h / 2, 0.0] for sx in (-1, 1) for sy in (-1, 1)])
        lowest = float(np.min((oMp.rotation @ corners.T).T[:, 2] + oMp.translation[2]))
        pos, quat = np.array([0.0, 0.0, min(0.0, lowest - 0.02)]), [1.0, 0.0, 0.0, 0.0]
    spec.worldbody.add_geom(name="vservo_floor", type=mj.mjtGeom.mjGEOM_PLANE, size=[4.0, 4.0, 0.05], pos=pos,
                            quat=quat, material="vservo_floor", contype=1, conaffinity=1)
    centre = problem.target_points.mean(axis=0)
    spec.worldbody.add_light(name="vservo_key", pos=centre + np.array([0.3, -0.3, 2.5]), dir=[-0.1, 0.1, -1.0],
                             diffuse=[0.6, 0.6, 0.6], specular=[0.0, 0.0, 0.0], castshadow=False)
    spec.visual.headlight.ambient = [0.45, 0.45, 0.45]
    spec.visual.headlight.diffuse = [0.25, 0.25, 0.25]
    spec.visual.headlight.specular = [0.0, 0.0, 0.0]


_OPEN_RENDERERS: weakref.WeakSet = weakref.WeakSet()


def _offscreen_backend() -> None:
    """Point MuJoCo's renderer at an offscreen context when mujoco was imported before the twin chose one.

    MuJoCo picks its OpenGL backend once, at import, from MUJOCO_GL; unset, it picks GLFW, which
    needs a display. The twin chooses on import (``gl.choose_backend``), which is too late if the
    caller imported mujoco first: then the renderer module is given the chosen backend's context here.
    """
    if os.environ.get("DISPLAY"):
        return
    try:
        from mujoco.rendering.classic import gl_context, renderer
    except ImportError:  # another layout of the bindings: leave MuJoCo's own choice
        return
    if getattr(gl_context, "_MUJOCO_GL", None) != "":
        return
    choice = choose_backend()
    if choice == "egl":
        import mujoco.egl

        renderer.gl_context.GLContext = mujoco.egl.GLContext
    elif choice == "osmesa":
        import mujoco.osmesa

        renderer.gl_context.GLContext = mujoco.osmesa.GLContext


@atexit.register
def _close_all() -> None:  # before the GL library unloads at exit
    for r in list(_OPEN_RENDERERS):
        r.close()


class TwinRenderer:
    """Renders the twin's camera to the problem's grey uint8 image (render larger, crop)."""

    def __init__(self, model: Any, problem: Problem) -> None:
        mj = require_mujoco()
        _offscreen_backend()
        self.window = camera_window(problem)
        self.width, self.height = problem.camera.width, problem.camera.height
        self._renderer: Any = None
        try:
            self._renderer = mj.Renderer(model, self.window.render_height, self.window.render_width)
        except Exception as exc:  # noqa: BLE001 (the GL bindings raise their own types: NullFunctionError...)
            backend = os.environ.get("MUJOCO_GL", "")
            raise SetupError(
                f"MuJoCo cannot open an offscreen OpenGL context (MUJOCO_GL={backend or '<unset>'}): "
                f"{type(exc).__name__}: {exc}. The twin's camera renders offscreen through EGL or OSMesa, "
                f"on the CPU too: {INSTALL_HINT} (and leave MUJOCO_GL unset, or set it to egl or osmesa)") from exc
        self._camera = mj.mj_name2id(model, mj.mjtObj.mjOBJ_CAMERA, CAMERA_NAME)
        _OPEN_RENDERERS.add(self)

    def render(self, data: Any) -> np.ndarray:
        """The camera image (height, width) in grey levels, uint8."""
        self._renderer.update_scene(data, camera=self._camera)
        rgb = self._renderer.render()
        w = self.window
        crop = rgb[w.y0:w.y0 + self.height, w.x0:w.x0 + self.width].astype(np.float32)
        grey = crop @ np.array([0.299, 0.587, 0.114], dtype=np.float32)
        return np.clip(grey + 0.5, 0, 255).astype(np.uint8)

    def close(self) -> None:
        """Free the OpenGL context."""
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:  # noqa: BLE001 (interpreter shutdown: the GL library may be gone)
            pass
