"""The results store: one SQLite database, one row per run, each run committed as it arrives.

WAL mode keeps every committed row through a crash or a SIGKILL of the sweep process; the run key is
the primary key, so a row can never be duplicated. Only sweep processes write (workers return their
results to them). Several sweep processes may share one file: each claims a run (a lease naming the
process and expiring after a timeout) before it starts it, so no run is done twice.
"""

from __future__ import annotations

import json
import math
import os
import socket
import sqlite3
import threading
import time
import uuid
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import pandas as pd

from ..errors import VservoError
from ..metrics import Metrics

SCHEMA_VERSION = 2
# Metrics-contract columns (docs/metrics.md) with their SQL types; step_time_us and detection_error_px are
# split into one column per statistic. Keys a Metrics object lacks (an older plant) are stored as NULL.
METRIC_COLUMNS: dict[str, str] = {
    "status": "TEXT", "converged": "INTEGER", "time_to_converge_s": "REAL", "final_error_px": "REAL",
    "max_retreat_m": "REAL", "min_image_margin_px": "REAL", "visibility_violation_px": "REAL",
    "joint_limit_violation_rad": "REAL", "retreat_violation_m": "REAL", "camera_path_m": "REAL",
    "image_path_px": "REAL", "steps": "INTEGER", "step_time_us_median": "REAL", "step_time_us_p99": "REAL",
    "step_time_us_max": "REAL", "min_perceptibility": "REAL",
    "peak_velocity_ratio": "REAL", "peak_acceleration_ratio": "REAL", "peak_speed_m_s": "REAL",
    "peak_angular_speed_rad_s": "REAL", "saturated_fraction": "REAL", "detection_error_px_median": "REAL",
    "detection_error_px_p99": "REAL", "detection_error_px_max": "REAL", "frames_missing": "INTEGER",
    "peak_jerk_ratio": "REAL", "peak_cartesian_ratio": "REAL", "clipped_fraction": "REAL", "max_clip_excess": "REAL",
    "final_error_reason": "TEXT", "max_view_angle_deg": "REAL", "lookahead_s": "REAL", "path_efficiency": "REAL",
}
# Metrics keys whose value is {"median", "p99", "max"}.
STAT_METRICS = ("step_time_us", "detection_error_px")
STATS = ("median", "p99", "max")
RUN_COLUMNS: dict[str, str] = {
    "run_key": "TEXT PRIMARY KEY", "sweep": "TEXT", "problem": "TEXT", "problem_path": "TEXT",
    "problem_hash": "TEXT", "controller": "TEXT", "params": "TEXT", "overrides": "TEXT", "varied": "TEXT",
    **METRIC_COLUMNS,
    "message": "TEXT", "min_joint_margin_rad": "REAL", "t_max": "REAL",
    "error": "TEXT", "wall_time_s": "REAL", "worker": "TEXT", "attempts": "INTEGER", "vservo_version": "TEXT",
    "code": "TEXT", "finished_at": "REAL",
}
# Columns that change from one identical run to the next (excluded when comparing sweeps).
TIMING_COLUMNS = ("step_time_us_median", "step_time_us_p99", "step_time_us_max", "wall_time_s", "worker",
                  "finished_at", "attempts")
# Statuses of runs that produced no metrics.
ERROR_STATUS = "error"  # the run raised (a bad model, a failed reset...): a result of the code and its input
FAILED_STATUS = "failed"  # the harness failed it (its worker died on every attempt): retried by a plain rerun
LEASE_S = 600.0  # a claim expires this long after its last renewal (a sweep process renews its claims)
LEASE_BUSY_TIMEOUT_S = 2.0  # the lease thread waits this long for a busy database (forks wait for it meanwhile)
# The single-process step-time pass of a comparison report (one row per run).
TIMING_TABLE: dict[str, str] = {
    "run_key": "TEXT PRIMARY KEY", "median_us": "REAL", "min_us": "REAL", "max_us": "REAL", "wall_median_us": "REAL",
    "passes": "INTEGER",
    "states": "INTEGER", "others_cores": "REAL", "cores": "INTEGER", "host": "TEXT", "measured_at": "REAL",
}


class StoreError(VservoError):
    """The results file cannot be used (not a sweep database, or a newer schema)."""


