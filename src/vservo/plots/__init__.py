"""The one plotting module of vservo: report figures, ``vservo run --plot``, ``Trajectory.plot()``, sweeps.

Every figure is a :class:`matplotlib.figure.Figure` drawn without pyplot, so importing this module never
touches the matplotlib backend (a notebook keeps its inline backend); files are written through
FigureCanvasAgg. Each controller has one colour, line style and marker everywhere (:func:`style`).

Python use::

    fig = traj.plot()                        # every panel of one run (a Figure)
    figs = problem_figures(problem, [run_curves(t) for t in trajs])   # kind -> Figure, as the report
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

from matplotlib.figure import Figure

if TYPE_CHECKING:
    from ..problem import Problem
    from ..trajectory import Trajectory

from .common import (  # noqa: F401 (the package's public names)
    DPI,
    FIGURE_KINDS,
    FIGURE_TITLES,
    PNG_META,
    RETREAT_SHOWN_M,
    SCALE,
    RunCurves,
    Style,
    run_curves,
    style,
)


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
    # one run or several (plots never import trajectory at run time: it imports plots for .plot())
    trajs = list(traj) if isinstance(traj, Sequence) else [traj]
    fig = overview_figure(trajs[0].problem, [run_curves(t) for t in trajs])
    if out is not None:
        save(fig, out)
    return fig
