"""Named problem suites: ``vservo compare --suite NAME`` and ``vservo problems``.

A suite is a list of glob patterns relative to the problems folder (the repository's ``problems/``).
Patterns with a wildcard may match nothing (a folder another part of the library has not filled yet);
a plain file name must exist, so a suite never silently loses a problem it names.
"""

from __future__ import annotations

import os
from pathlib import Path

from .errors import ProblemError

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

SUITES: dict[str, tuple[str, ...]] = {
    "seed": ("seed/*.toml",),
    "visp": ("visp/*.toml",),
    "rvc": ("rvc/*.toml",),
    "gans": ("gans/*.toml",),
    "montecarlo": ("montecarlo/*.toml",),
    "standard": STANDARD,
    "arms": ("arms/*.toml", "arms-extra/*.toml", "montecarlo/panda-*.toml", "montecarlo/ur5-*.toml"),
    "perception": ("perception/*.toml",),  # the standard cases rendered (DESIGN §3c)
    "perception-harsh": ("perception-harsh/*.toml",),
    "twin": ("twin/*.toml",),  # plant.model = "mujoco", rendered perception: needs the twin extra
    "full": ("**/*.toml",),
}


def problems_root() -> Path:
    """The problems folder: ``$VSERVO_PROBLEMS``, else ``./problems``, else the repository's ``problems/``."""
    env = os.environ.get("VSERVO_PROBLEMS")
    if env:
        return Path(env)
    cwd = Path("problems")
    if cwd.is_dir():
        return cwd
    return Path(__file__).resolve().parents[2] / "problems"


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
