"""Output hygiene: JSON without NaN or Infinity, and output paths checked before any work is done."""

from __future__ import annotations

import dataclasses
import json
import math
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
    """The path of an output file, checked before a run: its folder exists and it is not a folder.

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
    return p
