"""Output hygiene: JSON without NaN or Infinity, output paths checked (writable) before any work is
done, atomic writes (temporary file, then rename) and a lock for folders that several processes write."""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import os
import sys
import tempfile
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from .errors import UsageError


def json_safe(obj: Any) -> Any:
    """A copy of ``obj`` that ``json.dumps(..., allow_nan=False)`` accepts: non-finite floats become None.

    Handles dicts, lists, tuples, dataclasses, numpy scalars and arrays; other objects are returned as they are.
    """
    if isinstance(obj, bool) or obj is None or isinstance(obj, str | int):
        return obj
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if type(obj).__module__ == "numpy":  # scalars and arrays; numpy itself need not be imported here
        tolist = getattr(obj, "tolist", None)
        if tolist is not None:
            return json_safe(tolist())
    if isinstance(obj, dict):
        return {str(k) if not isinstance(k, str) else k: json_safe(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [json_safe(v) for v in obj]
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return json_safe(dataclasses.asdict(obj))
    return obj


def dumps(obj: Any, **kwargs: Any) -> str:
    """``json.dumps`` of :func:`json_safe` (obj): strict JSON, never NaN or Infinity."""
    return json.dumps(json_safe(obj), allow_nan=False, **kwargs)


def check_output_path(path: str | Path, argument: str) -> Path:
    """The path of an output file, checked before a run: its folder exists and is writable, and the path
    is not a folder.

    Nothing is created; a bad path raises :class:`UsageError` naming the argument (the CLI exits 2).
    """
    p = Path(path)
    if p.is_dir():
        raise UsageError(argument, f"{p} is a directory; expected a file path")
    parent = p.parent
    for anc in [parent, *parent.parents]:
        if anc.exists() and not anc.is_dir():
            raise UsageError(argument, f"{anc} is a file, not a directory; expected a path inside a directory")
    if not parent.is_dir():
        raise UsageError(argument, f"no such directory: {parent} (create it first)")
    check_writable_dir(parent, argument)
    return p


# --- writability, atomic writes, folder locks -----------------------------------------------------
def check_writable_dir(folder: str | Path, argument: str) -> None:
    """Raise :class:`UsageError` unless a file can be created in ``folder`` (tried for real: permission
    bits alone say nothing for root, ACLs or read-only mounts). The probe file is removed at once."""
    folder = Path(folder)
    try:
        fd, probe = tempfile.mkstemp(prefix=".vservo-probe-", dir=folder)
    except OSError as exc:
        raise UsageError(argument, f"cannot write into {folder} ({exc.strerror or exc}); expected a writable "
                                   "folder") from None
    os.close(fd)
    with contextlib.suppress(OSError):
        os.unlink(probe)


def _temp_beside(path: Path) -> Path:
    # Same folder (so os.replace is a rename on one file system), same suffix (numpy adds .npz otherwise).
    return path.with_name(f".{path.stem}.{os.getpid()}.{uuid.uuid4().hex[:8]}.tmp{path.suffix}")


@contextlib.contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """A temporary path beside ``path`` to write to; renamed over ``path`` when the block succeeds,
    removed when it raises: a reader never sees a half-written file, and a crash leaves the old one."""
    target = Path(path)
    tmp = _temp_beside(target)
    try:
        yield tmp
        os.replace(tmp, target)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise


def atomic_write_text(path: str | Path, text: str, encoding: str = "utf-8") -> Path:
    """Write ``text`` to ``path`` atomically (temporary file in the same folder, then ``os.replace``)."""
    with atomic_path(path) as tmp:
        tmp.write_text(text, encoding=encoding)
    return Path(path)


_HELD: dict[str, tuple[int, int]] = {}  # lock file -> (fd, depth): the lock is reentrant in one process
LOCK_FILE = ".vservo.lock"


@contextlib.contextmanager
def folder_lock(folder: str | Path, what: str = "this folder", wait_message: bool = True) -> Iterator[None]:
    """Hold an exclusive lock on ``folder`` (``fcntl.flock`` on ``folder/.vservo.lock``) for the block.

    Another process holding it makes this one wait, saying so once on stderr. Reentrant within a
    process; the lock goes with its process (flock is released by the kernel when a process dies).
    """
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    key = str((folder / LOCK_FILE).resolve())
    if key in _HELD:
        fd, depth = _HELD[key]
        _HELD[key] = (fd, depth + 1)
        try:
            yield
        finally:
            fd, depth = _HELD[key]
            _HELD[key] = (fd, depth - 1)
        return
    import fcntl

    fd = os.open(key, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            if wait_message:
                print(f"vservo: another vservo process is writing {what} ({folder}); waiting for it to finish "
                      "(Ctrl-C to stop)", file=sys.stderr, flush=True)
            fcntl.flock(fd, fcntl.LOCK_EX)
        _HELD[key] = (fd, 1)
        try:
            yield
        finally:
            del _HELD[key]
            fcntl.flock(fd, fcntl.LOCK_UN)
    finally:
        os.close(fd)
