"""The results store: one SQLite database, one row per run, each run committed as it arrives.

WAL mode keeps every committed row through a crash or a SIGKILL of the sweep process; the run key is
the primary key, so a row can never be duplicated. Only the sweep process writes (workers return
their results to it).
"""

from __future__ import annotations

import json
import math
import sqlite3
import time
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import pandas as pd

from ..errors import VservoError
from ..metrics import Metrics

SCHEMA_VERSION = 1
# Metrics-contract columns (DESIGN §4) with their SQL types; step_time_us is split into three columns.
METRIC_COLUMNS: dict[str, str] = {
    "status": "TEXT", "converged": "INTEGER", "time_to_converge_s": "REAL", "final_error_px": "REAL",
    "max_retreat_m": "REAL", "min_image_margin_px": "REAL", "visibility_violation_px": "REAL",
    "joint_limit_violation_rad": "REAL", "retreat_violation_m": "REAL", "camera_path_m": "REAL",
    "image_path_px": "REAL", "steps": "INTEGER", "step_time_us_median": "REAL", "step_time_us_p99": "REAL",
    "step_time_us_max": "REAL", "min_perceptibility": "REAL",
}
RUN_COLUMNS: dict[str, str] = {
    "run_key": "TEXT PRIMARY KEY", "sweep": "TEXT", "problem": "TEXT", "problem_path": "TEXT",
    "problem_hash": "TEXT", "controller": "TEXT", "params": "TEXT", "overrides": "TEXT", "varied": "TEXT",
    **METRIC_COLUMNS,
    "error": "TEXT", "wall_time_s": "REAL", "worker": "TEXT", "attempts": "INTEGER", "vservo_version": "TEXT",
    "finished_at": "REAL",
}
# Columns that change from one identical run to the next (excluded when comparing sweeps).
TIMING_COLUMNS = ("step_time_us_median", "step_time_us_p99", "step_time_us_max", "wall_time_s", "worker",
                  "finished_at", "attempts")
# Statuses of runs that produced no metrics.
ERROR_STATUS = "error"  # the run raised
FAILED_STATUS = "failed"  # its worker died on every attempt


class StoreError(VservoError):
    """The results file cannot be used (not a sweep database, or a newer schema)."""


def metrics_row(metrics: dict[str, Any]) -> dict[str, Any]:
    """Flatten a ``Metrics.to_dict()`` into the store's metric columns."""
    missing = set(Metrics.keys()) - set(metrics)
    if missing:
        raise ValueError(f"metrics lack the contract keys {sorted(missing)}")
    row = {k: metrics[k] for k in METRIC_COLUMNS if k in metrics}
    st = metrics["step_time_us"]
    row.update(step_time_us_median=st["median"], step_time_us_p99=st["p99"], step_time_us_max=st["max"])
    row["converged"] = int(bool(metrics["converged"]))
    for k, v in row.items():  # SQLite has no inf: the metrics keep finite values, guard anyway
        if isinstance(v, float) and not math.isfinite(v):
            row[k] = None
    return row


