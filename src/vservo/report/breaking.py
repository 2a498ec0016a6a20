"""Where each controller breaks: one sweep along each axis of difficulty, the hardest setting each
controller still succeeds at.

An axis is one bundled problem and one problem key stepped from easy to hard (``AXES``): the rotation
about the optical axis, how far outside the image an in-place turn would carry the features, the joint
margin a redundant arm must keep while it turns, the pixel noise. Each axis runs as a sweep
(:mod:`vservo.sweep`, its ``[grid]`` the axis' values) under the standard suite's equal physical limits,
into ``OUT/breaking.sqlite`` (resumed like the comparison's results). A controller *holds up to* the last
setting of the unbroken run of successes from the easiest one; a later success after a failure is
reported too, as it says the axis is not monotonic for that controller.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ..sweep.spec import SweepSpec, validate
from .tables import Table

BREAKING_FILE = "breaking.sqlite"
MARGIN_PX = 10.0  # image_margin_px of the border axis' problem (constrained/free-border-turn-100)
HALF_HEIGHT_PX = 240.0  # half of that problem's 480 px high image
FOCAL_PX = 800.0  # its focal length; the target is 1 m away


@dataclass(frozen=True)
class Axis:
    """One axis of difficulty: ``problem`` (relative to the problems folder) with ``key`` set to each of
    ``values`` in turn, easiest first; ``labels`` say each setting in ``unit``."""

    name: str
    unit: str
    problem: str
    key: str
    values: tuple[Any, ...]
    labels: tuple[str, ...]
    meaning: str  # what a harder setting asks, for the report's note


def _turn(deg: float) -> dict[str, Any]:
    return {"xyz": [0.0, 0.0, -1.0], "rpy_deg": [0.0, 0.0, float(deg)]}


def _square_px(radius_px: float) -> list[list[float]]:
    """The border axis' square target, its corners ``radius_px`` from the image centre 1 m away."""
    half = round(radius_px / (math.sqrt(2.0) * FOCAL_PX), 6)
    return [[-half, -half, 0.0], [half, -half, 0.0], [half, half, 0.0], [-half, half, 0.0]]


ROTATION_DEG = (30, 60, 90, 120, 150, 165, 180)
# Corner radii (px) of the border axis: the clearance an in-place turn leaves to the image margin is
# (240 - 10) - r. Backing straight off along the optical axis by r / 230 - 1 of the depth keeps the
# corners in, which the problem's 0.15 m retreat bound allows up to r = 264.5 px; beyond, a path must also
# move sideways. The axis ends where the start itself reaches the margin: the start's corner at 55 deg
# from the image's x axis is r sin 55 deg = 229.4 px from the centre line at r = 280 px.
BORDER_RADIUS_PX = (170.0, 200.0, 230.0, 240.0, 249.0, 258.0, 265.0, 272.0, 280.0)
JOINT_MARGIN_RAD = (0.05, 0.15, 0.25, 0.35, 0.45, 0.55)
NOISE_PX = (0.0, 0.5, 1.0, 2.0, 4.0, 8.0)

AXES: tuple[Axis, ...] = (
    Axis("rotation", "deg", "seed/rotz-90.toml", "goal.camera", tuple(_turn(d) for d in ROTATION_DEG),
         tuple(f"{d}" for d in ROTATION_DEG),
         "seed/rotz-90 with the goal turned further about the optical axis (retreat bound 0.1 m)"),
    Axis("image border", "px of in-place clearance", "constrained/free-border-turn-100.toml", "target.points",
         tuple(_square_px(r) for r in BORDER_RADIUS_PX),
         tuple(f"{HALF_HEIGHT_PX - MARGIN_PX - r:+.0f}" for r in BORDER_RADIUS_PX),
         "constrained/free-border-turn-100 with a larger square: how far inside (+) or outside (-) the image "
         "margin a 100 deg turn in place carries the corners; below -34.5 px backing straight off would break "
         "the 0.15 m retreat bound; at -50 px the start's corners touch the margin"),
    Axis("joint margin", "rad", "arms/panda-wrist-limit.toml", "limits.joint_margin_rad", JOINT_MARGIN_RAD,
         tuple(f"{m:.2f}" for m in JOINT_MARGIN_RAD),
         "arms/panda-wrist-limit (last joint 0.60 rad from its limit, a 1.2 rad turn) with a wider joint margin"),
    Axis("noise", "px", "visp/complex.toml", "sim.noise_px", NOISE_PX, tuple(f"{n:g}" for n in NOISE_PX),
         "visp/complex with Gaussian pixel noise on every measured feature (success judged on the true pixels)"),
)


def axis_spec(axis: Axis, controllers: Sequence[str], params: dict[str, dict] | None = None,
              root: str | Path | None = None) -> SweepSpec:
    """The sweep of one axis: its problem under the standard suite's physical limits, its key as the grid."""
    from ..problem import read_toml
    from ..suites import overrides_for, problems_root

    path = (Path(root) if root is not None else problems_root()) / axis.problem
    own = overrides_for("standard", read_toml(path))
    spec = SweepSpec(name=f"where-it-breaks: {axis.name}", path=None, problems=[path.resolve()],
                     controllers=list(controllers), grid={axis.key: list(axis.values)},
                     problem_overrides={path.resolve(): own} if own else {},
                     controller_params={c: dict(v) for c, v in (params or {}).items() if v})
    validate(spec, f"<where it breaks: {axis.name}>")
    return spec


