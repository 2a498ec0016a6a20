"""Gans-style performance tests (Gans, Hutchinson & Corke, 2003) on the free camera.

Two series on a 0.2 m square target seen from 1 m:

- ``gans-rotz-XXX``: the start is the goal rotated about the optical axis by XXX degrees, 0..180 in
  15 degree steps. The classic law moves the points on straight lines, so the camera retreats along
  its axis, more the larger the angle, and at 180 degrees all points meet at the image centre
  (the camera retreats without bound: seed Figs. 11.7 and 11.8).
- ``gans-tz-XXXcm``: the start is on the optical axis at XXX cm from the target plane, the goal at 100 cm
  (pure translation along the optical axis: the error is a pure dilation of the image).

Run ``python problems/generate/gans.py`` to rewrite ``problems/gans/``.
"""

from __future__ import annotations

from _common import free_camera, generator_main, pose, square

ROTATIONS_DEG = list(range(0, 181, 15))
START_DEPTHS_CM = [40, 60, 80, 125, 150, 200, 300]
GOAL_DEPTH_M = 1.0


def _base(description: str, tags: list[str], start_xyz, start_rpy_deg, t_max: float) -> dict:
    return {
        "description": description,
        "tags": ["gans", *tags],
        "camera": free_camera(),
        "robot": {"type": "free"},
        "target": {"points": square(0.1)},
        "start": {"camera": pose(start_xyz, start_rpy_deg)},
        "goal": {"camera": pose([0.0, 0.0, -GOAL_DEPTH_M], [0.0, 0.0, 0.0])},
        "limits": {"image_margin_px": 10.0, "retreat_max_m": 0.1},
        "sim": {"dt": 0.01, "t_max": t_max, "tol_px": 0.5},
    }


def problems() -> dict[str, dict]:
    """All problems of the series, by file stem."""
    out = {}
    for a in ROTATIONS_DEG:
        out[f"gans-rotz-{a:03d}"] = _base(
            f"Gans test: start rotated {a} deg about the optical axis from the goal (1 m from a 0.2 m square)",
            ["rotation"], [0.0, 0.0, -GOAL_DEPTH_M], [0.0, 0.0, float(a)], 10.0)
    for d in START_DEPTHS_CM:
        out[f"gans-tz-{d:03d}cm"] = _base(
            f"Gans test: translation along the optical axis, start {d} cm from the target plane, goal 100 cm",
            ["translation"], [0.0, 0.0, -d / 100.0], [0.0, 0.0, 0.0], 8.0)
    return out


def main(argv: list[str] | None = None) -> None:
    generator_main(__doc__.splitlines()[0], problems, "gans", "gans.py", argv)


if __name__ == "__main__":
    main()
