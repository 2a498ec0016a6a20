"""The data that ships inside the package: the problem files of the named suites and the sweep specs.

In a source tree ``src/vservo/problems`` and ``src/vservo/sweeps`` are links to the repository's
``problems/`` and ``sweeps/``; an installed wheel carries the files themselves. Everything that
names a suite or a bundled spec resolves it here, through :mod:`importlib.resources`, so an
installed vservo finds them from any folder; a user's own files are always given by path.
"""

from __future__ import annotations

import os
from importlib.resources import files
from pathlib import Path

from .errors import ProblemError


def _packaged(name: str) -> Path:
    root = files("vservo") / name
    path = Path(str(root))
    if not path.is_dir():  # e.g. a zipped install, which importlib.resources cannot show as a folder
        raise ProblemError(str(path), None, f"the package's {name}/ folder is missing (reinstall vservo)")
    return path


def problems_dir() -> Path:
    """The bundled problem files (``$VSERVO_PROBLEMS`` replaces them, e.g. with a checkout's own)."""
    env = os.environ.get("VSERVO_PROBLEMS")
    return Path(env) if env else _packaged("problems")


def sweeps_dir() -> Path:
    """The bundled sweep specs."""
    return _packaged("sweeps")


def bundled_problem(relative: str) -> Path:
    """A problem file that ships in the package, by its path inside the problems folder, e.g.
    ``seed/rotz-90.toml`` (not affected by ``$VSERVO_PROBLEMS``: benches name their own files)."""
    return Path(str(files("vservo").joinpath("problems", *relative.split("/"))))


def bundled_specs() -> dict[str, Path]:
    """The bundled sweep specs by name (the file's stem)."""
    return {p.stem: p for p in sorted(sweeps_dir().glob("*.toml"))}
