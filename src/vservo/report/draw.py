"""Drawing a report's figures on the sweep's process pool, resumably.

Each problem's figures go to their own folder; once every figure of a folder is written, a stamp
(``drawn-from.json``: the runs, the problem's overrides and the figures' version) is written beside
them, at once, from this process. A later call redraws only the folders whose stamp is missing or
names other runs, so a call killed while drawing keeps the folders it finished. A worker that dies
while drawing is replaced (its folder is retried once); a folder that cannot be drawn leaves its
problem without figures and a message, never the report unwritten.
"""

from __future__ import annotations

import json
import sys
import traceback
from pathlib import Path
from typing import Any

from ..sweep.executors import LocalExecutor
from ..sweep.store import FAILED_STATUS

STAMP = "drawn-from.json"  # what a figure folder was drawn from: redraw only when it changes


def _stamp_args(task: dict[str, Any]) -> list[Any]:
    return json.loads(json.dumps([task["problem_path"], task["overrides"], task["runs"]]))


def draw_task(task: dict[str, Any]) -> dict[str, Any]:
    """Draw one problem's figures (runs in a worker: the problem is reloaded, not pickled)."""
    from ..problem import load_problem
    from .compare import load_trajectory
    from .figures import RunCurves, draw_problem

    try:
        problem = load_problem(task["problem_path"], task["overrides"] or None)
        curves = [RunCurves(c, color, status, load_trajectory(task["out"], key))
                  for c, color, status, key in task["runs"]]
        paths = draw_problem(problem, curves, task["folder"])
        return {"key": task["key"], "status": "drawn", "paths": {k: str(p) for k, p in paths.items()}}
    except Exception as exc:  # noqa: BLE001 (the report is still written, without this problem's figures)
        return {"key": task["key"], "status": "error", "error": f"{type(exc).__name__}: {exc}",
                "traceback": traceback.format_exc(limit=4)}


def drawn(task: dict[str, Any]) -> dict[str, Path] | None:
    """The figures of a folder if they were drawn from the same runs (and all still exist)."""
    from .figures import FIGURES_VERSION

    folder = Path(task["folder"])
    try:
        stamp = json.loads((folder / STAMP).read_text())
    except (OSError, ValueError):
        return None
    if stamp.get("args") != _stamp_args(task) or stamp.get("version") != FIGURES_VERSION:
        return None
    paths = {k: folder / f"{k}.png" for k in stamp.get("kinds", [])}
    return paths if paths and all(p.is_file() for p in paths.values()) else None


def _write_stamp(task: dict[str, Any], kinds: list[str]) -> None:
    from .figures import FIGURES_VERSION

    folder = Path(task["folder"])
    tmp = folder / f"{STAMP}.tmp"
    tmp.write_text(json.dumps({"args": _stamp_args(task), "kinds": kinds, "version": FIGURES_VERSION},
                              sort_keys=True))
    tmp.replace(folder / STAMP)


def draw_all(tasks: list[dict[str, Any]], jobs: int, start_method: str = "spawn"
             ) -> tuple[dict[str, dict[str, Path]], dict[str, str]]:
    """Draw every task's folder not already drawn; returns (key -> kind -> path, key -> error)."""
    figures: dict[str, dict[str, Path]] = {}
    errors: dict[str, str] = {}
    todo = []
    for t in tasks:
        found = drawn(t)
        if found is None:
            stamp = Path(t["folder"]) / STAMP
            stamp.unlink(missing_ok=True)  # the folder is being redrawn: its old stamp no longer holds
            todo.append(t)
        else:
            figures[t["key"]] = found
    by_key = {t["key"]: t for t in todo}

    def done(result: dict[str, Any]) -> None:
        key = result["key"]
        if result["status"] == "drawn":
            figures[key] = {k: Path(p) for k, p in result["paths"].items()}
            _write_stamp(by_key[key], list(result["paths"]))
        else:
            what = "its worker died" if result["status"] == FAILED_STATUS else "it raised"
            errors[key] = f"figures not drawn ({what}): {result.get('error')}"

    if todo:  # a stage of its own that takes seconds: say so (a log keeps the line)
        print(f"vservo: drawing the figures of {len(todo)} problem(s)", file=sys.stderr, flush=True)
    if jobs <= 1 or len(todo) <= 1:
        for t in todo:
            done(draw_task(t))
    else:
        LocalExecutor(workers=min(jobs, len(todo)), run_function=draw_task, start_method=start_method).run(todo, done)
    return figures, errors
