"""Per-problem figures of a comparison, each overlaying the controllers compared (seed Figs. 11.7-11.10).

- ``image``: feature paths in the image plane, start (o) and goal (x), the image border and the margin band;
- ``error``: the largest feature error against time, with the convergence tolerance;
- ``camera``: the camera's 3D path around the target, and its retreat against time with the bound
  (the retreat panel only when some run retreats);
- ``velocity``: the camera twist's six components against time;
- ``joints`` (arms only): each bounded joint, zoomed to the range used, against its limits and margins.

The drawing lives in :mod:`vservo.plots` (the same panels as ``vservo run --plot`` and
``Trajectory.plot()``); every controller has its own colour and line style there.
"""

from __future__ import annotations

from pathlib import Path

from ..plots import DPI, FIGURE_KINDS, FIGURE_TITLES, SCALE, RunCurves, figure_kinds, problem_figures, save
from ..problem import Problem

__all__ = ["DPI", "FIGURE_KINDS", "FIGURE_TITLES", "FIGURES_VERSION", "SCALE", "RunCurves", "draw_problem",
           "figure_kinds"]
FIGURES_VERSION = 5  # part of a figure folder's stamp: bump when a figure's drawing changes


def draw_problem(problem: Problem, runs: list[RunCurves], folder: str | Path) -> dict[str, Path]:
    """Every figure of one problem into ``folder`` (``<kind>.png``); returns kind -> path."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    out = {}
    for kind, fig in problem_figures(problem, runs).items():
        out[kind] = save(fig, folder / f"{kind}.png", dpi=DPI)
    return out
