"""What every figure shares: the controllers' styles, figure kinds and sizes, and a run as figure data.

One floor below the figure modules (``panels``, ``sweep``) and the package's entry points, which
re-export these names.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from ..trajectory import Trajectory

SCALE = 2  # figures are written at SCALE x the resolution they are displayed at (HiDPI screens)
DPI = 80 * SCALE
# Without a date or version in the PNG metadata the same data gives the same file.
PNG_META: dict[str, Any] = {"Software": None}
FIGURE_KINDS = ("image", "error", "camera", "velocity", "joints")
FIGURE_TITLES = {
    "image": "Feature paths in the image",
    "error": "Feature error against time",
    "camera": "Camera path and retreat",
    "velocity": "Camera velocity",
    "joints": "Joint positions and limits",
}
RETREAT_SHOWN_M = 1e-3  # the retreat panel is drawn only when some run retreats more than this


@dataclass(frozen=True)
class Style:
    """How one controller is drawn: colour, line style, marker."""

    color: str
    linestyle: Any
    marker: str

    def line(self, lw: float = 1.3) -> dict[str, Any]:
        """Keyword arguments for ``ax.plot``."""
        return {"color": self.color, "ls": self.linestyle, "lw": lw}


# The five controllers of the contract, fixed; colours from the colour-blind-safe Okabe-Ito set, and a
# different dash per controller so overlapping curves (partitioned under pbvs) stay distinguishable.
_FIXED = {
    "ibvs": Style("#0072B2", "-", "o"),
    "partitioned": Style("#E69F00", (0, (6, 2)), "s"),
    "pbvs": Style("#009E73", (0, (2, 1.5)), "^"),
    "qp": Style("#D55E00", (0, (6, 1.5, 1.5, 1.5)), "D"),
    "mpc": Style("#CC79A7", (0, (10, 2, 2, 2, 2, 2)), "v"),
}
_OTHER_COLORS = ("#56B4E9", "#8C564B", "#7F7F7F", "#BCBD22", "#17BECF", "#1B1B1B", "#9467BD", "#2CA02C")
_OTHER_DASHES: tuple[Any, ...] = ("-", (0, (4, 2)), (0, (1, 1.5)), (0, (8, 2, 1, 2)))
_OTHER_MARKERS = ("P", "X", "*", "h", "<", ">", "p", "d")


def style(controller: str) -> Style:
    """The controller's style: fixed for ibvs, partitioned, pbvs, qp, mpc; any other name gets one
    chosen from its name's CRC32 (the same in every process and every figure)."""
    if controller in _FIXED:
        return _FIXED[controller]
    base = controller.split(":")[0].split("[")[0]
    h = zlib.crc32(controller.encode())
    if base in _FIXED and base != controller:  # a variant ("ibvs[gain=2]"): the family's colour, its own dash
        return Style(_FIXED[base].color, _OTHER_DASHES[h % len(_OTHER_DASHES)], _OTHER_MARKERS[h % 8])
    return Style(_OTHER_COLORS[h % len(_OTHER_COLORS)], _OTHER_DASHES[(h >> 8) % len(_OTHER_DASHES)],
                 _OTHER_MARKERS[(h >> 16) % len(_OTHER_MARKERS)])


@dataclass
class RunCurves:
    """One controller's run of a problem, as the figures need it (``data`` is None for a run that raised).

    ``data`` holds the arrays of the report's compact trajectory file: ``t`` (N+1,), ``pixels``
    (N+1, n, 2), ``error_px`` (N+1, n), ``camera_position`` (N+1, 3), ``retreat_m`` (N+1,), ``twist``
    (N, 6), ``q`` (N+1, k) of the bounded joints and ``joint_index`` (k,). ``color`` is kept for
    callers that pass one; the figures draw every controller in its :func:`style`.
    """

    controller: str
    color: str
    status: str
    data: dict[str, np.ndarray] | None


def run_curves(traj: Trajectory) -> RunCurves:
    """A Trajectory as figure data (the same arrays the report keeps per run)."""
    iq, _ = traj.problem.robot.bounded_joints
    data = {"t": traj.t, "pixels": traj.pixels, "error_px": traj.error_px, "camera_position": traj.camera_position,
            "retreat_m": traj.retreat_m, "twist": traj.twist, "q": traj.q[:, iq], "joint_index": iq}
    return RunCurves(traj.controller, style(traj.controller).color, traj.status, data)