def metrics_row(metrics: dict[str, Any]) -> dict[str, Any]:
    """Flatten a ``Metrics.to_dict()`` into the store's metric columns."""
    missing = set(Metrics.keys()) - set(metrics)
    if missing:
        raise ValueError(f"metrics lack the contract keys {sorted(missing)}")
    row = {k: metrics[k] for k in METRIC_COLUMNS if k in metrics}
    for name in STAT_METRICS:
        stats = metrics.get(name)
        for s in STATS:
            row[f"{name}_{s}"] = stats.get(s) if isinstance(stats, dict) else None
    row["converged"] = int(bool(metrics["converged"]))
    for k, v in row.items():  # SQLite has no inf: the metrics keep finite values, guard anyway
        if isinstance(v, float) and not math.isfinite(v):
            row[k] = None
    return row


def owner_id() -> str:
    """This process as a claim owner: host, pid and a random token (a reused pid is another owner)."""
    return f"{socket.gethostname()}:{os.getpid()}:{uuid.uuid4().hex[:8]}"


def _owner_alive(owner: str) -> bool:
    """False when the owner is a process of this host that no longer exists (its claims are stale)."""
    host, _, rest = owner.partition(":")
    pid = rest.partition(":")[0]
    if host != socket.gethostname() or not pid.isdigit():
        return True  # another machine: only the lease's expiry tells
    try:
        os.kill(int(pid), 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


# A process forked while another thread is inside SQLite inherits SQLite's allocator mutex held, and hangs on
# its first SQLite call (compare forks its workers while a lease thread renews claims): the lease thread
# touches SQLite only under this lock, and a fork waits for it.
_IN_SQLITE = threading.Lock()
if hasattr(os, "register_at_fork"):
    os.register_at_fork(before=_IN_SQLITE.acquire, after_in_parent=_IN_SQLITE.release,
                        after_in_child=_IN_SQLITE.release)


class LeaseKeeper:
    """Renews a store owner's claims from a background thread (its own connection) every
    ``interval_s``, so a long run keeps its lease; use as a context manager around the runs."""

    def __init__(self, path: str | Path, owner: str, lease_s: float = LEASE_S, interval_s: float | None = None
                 ) -> None:
        self.path, self.owner, self.lease_s = str(path), owner, lease_s
        self.interval_s = interval_s if interval_s is not None else lease_s / 4
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="vservo-lease", daemon=True)

    def _loop(self) -> None:
        with _IN_SQLITE:
            conn = sqlite3.connect(self.path, timeout=LEASE_BUSY_TIMEOUT_S, isolation_level=None)
        try:
            while not self._stop.wait(self.interval_s):
                with _IN_SQLITE:
                    try:
                        conn.execute("UPDATE claims SET expires = ? WHERE owner = ?",
                                     (time.time() + self.lease_s, self.owner))
                    except sqlite3.Error:  # busy for longer than the timeout: try again next time
                        pass
        finally:
            with _IN_SQLITE:
                conn.close()

    def __enter__(self) -> LeaseKeeper:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(timeout=10)


