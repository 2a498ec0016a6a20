"""The problem files' JSON Schema (``vservo schema``, docs/problem.schema.json), from the dataclasses of
``schema.py`` and their docstrings, in the form TOML editors read."""

from __future__ import annotations

import dataclasses
import math
from typing import Any

from pydantic import TypeAdapter

from .schema import ROBOT_CLASSES, SECTIONS, Pose, ProblemFile


def json_schema() -> dict[str, Any]:
    """JSON Schema (draft 2020-12) of problem files, for editors (e.g. Taplo, VS Code Even Better TOML)."""
    schema = TypeAdapter(ProblemFile).json_schema()
    docs: dict[str, dict[str, str]] = {}
    for cls in [ProblemFile, *SECTIONS.values(), *ROBOT_CLASSES.values(), Pose]:
        docs[cls.__name__] = {f.name: str(f.metadata["doc"]) for f in dataclasses.fields(cls) if "doc" in f.metadata}

    def annotate(name: str, node: dict) -> None:
        for k, prop in node.get("properties", {}).items():
            if k in docs.get(name, {}):
                prop["description"] = docs[name][k]
            prop.pop("title", None)

    annotate("ProblemFile", schema)
    for name, node in schema.get("$defs", {}).items():
        annotate(name, node)
    schema = _toml_only(schema)
    schema["$schema"] = "https://json-schema.org/draft/2020-12/schema"
    schema["title"] = "vservo problem file"
    return schema


def _toml_only(node: Any) -> Any:
    """TOML has no null and JSON no inf: drop null alternatives and non-finite defaults."""
    if isinstance(node, list):
        return [_toml_only(v) for v in node]
    if not isinstance(node, dict):
        return node
    out = {k: _toml_only(v) for k, v in node.items()}
    if "anyOf" in out:
        alts = [a for a in out["anyOf"] if a != {"type": "null"}]
        if len(alts) == 1:
            del out["anyOf"]
            out = {**alts[0], **out}
        else:
            out["anyOf"] = alts
    if out.get("default", 0) is None or (isinstance(out.get("default"), float) and not math.isfinite(out["default"])):
        out.pop("default")
    return out
