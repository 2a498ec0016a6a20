"""The one plotting module of vservo: report figures, ``vservo run --plot``, ``Trajectory.plot()``, sweeps.

Every figure is a :class:`matplotlib.figure.Figure` drawn without pyplot, so importing this module never
touches the matplotlib backend (a notebook keeps its inline backend); files are written through
FigureCanvasAgg. Each controller has one colour, line style and marker everywhere (:func:`style`).

Python use::

    fig = traj.plot()                        # every panel of one run (a Figure)
    figs = problem_figures(problem, [run_curves(t) for t in trajs])   # kind -> Figure, as the report
"""

from __future__ import annotations

import zlib
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from matplotlib.figure import Figure

if TYPE_CHECKING:
    from ..problem import Problem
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


def figure_kinds(problem: Problem) -> list[str]:
    """Figures drawn for a problem (joints only for an arm with bounded joints)."""
    iq, _ = problem.robot.bounded_joints
    return [k for k in FIGURE_KINDS if k != "joints" or iq.size > 0]


def problem_figures(problem: Problem, runs: Sequence[RunCurves]) -> dict[str, Figure]:
    """Every figure of one problem, the controllers overlaid: kind -> Figure (as the report draws them)."""
    from . import panels

    out = {}
    for kind in figure_kinds(problem):
        size = panels.FIGSIZE[kind](problem, runs)
        fig = Figure(figsize=size)
        panels.DRAW[kind](fig, problem, list(runs))
        out[kind] = fig
    return out


def overview_figure(problem: Problem, runs: Sequence[RunCurves], title: str | None = None) -> Figure:
    """All the report's figures of a problem in one Figure (one sub-figure per kind)."""
    from . import panels

    kinds = figure_kinds(problem)
    sizes = [panels.FIGSIZE[k](problem, runs) for k in kinds]
    rows = [["image", "error"], ["camera"], ["velocity"], ["joints"]]
    rows = [[k for k in r if k in kinds] for r in rows]
    rows = [r for r in rows if r]
    heights = [max(sizes[kinds.index(k)][1] for k in r) for r in rows]
    width = max(sum(sizes[kinds.index(k)][0] for k in r) for r in rows)
    fig = Figure(figsize=(width, sum(heights) + 0.4), layout=None)
    subs = fig.subfigures(len(rows), 1, height_ratios=heights, squeeze=False)[:, 0]
    for sub, r in zip(subs, rows, strict=True):
        widths = [sizes[kinds.index(k)][0] for k in r]
        cells = sub.subfigures(1, len(r), width_ratios=widths, squeeze=False)[0]
        for cell, k in zip(cells, r, strict=True):
            panels.DRAW[k](cell, problem, list(runs))
    fig.suptitle(title or problem.name, fontsize=12, y=0.998)
    return fig


def save(fig: Figure, path: str | Path, dpi: int = DPI, palette: bool = True) -> Path:
    """Write a Figure to a file through FigureCanvasAgg (no pyplot, no backend switch).

    A PNG is stored with a 256-colour palette (``palette``): line plots hold far fewer colours, and the
    file is about 2.5x smaller than RGBA at the same resolution (no dithering, no visible change)."""
    import io

    from matplotlib.backends.backend_agg import FigureCanvasAgg

    path = Path(path)
    FigureCanvasAgg(fig)
    if path.suffix.lower() != ".png":
        fig.savefig(path, dpi=dpi)
        return path
    if not palette:
        fig.savefig(path, dpi=dpi, metadata=PNG_META)
        return path
    from PIL import Image

    buf = io.BytesIO()
    fig.savefig(buf, dpi=dpi, format="png", metadata=PNG_META)
    with Image.open(buf) as im:
        im.convert("RGB").quantize(colors=256, method=Image.Quantize.MEDIANCUT, dither=Image.Dither.NONE).save(
            path, format="PNG", optimize=True)
    return path


def plot_run(traj: Trajectory | Sequence[Trajectory], out: str | Path | None = None) -> Figure:
    """The overview figure of one or several runs of the same problem; written to ``out`` when given."""
    from ..trajectory import Trajectory

    trajs = [traj] if isinstance(traj, Trajectory) else list(traj)
    fig = overview_figure(trajs[0].problem, [run_curves(t) for t in trajs])
    if out is not None:
        save(fig, out)
    return fig