class ResultsStore:
    """A sweep's SQLite results database (created if missing)."""

    def __init__(self, path: str | Path, *, create: bool = True) -> None:
        self.path = Path(path)
        if not create and not self.path.is_file():
            raise StoreError(f"{self.path}: no such results file")
        _check_header(self.path, create)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.owner = owner_id()
        # isolation_level=None: explicit transactions, one per committed run.
        self.conn = sqlite3.connect(str(self.path), timeout=30.0, isolation_level=None, )
        try:
            self.conn.execute("PRAGMA journal_mode=WAL")
            self.conn.execute("PRAGMA synchronous=NORMAL")  # WAL + NORMAL: durable against process death
            self._init_schema(create)
            # Overwritten pages show up here, not as a traceback in the middle of a sweep or a summary.
            bad = [r[0] for r in self.conn.execute("PRAGMA quick_check(5)")]
            if bad != ["ok"]:
                raise StoreError(f"{self.path}: the results database is corrupt ({'; '.join(bad)[:200]}); expected "
                                 "an intact SQLite file: restore it, or write to a new --out file")
        except sqlite3.DatabaseError as exc:
            self.conn.close()
            raise StoreError(f"{self.path}: not a sweep results database, or a corrupt one ({exc}); expected a "
                             "file written by `vservo sweep run` or `vservo compare`") from None
        except StoreError:
            self.conn.close()
            raise

    def _init_schema(self, create: bool) -> None:
        tables = {r[0] for r in self.conn.execute("SELECT name FROM sqlite_master WHERE type='table'")}
        if "runs" in tables:
            version = self.get_meta("schema_version")
            if version is not None and int(version) > SCHEMA_VERSION:
                raise StoreError(f"{self.path}: written by a newer vservo (schema {version})")
            have = {r[1] for r in self.conn.execute("PRAGMA table_info(runs)")}
            if "run_key" not in have:
                raise StoreError(f"{self.path}: has a 'runs' table that is not a vservo sweep's")
            for col, typ in RUN_COLUMNS.items():  # columns added by a later schema stay readable
                if col not in have:
                    self.conn.execute(f"ALTER TABLE runs ADD COLUMN {col} {typ}")
            self._create_side_tables()
            return
        if not create:
            raise StoreError(f"{self.path}: not a sweep results database (no 'runs' table)")
        cols = ", ".join(f"{c} {t}" for c, t in RUN_COLUMNS.items())
        self.conn.execute("BEGIN")
        self.conn.execute(f"CREATE TABLE IF NOT EXISTS runs ({cols})")
        self.conn.execute("CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT)")
        self.conn.execute("INSERT OR REPLACE INTO meta VALUES ('schema_version', ?)", (str(SCHEMA_VERSION),))
        self.conn.execute("COMMIT")
        self._create_side_tables()

    def _create_side_tables(self) -> None:
        timing = ", ".join(f"{c} {t}" for c, t in TIMING_TABLE.items())
        self.conn.execute("CREATE TABLE IF NOT EXISTS claims (run_key TEXT PRIMARY KEY, owner TEXT, expires REAL)")
        self.conn.execute(f"CREATE TABLE IF NOT EXISTS step_timings ({timing})")
        have = {r[1] for r in self.conn.execute("PRAGMA table_info(step_timings)")}
        for col, typ in TIMING_TABLE.items():
            if col not in have:
                self.conn.execute(f"ALTER TABLE step_timings ADD COLUMN {col} {typ}")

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
        """Insert one run, release its claim and commit; False (and nothing written) if its key is
        already stored, unless ``replace`` (used to run again runs that errored or failed)."""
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
        self.conn.execute("BEGIN IMMEDIATE")
        try:
            cur = self.conn.execute(f"{verb} INTO runs ({', '.join(cols)}) VALUES ({', '.join('?' * len(cols))})",
                                    [row[c] for c in cols])
            self.conn.execute("DELETE FROM claims WHERE run_key = ? AND owner = ?", (row["run_key"], self.owner))
            self.conn.execute("COMMIT")
        except BaseException:
            self.conn.execute("ROLLBACK")
            raise
        return cur.rowcount == 1

    # --- claims (leases) ---
    def claim(self, key: str, *, replace: bool = False, lease_s: float = LEASE_S) -> bool:
        """Take the run ``key`` for this process, unless it is stored (and not to be ``replace``-d) or
        another live process holds an unexpired claim on it."""
        now = time.time()
        self.conn.execute("BEGIN IMMEDIATE")  # one writer at a time: two processes cannot both win
        try:
            if not replace and self.conn.execute("SELECT 1 FROM runs WHERE run_key = ?", (key,)).fetchone():
                self.conn.execute("COMMIT")
                return False
            held = self.conn.execute("SELECT owner, expires FROM claims WHERE run_key = ?", (key,)).fetchone()
            if held and held[0] != self.owner and held[1] > now and _owner_alive(held[0]):
                self.conn.execute("COMMIT")
                return False
            self.conn.execute("INSERT OR REPLACE INTO claims VALUES (?, ?, ?)", (key, self.owner, now + lease_s))
            self.conn.execute("COMMIT")
            return True
        except BaseException:
            self.conn.execute("ROLLBACK")
            raise

    def renew_claims(self, lease_s: float = LEASE_S) -> None:
        """Extend every claim of this process (called periodically while its runs are in flight)."""
        self.conn.execute("UPDATE claims SET expires = ? WHERE owner = ?", (time.time() + lease_s, self.owner))

    def release_claims(self) -> None:
        """Drop this process's remaining claims (runs it did not finish: another process may take them)."""
        self.conn.execute("DELETE FROM claims WHERE owner = ?", (self.owner,))

    def claimed_elsewhere(self, keys: Iterable[str]) -> dict[str, str]:
        """Of ``keys``, those another live process holds an unexpired claim on: key -> owner."""
        now, wanted = time.time(), set(keys)
        rows = self.conn.execute("SELECT run_key, owner, expires FROM claims WHERE owner != ?", (self.owner,))
        return {k: o for k, o, e in rows if k in wanted and e > now and _owner_alive(o)}

    # --- step timings (comparison reports) ---
    def timings(self, keys: Iterable[str]) -> dict[str, dict[str, Any]]:
        """Stored step-time measurements of the given runs: key -> row."""
        wanted = set(keys)
        cur = self.conn.execute(f"SELECT {', '.join(TIMING_TABLE)} FROM step_timings")
        return {r[0]: dict(zip(TIMING_TABLE, r, strict=True)) for r in cur if r[0] in wanted}

    def add_timing(self, row: dict[str, Any]) -> None:
        """Store (or replace) one run's step-time measurement."""
        cols = [c for c in TIMING_TABLE if c in row]
        self.conn.execute(f"INSERT OR REPLACE INTO step_timings ({', '.join(cols)}) VALUES "
                          f"({', '.join('?' * len(cols))})", [row[c] for c in cols])

    def count(self) -> int:
        return int(self.conn.execute("SELECT COUNT(*) FROM runs").fetchone()[0])

    def dataframe(self, keys: Iterable[str] | None = None) -> pd.DataFrame:
        """The runs (all, or those with the given keys) as a DataFrame, see :func:`read_results`."""
        try:
            df = pd.read_sql_query("SELECT * FROM runs ORDER BY finished_at, run_key", self.conn)
        except (sqlite3.DatabaseError, pd.errors.DatabaseError) as exc:
            raise StoreError(f"{self.path}: cannot read the runs ({exc}); the results database is damaged") from None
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


