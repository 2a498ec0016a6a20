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

Rendering is offscreen; ``MUJOCO_GL`` defaults to ``osmesa`` (CPU, Debian's ``libosmesa6``). MuJoCo
picks its GL backend when it is first imported, so import ``vservo.twin`` before ``mujoco``.
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "osmesa")

from .body import MujocoBody  # noqa: E402
from .loop import TwinRun, run_twin  # noqa: E402
from .model import require_mujoco  # noqa: E402
from .sensor import TwinSensor  # noqa: E402

__all__ = ["MujocoBody", "TwinRun", "TwinSensor", "require_mujoco", "run_twin"]
