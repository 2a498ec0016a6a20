"""Named problem suites: ``vservo compare --suite NAME`` and ``vservo problems``.

A suite is a list of glob patterns relative to the problems folder that ships in the package
(``vservo.resources``; in a checkout, the repository's ``problems/``).
Patterns with a wildcard may match nothing (a folder another part of the library has not filled yet);
a plain file name must exist, so a suite never silently loses a problem it names.

Some suites also set problem keys (:func:`suite_overrides`, per file): the ``standard`` and ``latency``
suites compare every controller under equal physical limits (issue 10.6): the ``clip`` actuator,
the arms' own limits (the URDF's velocities and the makers' data sheets, ``datasheets.py``), and
the free camera limited as a typical small arm carries a camera, :data:`FREE_CAMERA_LIMITS`. So does
``perception-compare`` (the standard cases, then their rendered and harsh variants), so that its
ideal and rendered runs differ in perception only. The problem files themselves keep the textbook's
ideal plant.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

from .errors import ProblemError

if TYPE_CHECKING:
    from .problem import Problem

#: The free camera's limits under the ``standard`` and ``latency`` suites: 0.5 m/s and 1.5 rad/s per
#: twist component, 2 m/s^2 and 6 rad/s^2 of change (about what a 7-DOF arm such as the panda gives
#: a hand camera at moderate speed scaling: its Cartesian limits are 1.7 m/s, 2.5 rad/s, 13 m/s^2).
FREE_CAMERA_LIMITS: dict[str, Any] = {
    "robot.velocity_max": [0.5, 0.5, 0.5, 1.5, 1.5, 1.5],
    "robot.acceleration_max": [2.0, 2.0, 2.0, 6.0, 6.0, 6.0],
}
#: What every problem of a suite runs with (keys of the problem files); arms keep their own limits.
PHYSICAL: dict[str, Any] = {"plant.actuator": "clip"}

# The representative set `make demo` runs: every kind of problem once, short enough to run all
# controllers in a few minutes on two cores.
STANDARD: tuple[str, ...] = (
    "seed/rotz-90.toml",
    "seed/rotz-180.toml",
    "visp/complex.toml",
    "visp/trans-x-pure.toml",
    "rvc/rotz-2rad.toml",
    "rotz/rotz-2p5.toml",
    "gans/gans-tz-040cm.toml",
    "montecarlo/free-mc-00.toml",
    "montecarlo/panda-mc-00.toml",
    "montecarlo/ur5-mc-00.toml",
    "arms/panda-rotz.toml",
    "arms/panda-wrist-limit.toml",
    "arms/ur5-elbow-fold.toml",
    "arms-extra/panda-image-border.toml",
    "arms-extra/xarm7-joint-limit.toml",
)

# Delayed images at 30 Hz (a common camera): 2 to 4 periods of latency (problems/latency/).
LATENCY: tuple[str, ...] = ("latency/*.toml",)

SUITES: dict[str, tuple[str, ...]] = {
    "seed": ("seed/*.toml",),
    "visp": ("visp/*.toml",),
    "rvc": ("rvc/*.toml",),
    "gans": ("gans/*.toml",),
    "montecarlo": ("montecarlo/*.toml",),
    "standard": STANDARD,
    "latency": LATENCY,
    "arms": ("arms/*.toml", "arms-extra/*.toml", "montecarlo/panda-*.toml", "montecarlo/ur5-*.toml"),
    "perception": ("perception/*.toml",),  # the standard cases rendered (docs/perception.md)
    "perception-harsh": ("perception-harsh/*.toml",),
    # ideal and rendered side by side (issue 12.5): the same cases under the same physical limits
    "perception-compare": (*STANDARD, "perception/*.toml", "perception-harsh/*.toml"),
    "twin": ("twin/*.toml",),  # plant.model = "mujoco", rendered perception: needs the twin extra
    "full": ("**/*.toml",),
}


#: suites whose problems run under equal physical limits (PHYSICAL, FREE_CAMERA_LIMITS)
PHYSICAL_SUITES: tuple[str, ...] = ("standard", "latency", "perception-compare")


def overrides_for(name: str, data: dict[str, Any]) -> dict[str, Any]:
    """The problem keys suite ``name`` sets on a problem whose file contents (parsed TOML) are ``data``.

    Empty for the suites that take their files as they are. Keys the problem file gives itself win:
    a file that states its own ``[robot] velocity_max`` or ``[plant] actuator`` keeps it.
    """
    if name not in PHYSICAL_SUITES:
        return {}
    wanted = dict(PHYSICAL)
    if data.get("robot", {}).get("type", "free") == "free":
        wanted.update(FREE_CAMERA_LIMITS)
    out = {}
    for dotted, value in wanted.items():
        section, _, key = dotted.partition(".")
        if key not in data.get(section, {}):
            out[dotted] = value
    return out


def suite_overrides(name: str, root: str | Path | None = None) -> dict[Path, dict[str, Any]]:
    """Per problem file of suite ``name``, the keys the suite sets on it (files it leaves alone are absent)."""
    if name not in PHYSICAL_SUITES:
        suite_files(name, root)  # an unknown suite still raises
        return {}
    from .problem import read_toml

    out = {}
    for path in suite_files(name, root):
        extra = overrides_for(name, read_toml(path))
        if extra:
            out[path] = extra
    return out


def load_suite(name: str, root: str | Path | None = None) -> list[Problem]:
    """The problems of suite ``name``, loaded with the suite's overrides (:func:`suite_overrides`)."""
    from .problem import load_problem

    extra = suite_overrides(name, root)
    return [load_problem(path, extra.get(path)) for path in suite_files(name, root)]


def problems_root() -> Path:
    """The problems folder of the named suites: the package's own (``$VSERVO_PROBLEMS`` replaces it)."""
    from .resources import problems_dir

    return problems_dir()


def _has_wildcard(pattern: str) -> bool:
    return any(c in pattern for c in "*?[")


def suite_files(name: str, root: str | Path | None = None) -> list[Path]:
    """The problem files of a suite, in the suite's order (each pattern's matches sorted), without repeats."""
    if name not in SUITES:
        raise ProblemError(None, "--suite", f"unknown suite {name!r} (expected one of: {', '.join(SUITES)})")
    base = Path(root) if root is not None else problems_root()
    out: list[Path] = []
    for pattern in SUITES[name]:
        if _has_wildcard(pattern):
            # Generator scripts live under problems/generate; they are not problems.
            matches = sorted(p for p in base.glob(pattern) if "generate" not in p.relative_to(base).parts)
        else:
            path = base / pattern
            if not path.is_file():
                raise ProblemError(str(path), None, f"suite {name!r} names this file but it does not exist")
            matches = [path]
        out.extend(p for p in matches if p not in out)
    return out


def suite_counts(root: str | Path | None = None) -> dict[str, int]:
    """Number of problem files in each suite (-1 for a suite that names a missing file)."""
    counts = {}
    for name in SUITES:
        try:
            counts[name] = len(suite_files(name, root))
        except ProblemError:
            counts[name] = -1
    return counts