SQLITE_HEADER = b"SQLite format 3\x00"


def _check_header(path: Path, create: bool) -> None:
    """Refuse, before SQLite touches it, a file that is not an SQLite database: an empty file given to a
    reader (``sweep summary``, ``export``) would otherwise be turned into one; any other file would be
    reported half-way through the work."""
    if not path.is_file():
        return
    try:
        with path.open("rb") as f:
            head = f.read(len(SQLITE_HEADER))
    except OSError as exc:
        raise StoreError(f"{path}: cannot read the results file ({exc.strerror or exc})") from None
    if not head:
        if not create:
            raise StoreError(f"{path}: an empty file; expected a results database written by `vservo sweep run`")
        return  # an empty file given as a sweep's --out: the new database goes there
    if head != SQLITE_HEADER:
        raise StoreError(f"{path}: not an SQLite database (its first bytes are {head[:8]!r}); expected a results "
                         "database written by `vservo sweep run` or `vservo compare`")


def decode(df: pd.DataFrame) -> pd.DataFrame:
    """Typed columns: converged as bool (NA when the run produced no metrics), and one column per
    varied key (``controller.gain``, ``sim.noise_px``...) from the ``varied`` JSON."""
    df = df.reset_index(drop=True)
    df["converged"] = df["converged"].map(lambda v: None if v is None or pd.isna(v) else bool(v)).astype("boolean")
    varied: list[dict[str, Any]] = [json.loads(v) if isinstance(v, str) else {} for v in df.get("varied", [])]
    keys = list(dict.fromkeys(k for d in varied for k in d))
    for k in keys:
        df[k] = [d.get(k) for d in varied]
    df.attrs["varied_keys"] = keys
    return df


def read_results(path: str | Path) -> pd.DataFrame:
    """Every run of a results file as a DataFrame (``df.attrs["varied_keys"]`` lists the varied columns)."""
    with ResultsStore(path, create=False) as store:
        return store.dataframe()
