"""The twin report: kinematic plant vs MuJoCo twin per problem and controller, as HTML + Markdown + PNGs.

``write_twin_report(out_dir, problems, controllers)`` runs ``compare_plants`` for every pair and writes
``index.html`` and ``README.md`` (the same table of differences: status, time to converge, peak joint
speed, velocity tracking error, final error, frames missing), ``metrics.json`` (the numbers) and, per
run, the twin's first, middle and last camera frames as PNGs (``frames/<problem>-<controller>-<step>.png``:
the rendered image with the goal pixels as green circles and the features detected in it as red crosses).
"""

from __future__ import annotations

import html
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ..problem import Problem
from ..safety import dumps
from .report import PlantComparison, compare_plants

COLUMNS = (("status", "status", "{}"), ("t converge s", "time_to_converge_s", "{:.2f}"),
           ("peak |q̇| rad/s", "peak_joint_speed", "{:.3f}"),
           ("tracking max rad/s", "tracking_error_max", "{:.3f}"),
           ("tracking rms rad/s", "tracking_error_rms", "{:.4f}"), ("final error px", "final_error_px", "{:.2f}"))


def _fmt(value: Any, spec: str) -> str:
    return "–" if value is None else spec.format(value)


def _pair(c: PlantComparison, key: str, spec: str) -> tuple[str, str]:
    kin, twin = getattr(c, key)
    return _fmt(kin, spec), _fmt(twin, spec)


def _delta_t(c: PlantComparison) -> str:
    """Twin minus kinematic time to converge, s ("–" unless both converged)."""
    kin, twin = c.time_to_converge_s
    return "–" if kin is None or twin is None else f"{twin - kin:+.2f}"


def _annotated(c: PlantComparison, step: int, image: np.ndarray) -> np.ndarray:
    """The frame in colour (BGR) with the goal pixels (green circles) and the detected features (red crosses)."""
    import cv2

    out = cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
    for u, v in c.twin.trajectory.problem.goal_pixels:
        cv2.circle(out, (int(round(u)), int(round(v))), 4, (0, 160, 0), 1, cv2.LINE_AA)
    det = np.asarray(c.twin.trajectory.detected_pixels)
    found = det[min(step, len(det) - 1)] if len(det) else np.zeros((0, 2))
    for u, v in found[np.isfinite(found).all(axis=1)]:
        cv2.drawMarker(out, (int(round(u)), int(round(v))), (0, 0, 220), cv2.MARKER_CROSS, 7, 1)
    return out


def _write_frames(c: PlantComparison, out_dir: Path) -> list[tuple[int, float, str]]:
    """PNG per kept frame: (step, time s, path relative to out_dir)."""
    import cv2

    (out_dir / "frames").mkdir(parents=True, exist_ok=True)
    dt = c.twin.trajectory.problem.sim.dt
    rows = []
    for step, image in sorted(c.frames.items()):
        rel = f"frames/{c.problem}-{c.controller}-{step:04d}.png"
        if not cv2.imwrite(str(out_dir / rel), _annotated(c, step, image)):
            raise OSError(f"write_twin_report: could not write {out_dir / rel}")
        rows.append((step, step * dt, rel))
    return rows


def _html(comparisons: list[PlantComparison], frames: list[list[tuple[int, float, str]]], note: str) -> str:
    e = html.escape
    head = "".join(f'<th colspan="2">{e(name)}</th>' for name, _, _ in COLUMNS)
    sub = "<th>kinematic</th><th>twin</th>" * len(COLUMNS)
    body = []
    for c in comparisons:
        cells = []
        for _, key, spec in COLUMNS:
            kin, twin = _pair(c, key, spec)
            cls = ' class="diff"' if key == "status" and kin != twin else ""
            cells.append(f"<td{cls}>{e(kin)}</td><td{cls}>{e(twin)}</td>")
        m = c.twin.trajectory.metrics
        body.append(f"<tr><td>{e(c.problem)}</td><td>{e(c.controller)}</td>{''.join(cells)}"
                    f"<td>{_delta_t(c)}</td><td>{m.frames_missing}</td><td>{c.twin.real_time_factor:.2f}</td></tr>")
    runs = []
    for c, rows in zip(comparisons, frames, strict=True):
        figs = "".join(f'<figure><img src="{e(rel)}" alt="{e(c.problem)} {e(c.controller)} step {step}">'
                       f"<figcaption>step {step}, t = {t:.2f} s</figcaption></figure>" for step, t, rel in rows)
        why = f" ({c.twin.trajectory.message})" if c.twin.trajectory.message else ""
        runs.append(f'<section class="run"><h3>{e(c.problem)} / {e(c.controller)}: kinematic {e(c.status[0])}, '
                    f'twin {e(c.status[1] + why)}</h3><div class="frames">{figs}</div></section>')
    return f"""<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>vservo twin report</title>
<meta name="viewport" content="width=device-width, initial-scale=1">
<style>
body {{ font-family: system-ui, sans-serif; margin: 1.5em; color: #222; }}
table {{ border-collapse: collapse; font-size: 13px; }}
th, td {{ border: 1px solid #ccc; padding: 3px 6px; text-align: right; }}
td:nth-child(-n+2) {{ text-align: left; }}
th {{ background: #f2f2f2; }}
td.diff {{ background: #fde2e2; }}
.frames {{ display: flex; flex-wrap: wrap; gap: 8px; }} img {{ max-width: 100%; height: auto; }}
figure {{ margin: 0; }} figcaption {{ font-size: 12px; color: #555; }}
h3 {{ font-size: 15px; margin: 1.2em 0 0.4em; }}
</style></head><body>
<h1>Kinematic plant vs MuJoCo twin</h1>
<p>{e(note)}</p>
<table><thead><tr><th rowspan="2">problem</th><th rowspan="2">controller</th>{head}
<th rowspan="2">Δ t converge s (twin − kin)</th>
<th rowspan="2">frames missing (twin)</th><th rowspan="2">× real time (twin)</th></tr><tr>{sub}</tr></thead>
<tbody>{''.join(body)}</tbody></table>
<h2>Twin camera frames (first, middle, last)</h2>
<p>Green circles: goal pixels; red crosses: the features detected in that frame.</p>
{''.join(runs)}
</body></html>
"""


