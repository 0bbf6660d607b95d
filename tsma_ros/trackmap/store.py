"""The track map's store: SQLite from the standard library, WAL mode, one transaction per pass.

Tables: ``meta`` (the schema version), ``passes`` (one row per ingested pass: where it came from,
which vehicle, when, how fast, which solver and settings, the chainage shift and scale that
aligned it, whether it is fused and why not), ``estimates`` (the pass's sleepers: chainage in the
pass's own odometry, stiffness, sigma, quality) and ``alerts``. A pass is written in one
transaction, so a crash mid-ingest leaves no partial pass; the same source ingested twice into the
same track adds nothing (a unique content hash). WAL lets a reader read while another process
writes (the node and a batch at once).
"""

from __future__ import annotations

import hashlib
import sqlite3
from dataclasses import dataclass
from pathlib import Path

import numpy as np

SCHEMA_VERSION = 5
DEFAULT_DB = "tsma_map.sqlite"


class StoreError(ValueError):
    """A store the user pointed at is unusable (newer schema, unknown track): exit status 2."""


_SCHEMA_V1 = """
CREATE TABLE passes (
    id INTEGER PRIMARY KEY,
    track_id TEXT NOT NULL,
    source_hash TEXT NOT NULL,
    source TEXT NOT NULL,
    vehicle_id TEXT NOT NULL,
    start_utc TEXT NOT NULL,
    mean_speed_m_s REAL,
    solver TEXT NOT NULL,
    config_hash TEXT NOT NULL,
    software TEXT NOT NULL,
    shift_m REAL,
    scale REAL,
    fused INTEGER NOT NULL,
    reason TEXT NOT NULL DEFAULT '',
    ingested_utc TEXT NOT NULL,
    UNIQUE (track_id, source_hash)
);
CREATE TABLE estimates (
    pass_id INTEGER NOT NULL REFERENCES passes(id) ON DELETE CASCADE,
    chainage_m REAL NOT NULL,
    stiffness_n_per_m REAL NOT NULL,
    stddev_n_per_m REAL,
    quality REAL
);
CREATE INDEX estimates_pass ON estimates(pass_id);
CREATE TABLE alerts (
    track_id TEXT NOT NULL,
    chainage_m REAL NOT NULL,
    start_m REAL NOT NULL,
    end_m REAL NOT NULL,
    kind TEXT NOT NULL,
    change_fraction REAL,
    z REAL,
    first_seen_utc TEXT NOT NULL,
    last_seen_utc TEXT NOT NULL
);
CREATE INDEX alerts_track ON alerts(track_id);
"""

# Version 2: which vehicle calibration each pass was inferred with (issue 18's provenance); the
# passes a version-1 store holds were inferred before calibrations existed, with unknown values.
_V1_TO_V2 = """
ALTER TABLE passes ADD COLUMN vehicle_calibration TEXT NOT NULL DEFAULT 'unknown'
"""

# Version 3 (issue 26): what a joint solve needs of each pass, so that it does not need the bags
# (``pass_data``: trackmap/passdata.py), and the joint solutions with their windows. The passes a
# version-2 store holds have no measurements: a solve leaves them out, with the reason.
_V2_TO_V3 = """
CREATE TABLE pass_data (
    pass_id INTEGER PRIMARY KEY REFERENCES passes(id) ON DELETE CASCADE,
    samples INTEGER NOT NULL,
    data BLOB NOT NULL
);
CREATE TABLE solutions (
    id INTEGER PRIMARY KEY,
    track_id TEXT NOT NULL,
    since_utc TEXT NOT NULL DEFAULT '',
    until_utc TEXT NOT NULL DEFAULT '',
    first_pass_utc TEXT NOT NULL,
    last_pass_utc TEXT NOT NULL,
    created_utc TEXT NOT NULL,
    passes INTEGER NOT NULL,
    left_out INTEGER NOT NULL,
    summary TEXT NOT NULL
);
CREATE INDEX solutions_track ON solutions(track_id);
CREATE TABLE solution_rows (
    solution_id INTEGER NOT NULL REFERENCES solutions(id) ON DELETE CASCADE,
    chainage_m REAL NOT NULL,
    stiffness_n_per_m REAL NOT NULL,
    stddev_n_per_m REAL NOT NULL
);
CREATE INDEX solution_rows_solution ON solution_rows(solution_id);
CREATE TABLE solution_geometry (
    solution_id INTEGER NOT NULL REFERENCES solutions(id) ON DELETE CASCADE,
    chainage_m REAL NOT NULL,
    level_m REAL NOT NULL,
    stddev_m REAL NOT NULL
);
CREATE INDEX solution_geometry_solution ON solution_geometry(solution_id);
"""