def _setting(axis: Axis, value: Any) -> int:
    return axis.values.index(value)


def run_axes(out: str | Path, controllers: Sequence[str], params: dict[str, dict] | None = None, *,
             jobs: int | None = None, progress: bool = True, root: str | Path | None = None,
             axes: Sequence[Axis] = AXES) -> dict[str, list[dict[str, Any]]]:
    """Run every axis into ``OUT/breaking.sqlite`` (finished runs reused); per axis name, one record per run
    with ``setting`` (the index of its value) and ``controller``, ``status``, ``converged``."""
    import json

    from ..sweep import run as run_sweep
    from .compare import default_jobs, start_method

    results: dict[str, list[dict[str, Any]]] = {}
    for axis in axes:
        spec = axis_spec(axis, controllers, params, root)
        df = run_sweep(spec, Path(out) / BREAKING_FILE, workers=jobs or default_jobs(), progress=progress,
                       start_method=start_method())
        recs = []
        for row in df.to_dict("records"):
            value = row.get(axis.key)
            if isinstance(value, str):  # lists and tables come back as JSON
                value = json.loads(value)
            recs.append({"controller": row["controller"], "status": row["status"],
                         "converged": bool(row["converged"]) if row["converged"] == row["converged"] else False,
                         "setting": _setting(axis, _as_value(axis, value))})
        results[axis.name] = recs
    return results


def _as_value(axis: Axis, value: Any) -> Any:
    """The axis value a stored one stands for (floats compared with a tolerance, tables as they are)."""
    for v in axis.values:
        if isinstance(v, float) and isinstance(value, int | float) and math.isclose(v, float(value), abs_tol=1e-12):
            return v
        if v == value:
            return v
    raise ValueError(f"{axis.name}: stored value {value!r} is not one of the axis' settings")


def outcome(rec: dict[str, Any] | None) -> str:
    """A run's cell: 'ok', 'bound violated' (converged beyond a [limits] bound), or how it ended."""
    if rec is None:
        return "not run"
    if rec["converged"]:
        return "ok"
    return "bound violated" if rec["status"] == "converged" else str(rec["status"])


def holds_up_to(axis: Axis, records: list[dict[str, Any]], controller: str) -> dict[str, Any]:
    """For one controller on one axis: ``last`` (index of the last setting of the unbroken run of
    successes from the easiest, None if the easiest fails), ``first_fail`` (index and status of the first
    failure, None if none), ``later`` (indices of successes after the first failure)."""
    by_setting = {r["setting"]: r for r in records if r["controller"] == controller}
    last, first_fail, later = None, None, []
    for i in range(len(axis.values)):
        rec = by_setting.get(i)
        ok = bool(rec and rec["converged"])
        if first_fail is None:
            if ok:
                last = i
            else:
                first_fail = (i, outcome(rec))
        elif ok:
            later.append(i)
    return {"last": last, "first_fail": first_fail, "later": later}


def breaking_tables(results: dict[str, list[dict[str, Any]]], controllers: Sequence[str],
                    axes: Sequence[Axis] = AXES) -> list[Table]:
    """The summary table (per controller, per axis: the hardest setting it holds up to, and where and how it
    first fails) and one detail table per axis (every setting's outcome)."""
    axes = [a for a in axes if a.name in results]
    rows = []
    for c in controllers:
        row = [c]
        for a in axes:
            h = holds_up_to(a, results[a.name], c)
            cell = "fails at the easiest" if h["last"] is None else f"up to {a.labels[h['last']]}"
            if h["first_fail"] is not None and h["last"] is not None:
                i, status = h["first_fail"]
                cell += f" (fails at {a.labels[i]}: {status})"
            elif h["first_fail"] is not None:
                cell += f" ({a.labels[0]}: {h['first_fail'][1]})"
            else:
                cell += " (every setting)"
            if h["later"]:
                cell += f"; succeeds again at {', '.join(a.labels[i] for i in h['later'])}"
            row.append(cell)
        rows.append(row)
    note = ("success = converged with every [limits] bound respected, under the standard suite's equal physical "
            "limits; 'up to': the hardest setting of the unbroken run of successes from the easiest. Axes: "
            + "; ".join(f"{a.name} ({a.unit}; {', '.join(a.labels)}): {a.meaning}" for a in axes) + ".")
    tables = [Table("Where each controller breaks", ["controller", *(f"{a.name} ({a.unit})" for a in axes)], rows,
                    note=note)]
    for a in axes:
        cells = []
        for c in controllers:
            by_setting = {r["setting"]: r for r in results[a.name] if r["controller"] == c}
            cells.append([c, *(outcome(by_setting.get(i)) for i in range(len(a.values)))])
        tables.append(Table(f"Where it breaks: {a.name} ({a.unit})", ["controller", *a.labels], cells,
                            note=f"{a.meaning}; 'ok': succeeded; 'bound violated': converged beyond a [limits] "
                                 "bound; else the run's status."))
    return tables