def _markdown(comparisons: list[PlantComparison], frames: list[list[tuple[int, float, str]]], note: str) -> str:
    names = [n.replace("|", "\\|") for n, _, _ in COLUMNS]  # a bare | would split the Markdown cell
    head = "| problem | controller | " + " | ".join(f"{n} kin | {n} twin" for n in names) + \
        " | Δ t converge s | frames missing (twin) |"
    lines = ["# Kinematic plant vs MuJoCo twin", "", note, "", head,
             "|" + "---|" * (4 + 2 * len(COLUMNS))]
    for c in comparisons:
        cells = [v for _, key, spec in COLUMNS for v in _pair(c, key, spec)]
        lines.append(f"| {c.problem} | {c.controller} | " + " | ".join(cells) +
                     f" | {_delta_t(c)} | {c.twin.trajectory.metrics.frames_missing} |")
    lines += ["", "## Twin camera frames (first, middle, last)", ""]
    for c, rows in zip(comparisons, frames, strict=True):
        why = f": {c.twin.trajectory.message}" if c.twin.trajectory.message else ""
        lines.append(f"**{c.problem} / {c.controller}** (twin {c.status[1]}{why}; "
                     f"{', '.join(f'step {s}, {t:.2f} s' for s, t, _ in rows)})")
        lines.append("")
        lines.append(" ".join(f"![step {s}]({rel})" for s, _, rel in rows))
        lines.append("")
    return "\n".join(lines)


def write_twin_report(out_dir: str | Path, problems: Sequence[Problem], controllers: Sequence[str],
                      **params: Any) -> list[PlantComparison]:
    """Compare every problem x controller on both plants and write the report into ``out_dir``.

    ``params`` go to every controller. Returns the comparisons (their numbers are in ``metrics.json``).
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    comparisons = [compare_plants(p, c, **params) for p in problems for c in controllers]
    wall = time.perf_counter() - t0
    frames = [_write_frames(c, out) for c in comparisons]
    written = {out / rel for rows in frames for _, _, rel in rows}
    for stale in (out / "frames").glob("*.png"):  # a former report's frames: no page links them any more
        if stale not in written:
            stale.unlink()
    shown = ", ".join(f"{k}={v}" for k, v in params.items()) or "defaults"
    note = (f"{len(problems)} problem(s) x {len(controllers)} controller(s), parameters: {shown}. Both plants run "
            f"through vservo.simulate: kinematic = [plant] model 'kinematic' with ideal perception; twin = "
            f"MuJoCo arm with rendered, detected features. Tracking error = executed minus commanded joint "
            f"velocity (on the kinematic plant non-zero only where the actuator clipped the command to its "
            f"velocity, acceleration or jerk limits; on the twin also the velocity loop's lag). "
            f"All runs took {wall:.1f} s wall-clock on this machine (2 shared cores; "
            f"× real time is the twin run's simulated s / wall s).")
    (out / "index.html").write_text(_html(comparisons, frames, note), encoding="utf-8")
    (out / "README.md").write_text(_markdown(comparisons, frames, note), encoding="utf-8")
    (out / "metrics.json").write_text(dumps([c.as_dict() for c in comparisons]) + "\n", encoding="utf-8")
    return comparisons

