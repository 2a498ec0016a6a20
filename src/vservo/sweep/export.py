"""``vservo sweep export``: a results database as one flat CSV or Parquet table."""

from __future__ import annotations

from pathlib import Path

import pandas as pd

from ..outputs import output_file
from ..safety import atomic_path
from .spec import SpecError
from .store import read_results

FORMATS = ("csv", "parquet")


def flat_table(df: pd.DataFrame) -> pd.DataFrame:
    """The results with JSON columns kept as text and one typed column per varied key."""
    out = df.copy()
    for k in df.attrs.get("varied_keys", []):
        # A varied key can mix types (choice of strings and numbers): keep it as text then.
        col = out[k]
        if col.map(lambda v: isinstance(v, str)).any() and not col.map(lambda v: isinstance(v, str) or v is None).all():
            out[k] = col.map(lambda v: None if v is None else str(v))
    return out


def export(results: str | Path, output: str | Path, fmt: str) -> int:
    """Write every run of ``results`` to ``output`` as ``csv`` or ``parquet``; returns the row count."""
    if fmt not in FORMATS:
        raise SpecError("sweep arguments", "format", f"expected one of {', '.join(FORMATS)}, got {fmt!r}")
    output = output_file(output, "--output")  # its folder must exist: never created here
    if fmt == "parquet":
        from ..errors import require_extra

        require_extra("pyarrow", "sweep", "--format parquet")
    df = flat_table(read_results(results))
    with atomic_path(output) as tmp:  # never half a file where the last export was
        if fmt == "csv":
            df.to_csv(tmp, index=False)
        else:
            df.to_parquet(tmp, index=False, engine="pyarrow")
    return len(df)