class ResultsStore:
    """A sweep's SQLite results database (created if missing)."""

    def __init__(self, path: str | Path, *, create: bool = True) -> None:
        self.path = Path(path)
        if not create and not self.path.is_file():
            raise StoreError(f"{self.path}: no such results file")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        # isolation_level=None: explicit transactions, one per committed run.
        self.conn = sqlite3.connect(str(self.path), timeout=30.0, isolation_level=None)
        try:
            self.conn.execute("PRAGMA journal_mode=WAL")
            self.conn.execute("PRAGMA synchronous=NORMAL")  # WAL + NORMAL: durable against process death
            self._init_schema(create)
        except sqlite3.DatabaseError as exc:
            self.conn.close()
            raise StoreError(f"{self.path}: not a sweep results database ({exc})") from exc

    def _init_schema(self, create: bool) -> None:
        tables = {r[0] for r in self.conn.execute("SELECT name FROM sqlite_master WHERE type='table'")}
        if "runs" in tables:
            version = self.get_meta("schema_version")
            if version is not None and int(version) > SCHEMA_VERSION:
                raise StoreError(f"{self.path}: written by a newer vservo (schema {version})")
            have = {r[1] for r in self.conn.execute("PRAGMA table_info(runs)")}
            if "run_key" not in have:
                raise StoreError(f"{self.path}: has a 'runs' table that is not a vservo sweep's")
            for col, typ in RUN_COLUMNS.items():  # columns added by a later schema (none yet) stay readable
                if col not in have:
                    self.conn.execute(f"ALTER TABLE runs ADD COLUMN {col} {typ}")
            return
        if not create:
            raise StoreError(f"{self.path}: not a sweep results database (no 'runs' table)")
        cols = ", ".join(f"{c} {t}" for c, t in RUN_COLUMNS.items())
        self.conn.execute("BEGIN")
        self.conn.execute(f"CREATE TABLE IF NOT EXISTS runs ({cols})")
        self.conn.execute("CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT)")
        self.conn.execute("INSERT OR REPLACE INTO meta VALUES ('schema_version', ?)", (str(SCHEMA_VERSION),))
        self.conn.execute("COMMIT")

    # --- meta ---
    def get_meta(self, key: str) -> str | None:
        try:
            row = self.conn.execute("SELECT value FROM meta WHERE key = ?", (key,)).fetchone()
        except sqlite3.OperationalError:
            return None
        return None if row is None else row[0]

    def set_meta(self, key: str, value: str) -> None:
        self.conn.execute("INSERT OR REPLACE INTO meta VALUES (?, ?)", (key, value))

    # --- runs ---
    def finished_keys(self, statuses_to_retry: Iterable[str] = ()) -> set[str]:
        """Keys of stored runs, less those whose status is in ``statuses_to_retry``."""
        retry = tuple(statuses_to_retry)
        if retry:
            q = f"SELECT run_key FROM runs WHERE status NOT IN ({', '.join('?' * len(retry))})"
            return {r[0] for r in self.conn.execute(q, retry)}
        return {r[0] for r in self.conn.execute("SELECT run_key FROM runs")}

    def add(self, row: dict[str, Any], *, replace: bool = False) -> bool:
        """Insert one run and commit it; False (and nothing written) if its key is already stored,
        unless ``replace`` (used to retry runs that errored or failed)."""
        unknown = set(row) - set(RUN_COLUMNS)
        if unknown:
            raise ValueError(f"unknown result columns {sorted(unknown)}")
        row = dict(row)
        for k in ("params", "overrides", "varied"):
            if k in row and not isinstance(row[k], str):
                row[k] = json.dumps(row[k], sort_keys=True)
        row.setdefault("finished_at", time.time())
        cols = list(row)
        verb = "INSERT OR REPLACE" if replace else "INSERT OR IGNORE"
        cur = self.conn.execute(f"{verb} INTO runs ({', '.join(cols)}) VALUES ({', '.join('?' * len(cols))})",
                                [row[c] for c in cols])
        return cur.rowcount == 1

    def count(self) -> int:
        return int(self.conn.execute("SELECT COUNT(*) FROM runs").fetchone()[0])

    def dataframe(self, keys: Iterable[str] | None = None) -> pd.DataFrame:
        """The runs (all, or those with the given keys) as a DataFrame, see :func:`read_results`."""
        df = pd.read_sql_query("SELECT * FROM runs ORDER BY finished_at, run_key", self.conn)
        if keys is not None:
            order = {k: i for i, k in enumerate(keys)}
            df = df[df["run_key"].isin(order)].copy()
            df["_order"] = df["run_key"].map(order)
            df = df.sort_values("_order").drop(columns="_order")
        return decode(df)

    def close(self) -> None:
        self.conn.close()

    def __enter__(self) -> ResultsStore:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def decode(df: pd.DataFrame) -> pd.DataFrame:
    """Typed columns: converged as bool (NA when the run produced no metrics), and one column per
    varied key (``controller.gain``, ``sim.noise_px``...) from the ``varied`` JSON."""
    df = df.reset_index(drop=True)
    df["converged"] = df["converged"].map(lambda v: None if v is None or pd.isna(v) else bool(v)).astype("boolean")
    varied = [json.loads(v) if isinstance(v, str) else {} for v in df.get("varied", [])]
    keys = list(dict.fromkeys(k for d in varied for k in d))
    for k in keys:
        df[k] = [d.get(k) for d in varied]
    df.attrs["varied_keys"] = keys
    return df


def read_results(path: str | Path) -> pd.DataFrame:
    """Every run of a results file as a DataFrame (``df.attrs["varied_keys"]`` lists the varied columns)."""
    with ResultsStore(path, create=False) as store:
        return store.dataframe()