# Version 4 (issue 34): a solution's unloaded level at the solve's own nodes (ten a bay), which a
# train's map prior rides on: solution_geometry's 0.25 m rows lose the level's short waves, whose
# response is the largest part of the bogie's on uneven rail. Earlier solutions have none.
_V3_TO_V4 = """
CREATE TABLE solution_level (
    solution_id INTEGER NOT NULL REFERENCES solutions(id) ON DELETE CASCADE,
    chainage_m REAL NOT NULL,
    level_m REAL NOT NULL,
    stddev_m REAL NOT NULL
);
CREATE INDEX solution_level_solution ON solution_level(solution_id)
"""

# Version 5 (issue 33): each track's belief (trackmap/belief.py): the posterior of its latest
# solution, the prior of its next update, with the passes in it. Stored with its solution, in one
# transaction. A store of version 4 has none: its next solve is from scratch.
_V4_TO_V5 = """
CREATE TABLE beliefs (
    track_id TEXT PRIMARY KEY,
    solution_id INTEGER NOT NULL REFERENCES solutions(id) ON DELETE CASCADE,
    time_utc TEXT NOT NULL,
    pass_ids TEXT NOT NULL,
    data BLOB NOT NULL
)
"""

# version -> the SQL that takes a store from the version before to it
MIGRATIONS = {1: _SCHEMA_V1, 2: _V1_TO_V2, 3: _V2_TO_V3, 4: _V3_TO_V4, 5: _V4_TO_V5}


@dataclass
class PassRecord:
    id: int
    track_id: str
    source_hash: str
    source: str
    vehicle_id: str
    start_utc: str
    mean_speed_m_s: float | None
    solver: str
    config_hash: str
    software: str
    shift_m: float | None
    scale: float | None
    fused: bool
    reason: str
    ingested_utc: str
    vehicle_calibration: str = "unknown"


PASS_COLUMNS = [f for f in PassRecord.__dataclass_fields__]


def content_hash(path: str | Path) -> str:
    """SHA-256 of a bag's content: its .mcap file(s) in name order (a bag folder) or the file."""
    p = Path(path)
    files = sorted(p.glob("*.mcap")) if p.is_dir() else [p]
    h = hashlib.sha256()
    for f in files:
        with f.open("rb") as fh:
            for block in iter(lambda: fh.read(1 << 20), b""):
                h.update(block)
    return h.hexdigest()


