"""The MuJoCo digital twin (``plant.model = "mujoco"``, docs/plant.md; rendered perception, docs/perception.md).

``MujocoBody(problem)`` is the plant's ``Body`` on rigid-body dynamics (the arm from the problem's
URDF, a joint velocity servo with gravity compensation, joint and torque limits), in a scene with
the target drawn as a textured plane; ``MujocoBody.sensor()`` (a ``TwinSensor``) renders the
camera at the control rate and runs the perception stream's detector on the image.
``vservo.simulate`` uses both for ``[plant] model = "mujoco"`` with ``[perception] mode = "rendered"``
(the one closed loop); ``run_twin`` is that call with the camera frames kept, ``report.compare_plants``
the twin beside the kinematic plant, ``page.write_twin_report`` (``vservo twin-report``) the report.

Rooms: ``model`` (URDF -> MjSpec, the velocity servo and its gains), ``scene`` (floor, lights,
target, camera window, rendering), ``body``, ``sensor``, ``loop``, ``report``, ``page``, ``cli``.

Rendering is offscreen: unless ``MUJOCO_GL`` is set, ``gl.choose_backend`` picks EGL (a GPU, or Mesa's
software device) or else OSMesa, whichever opens a context here. MuJoCo picks its GL backend when it
is first imported, so import ``vservo.twin`` before ``mujoco``.
"""

from __future__ import annotations

from importlib import import_module
from typing import TYPE_CHECKING, Any

from .gl import choose_backend

choose_backend()  # before anything imports mujoco

if TYPE_CHECKING:
    from .body import MujocoBody
    from .loop import TwinRun, run_twin
    from .model import require_mujoco
    from .sensor import TwinSensor

# Resolved on first use: importing the twin's body (the plant's floor) must not import its loop,
# which runs vservo.simulate one floor up.
_EXPORTS = {"MujocoBody": "body", "TwinRun": "loop", "run_twin": "loop", "require_mujoco": "model",
            "TwinSensor": "sensor"}


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'vservo.twin' has no attribute {name!r}")
    value = getattr(import_module(f".{module}", __name__), name)
    globals()[name] = value
    return value


__all__ = ["MujocoBody", "TwinRun", "TwinSensor", "require_mujoco", "run_twin"]
