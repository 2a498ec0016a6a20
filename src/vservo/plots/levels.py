"""How a sweep's results are grouped for its tables and figures: the levels of a varied key, and success.

Shared by the sweep summary (``vservo.sweep.summary``) and its figures (``vservo.plots.sweep``), one
floor below both.
"""

from __future__ import annotations

import math

import pandas as pd

MAX_LEVELS = 12  # a key with more distinct values than this is binned
N_BINS = 8


def _success(df: pd.DataFrame) -> pd.Series:
    return df["converged"].astype("boolean").fillna(False).astype(bool)


def _levels(values: pd.Series) -> tuple[pd.Series, list, bool]:
    """Map a parameter column to plot levels: (level per row, ordered levels, numeric axis?)."""
    present = values.dropna()
    numeric = bool(len(present)) and all(isinstance(v, int | float) and not isinstance(v, bool) for v in present)
    distinct = sorted(set(present), key=lambda v: (str(type(v)), v)) if len(present) else []
    if numeric and len(distinct) > MAX_LEVELS:
        num = pd.to_numeric(values, errors="coerce")
        bins = pd.qcut(num, q=N_BINS, duplicates="drop")
        centres = bins.map(lambda iv: float(num[(num > iv.left) & (num <= iv.right)].median())
                           if isinstance(iv, pd.Interval) else None)
        lev = sorted(set(centres.dropna()))
        return centres, lev, True
    if numeric:
        return values, distinct, True
    as_text = values.map(lambda v: None if v is None or (isinstance(v, float) and math.isnan(v)) else str(v))
    return as_text, sorted(set(as_text.dropna())), False