class MapStore:
    def __init__(self, path: str | Path, create: bool = True, any_thread: bool = False) -> None:
        """``any_thread``: the connection may be used from another thread than the one that opened it
        (the node's worker writes, its main thread closes); the caller serialises the access."""
        self.path = Path(path)
        if not create and not self.path.exists():
            raise StoreError(f"track map '{self.path}' does not exist")
        try:
            self.conn = sqlite3.connect(self.path, timeout=30.0, isolation_level=None,
                                        check_same_thread=not any_thread)
            self.conn.execute("PRAGMA journal_mode=WAL")
            self.conn.execute("PRAGMA foreign_keys=ON")
            self._migrate()
        except sqlite3.DatabaseError as exc:
            raise StoreError(f"'{self.path}' is not a usable track map: {exc}") from None

    def _version(self) -> int:
        has_meta = self.conn.execute("SELECT name FROM sqlite_master WHERE type='table' AND name='meta'").fetchone()
        if not has_meta:
            return 0
        row = self.conn.execute("SELECT value FROM meta WHERE key='schema_version'").fetchone()
        return int(row[0]) if row else 0

    def _migrate(self) -> None:
        version = self._version()
        if version > SCHEMA_VERSION:
            raise StoreError(f"track map '{self.path}' has schema version {version}, newer than this tsma_ros "
                             f"({SCHEMA_VERSION}): upgrade tsma_ros to read it")
        while version < SCHEMA_VERSION:
            version += 1
            self.conn.execute("BEGIN IMMEDIATE")
            try:
                if version == 1:
                    self.conn.execute("CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT)")
                for statement in MIGRATIONS[version].split(";"):  # executescript would commit first
                    if statement.strip():
                        self.conn.execute(statement)
                self.conn.execute("INSERT OR REPLACE INTO meta VALUES ('schema_version', ?)", (str(version),))
                self.conn.execute("COMMIT")
            except BaseException:
                self.conn.execute("ROLLBACK")
                raise

    def close(self) -> None:
        self.conn.close()

    # -- writing -----------------------------------------------------------------------------
    def has_pass(self, track_id: str, source_hash: str) -> bool:
        return self.conn.execute("SELECT 1 FROM passes WHERE track_id=? AND source_hash=?",
                                 (track_id, source_hash)).fetchone() is not None

    def add_pass(self, rec: dict, rows: list[tuple[float, float, float, float]], data: bytes | None = None,
                 samples: int = 0) -> int | None:
        """Write one pass, its sleepers and (``data``) its measurements in one transaction; None if
        this source is already in the track (nothing is added)."""
        cols = [c for c in PASS_COLUMNS if c != "id"]
        self.conn.execute("BEGIN IMMEDIATE")
        try:
            if self.has_pass(rec["track_id"], rec["source_hash"]):
                self.conn.execute("ROLLBACK")
                return None
            cur = self.conn.execute(f"INSERT INTO passes ({', '.join(cols)}) VALUES ({', '.join('?' * len(cols))})",
                                    [rec[c] for c in cols])
            pid = int(cur.lastrowid)
            self.conn.executemany("INSERT INTO estimates VALUES (?, ?, ?, ?, ?)", [(pid, *r) for r in rows])
            if data is not None:
                self.conn.execute("INSERT INTO pass_data VALUES (?, ?, ?)", (pid, int(samples), data))
            self.conn.execute("COMMIT")
            return pid
        except BaseException:
            self.conn.execute("ROLLBACK")
            raise

    def open_pass(self, rec: dict) -> int:
        """A pass written as it is inferred (the node's): its row first, its sleepers phase by phase
        (``append``), its alignment when there are enough of them (``set_alignment``). Each write is
        one transaction, so a crash leaves the pass with its finished phases, never half a phase."""
        cols = [c for c in PASS_COLUMNS if c != "id"]
        self.conn.execute("BEGIN IMMEDIATE")
        try:
            cur = self.conn.execute(f"INSERT INTO passes ({', '.join(cols)}) VALUES ({', '.join('?' * len(cols))})",
                                    [rec[c] for c in cols])
            self.conn.execute("COMMIT")
            return int(cur.lastrowid)
        except BaseException:
            self.conn.execute("ROLLBACK")
            raise

    def append(self, pass_id: int, rows: list[tuple[float, float, float, float]]) -> None:
        self.conn.execute("BEGIN IMMEDIATE")
        try:
            self.conn.executemany("INSERT INTO estimates VALUES (?, ?, ?, ?, ?)", [(pass_id, *r) for r in rows])
            self.conn.execute("COMMIT")
        except BaseException:
            self.conn.execute("ROLLBACK")
            raise

    def set_alignment(self, pass_id: int, shift_m: float | None, scale: float | None, fused: bool, reason: str,
                      quality: float | None = None) -> None:
        self.conn.execute("BEGIN IMMEDIATE")
        try:
            self.conn.execute("UPDATE passes SET shift_m=?, scale=?, fused=?, reason=? WHERE id=?",
                              (shift_m, scale, int(fused), reason, pass_id))
            if quality is not None:
                self.conn.execute("UPDATE estimates SET quality=? WHERE pass_id=?", (quality, pass_id))
            self.conn.execute("COMMIT")
        except BaseException:
            self.conn.execute("ROLLBACK")
            raise

    def replace_alerts(self, track_id: str, alerts: list[dict]) -> None:
        self.conn.execute("BEGIN IMMEDIATE")
        try:
            self.conn.execute("DELETE FROM alerts WHERE track_id=?", (track_id,))
            self.conn.executemany(
                "INSERT INTO alerts VALUES (:track_id, :chainage_m, :start_m, :end_m, :kind, :change_fraction, :z, "
                ":first_seen_utc, :last_seen_utc)", [dict(a, track_id=track_id) for a in alerts])
            self.conn.execute("COMMIT")
        except BaseException:
            self.conn.execute("ROLLBACK")
            raise

    # -- reading -----------------------------------------------------------------------------
    def tracks(self) -> list[str]:
        return [r[0] for r in self.conn.execute("SELECT DISTINCT track_id FROM passes ORDER BY track_id")]

    def require_track(self, track_id: str) -> None:
        known = self.tracks()
        if track_id not in known:
            raise StoreError(f"unknown track id '{track_id}' in '{self.path}' (known: "
                             f"{', '.join(known) if known else 'none'})")

    def passes(self, track_id: str) -> list[PassRecord]:
        rows = self.conn.execute(f"SELECT {', '.join(PASS_COLUMNS)} FROM passes WHERE track_id=? "
                                 "ORDER BY start_utc, id", (track_id,)).fetchall()
        return [PassRecord(*r[:12], bool(r[12]), *r[13:]) for r in rows]

    def estimates(self, pass_id: int) -> list[tuple[float, float, float, float]]:
        return self.conn.execute("SELECT chainage_m, stiffness_n_per_m, stddev_n_per_m, quality FROM estimates "
                                 "WHERE pass_id=? ORDER BY chainage_m", (pass_id,)).fetchall()

    def alerts(self, track_id: str) -> list[dict]:
        cur = self.conn.execute("SELECT chainage_m, start_m, end_m, kind, change_fraction, z, first_seen_utc, "
                                "last_seen_utc FROM alerts WHERE track_id=? ORDER BY start_m", (track_id,))
        names = [d[0] for d in cur.description]
        return [dict(zip(names, r, strict=True)) for r in cur.fetchall()]

    # -- the joint solutions (issue 26) ---------------------------------------------------------
    def pass_data(self, pass_id: int) -> bytes | None:
        row = self.conn.execute("SELECT data FROM pass_data WHERE pass_id=?", (pass_id,)).fetchone()
        return None if row is None else bytes(row[0])

    def has_data(self, pass_ids: list[int]) -> set[int]:
        if not pass_ids:
            return set()
        q = ",".join("?" * len(pass_ids))
        return {int(r[0]) for r in self.conn.execute(f"SELECT pass_id FROM pass_data WHERE pass_id IN ({q})",
                                                     pass_ids)}

    def add_solution(self, rec: dict, rows: list[tuple[float, float, float]],
                     geometry: list[tuple[float, float, float]],
                     level: list[tuple[float, float, float]] | None = None,
                     belief: tuple[str, list[int], bytes] | None = None) -> int:
        """A joint solution, its sleepers and its level (every 0.25 m, and at the solve's nodes),
        and the track's belief with it ((time, pass ids, data): it replaces the track's), in one
        transaction (all or nothing)."""
        cols = ["track_id", "since_utc", "until_utc", "first_pass_utc", "last_pass_utc", "created_utc", "passes",
                "left_out", "summary"]
        self.conn.execute("BEGIN IMMEDIATE")
        try:
            cur = self.conn.execute(f"INSERT INTO solutions ({', '.join(cols)}) VALUES ({', '.join('?' * len(cols))})",
                                    [rec[c] for c in cols])
            sid = int(cur.lastrowid)
            self.conn.executemany("INSERT INTO solution_rows VALUES (?, ?, ?, ?)", [(sid, *r) for r in rows])
            self.conn.executemany("INSERT INTO solution_geometry VALUES (?, ?, ?, ?)", [(sid, *g) for g in geometry])
            self.conn.executemany("INSERT INTO solution_level VALUES (?, ?, ?, ?)", [(sid, *g) for g in level or []])
            if belief is not None:
                import json

                self.conn.execute("INSERT OR REPLACE INTO beliefs VALUES (?, ?, ?, ?, ?)",
                                  (rec["track_id"], sid, belief[0], json.dumps(belief[1]), belief[2]))
            self.conn.execute("COMMIT")
            return sid
        except BaseException:
            self.conn.execute("ROLLBACK")
            raise

    def solutions(self, track_id: str) -> list[dict]:
        """The track's joint solutions, oldest window first (by their last pass, then creation)."""
        cur = self.conn.execute("SELECT id, since_utc, until_utc, first_pass_utc, last_pass_utc, created_utc, passes, "
                                "left_out, summary FROM solutions WHERE track_id=? ORDER BY last_pass_utc, id",
                                (track_id,))
        names = [d[0] for d in cur.description]
        return [dict(zip(names, r, strict=True)) for r in cur.fetchall()]

    def belief(self, track_id: str) -> dict | None:
        """The track's belief: solution_id, time_utc, pass_ids, data (trackmap/belief.py), or None."""
        import json

        row = self.conn.execute("SELECT solution_id, time_utc, pass_ids, data FROM beliefs WHERE track_id=?",
                                (track_id,)).fetchone()
        if row is None:
            return None
        return {"solution_id": int(row[0]), "time_utc": row[1], "pass_ids": [int(i) for i in json.loads(row[2])],
                "data": bytes(row[3])}

    def solution_rows(self, solution_id: int) -> np.ndarray:
        rows = self.conn.execute("SELECT chainage_m, stiffness_n_per_m, stddev_n_per_m FROM solution_rows WHERE "
                                 "solution_id=? ORDER BY chainage_m", (solution_id,)).fetchall()
        return np.array(rows, dtype=float).reshape(-1, 3)

    def solution_geometry(self, solution_id: int) -> np.ndarray:
        rows = self.conn.execute("SELECT chainage_m, level_m, stddev_m FROM solution_geometry WHERE solution_id=? "
                                 "ORDER BY chainage_m", (solution_id,)).fetchall()
        return np.array(rows, dtype=float).reshape(-1, 3)

    def solution_level(self, solution_id: int) -> np.ndarray:
        """The solution's unloaded level at its nodes (chainage, level m positive down, sd m);
        empty for a solution stored before schema version 4."""
        rows = self.conn.execute("SELECT chainage_m, level_m, stddev_m FROM solution_level WHERE solution_id=? "
                                 "ORDER BY chainage_m", (solution_id,)).fetchall()
        return np.array(rows, dtype=float).reshape(-1, 3)
