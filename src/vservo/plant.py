"""The robot as it executes commands (DESIGN §3b): actuator limits, latency, velocity-loop lag, substeps.

A ``Body`` integrates the executed joint velocity (the kinematic body here; the MuJoCo twin in
``vservo.twin`` implements the same protocol with rigid-body dynamics).
"""

from __future__ import annotations

from typing import Protocol

import numpy as np


class Body(Protocol):
    """The robot's state under a held velocity command."""

    q: np.ndarray  # current configuration (nq,)
    velocity: np.ndarray  # velocity actually executed over the last period (nv,)

    def reset(self, q0: np.ndarray) -> None: ...

    def advance(self, command: np.ndarray, dt: float) -> None:
        """Hold ``command`` (nv,) for ``dt`` seconds (in the plant's substeps)."""
        ...
