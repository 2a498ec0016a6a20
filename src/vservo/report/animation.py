"""The image plane, animated: each controller's feature paths side by side on one problem.

Data from the report's compact run files (``runs/<key>.npz``), resampled on one time grid so the
controllers move together; the player (:data:`PLAYER_JS`) is a few lines of canvas code inline in
the page (no library, no network). Also the links to each run's 3D replay (``runs/<key>.html``).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ..plots import style

if TYPE_CHECKING:
    from ..problem import Problem

MAX_FRAMES = 100


def _dash(controller: str) -> list[float]:
    ls = style(controller).linestyle
    if isinstance(ls, tuple):
        return [float(x) * 1.3 for x in ls[1]]
    return []


def animation_data(out: str | Path, problem: Problem, records: list[dict]) -> dict[str, Any] | None:
    """The animation of one problem: image size, margin, start and goal, and per run the pixels on a
    shared time grid (a run that ended early holds its last state). None when no run has data."""
    runs = []
    for r in records:
        path = Path(out) / "runs" / f"{r.get('key')}.npz"
        if r.get("status") == "error" or not path.is_file():
            continue
        with np.load(path) as d:
            runs.append((r, np.asarray(d["t"], dtype=float), np.asarray(d["pixels"], dtype=float)))
    if not runs:
        return None
    t_end = max(float(t[-1]) for _, t, _ in runs)
    grid = np.linspace(0.0, t_end, min(MAX_FRAMES, max(2, max(len(t) for _, t, _ in runs))))
    cam = problem.camera
    start = cam.to_pixels(cam.project(problem.start_pose, problem.target_points).xy)
    items = []
    for r, t, px in runs:
        idx = np.clip(np.searchsorted(t, grid, side="right") - 1, 0, len(t) - 1)
        frames = np.round(px[idx], 1)
        frames[~np.isfinite(frames)] = -1e4  # behind the camera: off the canvas
        frames = np.clip(frames, -1e4, 1e4)
        items.append({"controller": r["controller"], "status": r["status"], "color": style(r["controller"]).color,
                      "dash": _dash(r["controller"]), "px": frames.reshape(len(grid), -1).tolist()})
    return {"w": cam.width, "h": cam.height, "margin": problem.limits.image_margin_px,
            "goal": np.round(problem.goal_pixels, 1).tolist(), "start": np.round(start, 1).tolist(),
            "t": np.round(grid, 3).tolist(), "runs": items}


def replay_links(out: str | Path, records: list[dict]) -> list[tuple[str, str, str]]:
    """(controller, status, relative path) of each run's replay page that exists under ``out/runs``."""
    links = []
    for r in records:
        rel = f"runs/{r.get('key')}.html"
        if (Path(out) / rel).is_file():
            links.append((str(r["controller"]), str(r.get("status", "")), rel))
    return links


def problem_extras(out: str | Path, problem: Problem, records: list[dict]) -> dict[str, Any]:
    """What html.render_html adds to a problem's section: ``replays`` and ``animation``."""
    return {"replays": replay_links(out, records), "animation": animation_data(out, problem, records)}


def animation_html(anim: dict[str, Any], ident: str) -> str:
    """The player's markup for one problem (the data inline as JSON)."""
    data = json.dumps(anim, separators=(",", ":")).replace("</", "<\\/")
    return (f'<div class="anim" id="anim-{ident}"><div class="anim-bar"><button>play</button>'
            '<input type="range" min="0" value="0"><span class="anim-t"></span></div>'
            '<div class="anim-panels"></div>'
            f'<script type="application/json" class="anim-data">{data}</script></div>\n')


ANIM_CSS = """
.anim { border: 1px solid #ddd; padding: 4px 6px; margin: 8px 0; background: #fff; }
.anim-bar { display: flex; gap: 0.6em; align-items: center; font-size: 0.85em; }
.anim-bar input { flex: 1; max-width: 40em; }
.anim-panels { display: flex; flex-wrap: wrap; gap: 6px; }
.anim-panels figure { border: none; padding: 0; }
.anim-panels canvas { width: 260px; display: block; }
"""

PLAYER_JS = Path(__file__).with_name("image_player.js").read_text()
