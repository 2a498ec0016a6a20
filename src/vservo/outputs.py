"""Output paths of every command that writes files (compare, sweep, replay): checked before anything
runs, one clear error each; and the one way vservo turns a name into a file name."""

from __future__ import annotations

import re
from pathlib import Path

from .errors import ProblemError, UsageError
from .safety import check_writable_dir


class OutputPathError(ProblemError):
    """An output path that cannot be used; names the option, the path and why (exit code 2)."""

    def __init__(self, option: str, path: str | Path, message: str) -> None:
        super().__init__(str(path), option, message)
        self.option = option
        self.text = f"{option} {path}: {message}"

    def __str__(self) -> str:
        return self.text


def _first_existing(path: Path) -> Path:
    p = path
    while not p.exists() and p != p.parent:
        p = p.parent
    return p


def _check_ancestors(path: Path, option: str) -> None:
    """The nearest existing ancestor of ``path`` must be a folder (not a file)."""
    anc = _first_existing(path.parent)
    if anc.exists() and not anc.is_dir():
        raise OutputPathError(option, path, f"{anc} is a file, not a folder")


def _check_writable(path: Path, option: str, folder: Path | None = None) -> None:
    """The nearest existing folder at or above ``folder`` (default ``path``) must take new files (tried
    for real); the error names ``path``."""
    anc = _first_existing(folder if folder is not None else path)
    try:
        check_writable_dir(anc, option)
    except UsageError as exc:
        raise OutputPathError(option, path, exc.detail) from None


def output_dir(path: str | Path, option: str, *, create: bool = True) -> Path:
    """A folder to write into: an existing folder, or one that can be created (``create``: it is);
    either way one vservo can write in, checked before any work."""
    p = Path(path)
    if p.exists() and not p.is_dir():
        raise OutputPathError(option, p, "is a file; expected a folder")
    _check_ancestors(p, option)
    _check_writable(p, option)
    if create:
        try:
            p.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise OutputPathError(option, p, f"cannot create the folder ({exc.strerror or exc})") from None
    return p


def output_file(path: str | Path, option: str, *, create_parents: bool = False) -> Path:
    """A file to write: not a folder; its folder must exist unless ``create_parents`` (then it is made)."""
    p = Path(path)
    if p.is_dir():
        raise OutputPathError(option, p, "is a folder; expected a file name")
    _check_ancestors(p, option)
    _check_writable(p, option, p.parent)
    if not p.parent.is_dir():
        if not create_parents:
            raise OutputPathError(option, p, f"the folder {p.parent} does not exist")
        try:
            p.parent.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise OutputPathError(option, p, f"cannot create the folder ({exc.strerror or exc})") from None
    return p


def slug(text: str, fallback: str = "item") -> str:
    """A file-name-safe form of a name: runs of other characters than letters, digits, '-' and '_'
    become one '_' (``controller.gain`` -> ``controller_gain``)."""
    return re.sub(r"[^A-Za-z0-9_-]+", "_", text).strip("_-") or fallback
