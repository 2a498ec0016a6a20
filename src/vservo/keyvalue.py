"""``key=value`` arguments (``--param``) with the value parsed as TOML, for every command that takes them."""

from __future__ import annotations

import tomllib
from typing import Any

from .errors import UsageError


def parse_param(text: str) -> tuple[str, Any]:
    """``key=value`` with the value parsed as TOML (a bare word is taken as a string)."""
    if "=" not in text:
        raise UsageError("--param", f"expected key=value, got {text!r}")
    key, raw = text.split("=", 1)
    key = key.strip()
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw
    return key, value


def parse_params(items: list[str] | None) -> dict[str, Any]:
    """Every ``--param`` of a command as a dict (a later key replaces an earlier one)."""
    return dict(parse_param(p) for p in items or [])
