"""The inspectors' defects in an embedded SQLite database: one file per run (RunLayout.defects_db).

Every change is one transaction, committed (and, with synchronous=FULL, fsynced into the write-ahead log)
before the call returns, so a killed server loses nothing that was acknowledged. Several threads (viser
callbacks) share one store; several processes (two servers on one run, an export) may open the same file:
SQLite's file locks serialise the writers, `busy_timeout` makes them wait instead of failing.

Concurrent editing is optimistic: every record carries a `version`, bumped by each change; `update` and
`delete` with the version the caller last read raise ConflictError when someone else changed it meanwhile.
`revision()` is a counter bumped in the same transaction as every change, so other tabs can poll one
integer and reload the list when it moves. Every change is also appended to a `history` table (the record as
it was written, or as it was when deleted): nothing an inspector entered is ever lost, not even by a delete.

Stored per defect: site-frame position (m) and outward unit normal, confidence, category, severity, note,
inspector, source frame id and pixel (OpenCV convention), created/updated UTC timestamps, version. Which
frames see a defect is not stored: it is computed from the frames and the surface (review/visibility.py).

Schema versions live in `PRAGMA user_version` (migrations: `_MIGRATIONS`), the file is tagged with
`PRAGMA application_id` so that another program's SQLite file is refused rather than written into.
"""

from __future__ import annotations

import builtins
import json
import math
import sqlite3
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from aerial_common.errors import InputFileError, UserError
from review.records import DefectRecord

APPLICATION_ID = 0x41494446  # "AIDF": aerial-inspector defects file
SCHEMA_VERSION = 1
BUSY_TIMEOUT_MS = 15_000
MAX_NOTE_CHARS = 10_000
MAX_NAME_CHARS = 200

# Fields a caller may change with `update` (the rest belong to the store).
EDITABLE: tuple[str, ...] = (
    "category",
    "severity",
    "note",
    "inspector",
    "position_m",
    "normal",
    "confidence",
    "source_frame_id",
    "source_pixel",
)

# user_version N -> the statements that bring a database from N to N + 1.
_MIGRATIONS: dict[int, tuple[str, ...]] = {
    0: (
        """CREATE TABLE defects (
            id INTEGER PRIMARY KEY AUTOINCREMENT,
            category TEXT NOT NULL,
            severity INTEGER NOT NULL CHECK (severity BETWEEN 1 AND 5),
            x_m REAL NOT NULL, y_m REAL NOT NULL, z_m REAL NOT NULL,
            nx REAL NOT NULL, ny REAL NOT NULL, nz REAL NOT NULL,
            confidence TEXT NOT NULL,
            note TEXT NOT NULL DEFAULT '',
            inspector TEXT NOT NULL DEFAULT '',
            source_frame_id TEXT,
            source_u_px REAL,
            source_v_px REAL,
            created_utc TEXT NOT NULL,
            updated_utc TEXT NOT NULL,
            version INTEGER NOT NULL CHECK (version >= 1)
        )""",
        "CREATE TABLE meta (key TEXT PRIMARY KEY, value INTEGER NOT NULL)",
        "INSERT INTO meta (key, value) VALUES ('revision', 0)",
        """CREATE TABLE history (
            revision INTEGER PRIMARY KEY,
            defect_id INTEGER NOT NULL,
            action TEXT NOT NULL CHECK (action IN ('add', 'update', 'delete')),
            at_utc TEXT NOT NULL,
            record_json TEXT NOT NULL
        )""",
        "CREATE INDEX history_defect ON history (defect_id)",
    ),
}

_COLUMNS = (
    "id, category, severity, x_m, y_m, z_m, nx, ny, nz, confidence, note, inspector, "
    "source_frame_id, source_u_px, source_v_px, created_utc, updated_utc, version"
)


class ConflictError(UserError):
    """The defect changed (another tab or inspector) since the caller read it."""


class NotFoundError(UserError):
    """No defect with that id (never created, or deleted by someone else)."""


class InvalidDefectError(UserError, ValueError):
    """A defect field the store refuses (unknown category, non-finite coordinate, over-long note, ...)."""


def utc_now() -> str:
    """UTC time, ISO 8601 with milliseconds and a trailing Z."""
    return datetime.now(UTC).isoformat(timespec="milliseconds").replace("+00:00", "Z")


def _check_text(name: str, value: object, limit: int, multiline: bool) -> str:
    if not isinstance(value, str):
        raise InvalidDefectError(f"{name} must be text, got {type(value).__name__}")
    allowed = "\n\t\r" if multiline else ""
    if any(ord(c) < 32 and c not in allowed for c in value) or "\x7f" in value:
        raise InvalidDefectError(f"{name} contains control characters")
    if len(value) > limit:
        raise InvalidDefectError(f"{name} is {len(value)} characters long (at most {limit})")
    return value


def _validated(rec: DefectRecord) -> DefectRecord:
    """The record as it will be stored (normal normalised), or InvalidDefectError saying what is wrong."""
    if not all(math.isfinite(v) for v in rec.position_m):
        raise InvalidDefectError(f"position_m {rec.position_m} is not finite")
    if not all(math.isfinite(v) for v in rec.normal):
        raise InvalidDefectError(f"normal {rec.normal} is not finite")
    norm = math.sqrt(sum(v * v for v in rec.normal))
    if norm < 1e-9:
        raise InvalidDefectError("normal must be a non-zero vector")
    normal = tuple(v / norm for v in rec.normal)
    if isinstance(rec.severity, bool) or int(rec.severity) != rec.severity:
        raise InvalidDefectError(f"severity {rec.severity!r} must be an integer 1-5")
    _check_text("note", rec.note, MAX_NOTE_CHARS, multiline=True)
    _check_text("inspector", rec.inspector, MAX_NAME_CHARS, multiline=False)
    if rec.source_frame_id is not None:
        _check_text("source_frame_id", rec.source_frame_id, MAX_NAME_CHARS, multiline=False)
    if rec.source_pixel is not None:
        if len(rec.source_pixel) != 2 or not all(math.isfinite(v) for v in rec.source_pixel):
            raise InvalidDefectError(f"source_pixel {rec.source_pixel} must be two finite numbers")
        if rec.source_frame_id is None:
            raise InvalidDefectError("source_pixel given without source_frame_id")
    # numpy scalars from a GUI would not bind as SQLite parameters: plain Python values only.
    return rec.replace(normal=normal, severity=int(rec.severity))


def _row_to_record(row: tuple[Any, ...]) -> DefectRecord:
    (i, cat, sev, x, y, z, nx, ny, nz, conf, note, insp, src, su, sv, created, updated, version) = row
    return DefectRecord(
        category=cat,
        severity=int(sev),
        position_m=(x, y, z),
        normal=(nx, ny, nz),
        confidence=conf,
        note=note,
        inspector=insp,
        source_frame_id=src,
        source_pixel=None if su is None else (su, sv),
        id=int(i),
        created_utc=created,
        updated_utc=updated,
        version=int(version),
    )


def _record_values(rec: DefectRecord) -> tuple[Any, ...]:
    pix = rec.source_pixel
    return (
        rec.category,
        rec.severity,
        *rec.position_m,
        *rec.normal,
        rec.confidence,
        rec.note,
        rec.inspector,
        rec.source_frame_id,
        None if pix is None else pix[0],
        None if pix is None else pix[1],
        rec.created_utc,
        rec.updated_utc,
        rec.version,
    )


class DefectStore:
    """The defects of one run. Thread-safe (one connection behind a lock); several processes may open the
    same file. Do not carry a store across `fork`: open a new one in the child."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self._lock = threading.RLock()
        if self.path.is_dir():
            raise InputFileError(f"{self.path}: is a directory, not a defects database")
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            # Autocommit mode: every transaction below is an explicit BEGIN IMMEDIATE ... COMMIT.
            self._db: sqlite3.Connection | None = sqlite3.connect(
                self.path, isolation_level=None, check_same_thread=False, timeout=BUSY_TIMEOUT_MS / 1000
            )
        except (OSError, sqlite3.Error) as exc:
            raise InputFileError(f"{self.path}: cannot open the defects database ({exc})") from None
        try:
            self._setup()
        except sqlite3.DatabaseError as exc:
            self.close()
            raise InputFileError(f"{self.path}: not a readable defects database ({exc})") from None
        except BaseException:
            self.close()
            raise

    # --------------------------------------------------------------------------- connection and schema
    def _setup(self) -> None:
        db = self._conn()
        db.execute(f"PRAGMA busy_timeout = {BUSY_TIMEOUT_MS}")
        # Read-only checks first: a non-SQLite file raises DatabaseError here, and another program's database
        # is refused before anything (not even its journal mode) is changed.
        self._check_header(db)
        db.execute("PRAGMA journal_mode = WAL")
        db.execute("PRAGMA synchronous = FULL")
        if self._versions(db) == (SCHEMA_VERSION, APPLICATION_ID):
            return  # up to date: opening takes no write lock
        with self._write() as db:  # create or migrate; re-checked under the lock (another process may race)
            self._check_header(db)
            version, app_id = self._versions(db)
            if app_id == 0:
                db.execute(f"PRAGMA application_id = {APPLICATION_ID}")
            while version < SCHEMA_VERSION:
                for statement in _MIGRATIONS[version]:
                    db.execute(statement)
                version += 1
                db.execute(f"PRAGMA user_version = {version}")

    @staticmethod
    def _versions(db: sqlite3.Connection) -> tuple[int, int]:
        return (
            int(db.execute("PRAGMA user_version").fetchone()[0]),
            int(db.execute("PRAGMA application_id").fetchone()[0]),
        )

    def _check_header(self, db: sqlite3.Connection) -> None:
        version, app_id = self._versions(db)
        if app_id not in (0, APPLICATION_ID):
            raise InputFileError(
                f"{self.path}: an SQLite file of another program (application_id {app_id:#x})"
            )
        if app_id == 0:
            tables = db.execute("SELECT count(*) FROM sqlite_master WHERE type = 'table'").fetchone()[0]
            if tables:
                raise InputFileError(f"{self.path}: an SQLite file of another program (unknown tables)")
        if version > SCHEMA_VERSION:
            raise InputFileError(
                f"{self.path}: defects database schema {version} is newer than this program's "
                f"({SCHEMA_VERSION}); update aerial-inspector"
            )

    def _conn(self) -> sqlite3.Connection:
        if self._db is None:
            raise UserError(f"{self.path}: the defects store is closed")
        return self._db

    @contextmanager
    def _write(self) -> Iterator[sqlite3.Connection]:
        """One write transaction: the write lock is taken up front (BEGIN IMMEDIATE, waiting up to the busy
        timeout for other processes), so no transaction has to be retried half-way."""
        with self._lock:
            db = self._conn()
            try:
                db.execute("BEGIN IMMEDIATE")
            except sqlite3.OperationalError as exc:
                raise UserError(f"{self.path}: database busy or read-only ({exc})") from None
            try:
                yield db
                db.execute("COMMIT")
            except BaseException:
                if db.in_transaction:
                    db.execute("ROLLBACK")
                raise

    def _bump(self, db: sqlite3.Connection, defect_id: int, action: str, rec: DefectRecord) -> int:
        db.execute("UPDATE meta SET value = value + 1 WHERE key = 'revision'")
        rev = db.execute("SELECT value FROM meta WHERE key = 'revision'").fetchone()[0]
        db.execute(
            "INSERT INTO history (revision, defect_id, action, at_utc, record_json) VALUES (?, ?, ?, ?, ?)",
            (rev, defect_id, action, utc_now(), json.dumps(rec.to_dict())),
        )
        return int(rev)

    @staticmethod
    def _select(db: sqlite3.Connection, defect_id: int) -> DefectRecord | None:
        row = db.execute(f"SELECT {_COLUMNS} FROM defects WHERE id = ?", (int(defect_id),)).fetchone()
        return None if row is None else _row_to_record(row)

    # --------------------------------------------------------------------------- public API
    def add(self, rec: DefectRecord) -> DefectRecord:
        """Store a new defect; returns it with its id, created/updated time and version 1."""
        now = utc_now()
        new = _validated(rec).replace(id=0, created_utc=now, updated_utc=now, version=1, observations=())
        with self._write() as db:
            cur = db.execute(
                "INSERT INTO defects (category, severity, x_m, y_m, z_m, nx, ny, nz, confidence, note, "
                "inspector, source_frame_id, source_u_px, source_v_px, created_utc, updated_utc, version) "
                "VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                _record_values(new),
            )
            new = new.replace(id=int(cur.lastrowid))
            self._bump(db, new.id, "add", new)
        return new

    def update(self, defect_id: int, expected_version: int, **changes: Any) -> DefectRecord:
        """Change fields (names in EDITABLE) of the defect last read at `expected_version`.

        ConflictError when it has been changed or deleted since; NotFoundError when it never existed.
        """
        unknown = sorted(set(changes) - set(EDITABLE))
        if unknown:
            raise InvalidDefectError(f"cannot change {', '.join(unknown)} (editable: {', '.join(EDITABLE)})")
        with self._write() as db:
            old = self._check_version(db, defect_id, expected_version, "change")
            try:
                new = old.replace(**changes)
            except (ValueError, TypeError) as exc:
                raise InvalidDefectError(f"defect {defect_id}: {exc}") from None
            new = _validated(new).replace(updated_utc=utc_now(), version=old.version + 1)
            db.execute(
                "UPDATE defects SET category = ?, severity = ?, x_m = ?, y_m = ?, z_m = ?, nx = ?, ny = ?, "
                "nz = ?, confidence = ?, note = ?, inspector = ?, source_frame_id = ?, source_u_px = ?, "
                "source_v_px = ?, created_utc = ?, updated_utc = ?, version = ? WHERE id = ?",
                (*_record_values(new), new.id),
            )
            self._bump(db, new.id, "update", new)
        return new

    def delete(self, defect_id: int, expected_version: int | None = None) -> None:
        """Delete a defect (its last state stays in the history). With `expected_version`, ConflictError
        when it changed since the caller read it."""
        with self._write() as db:
            old = self._check_version(db, defect_id, expected_version, "delete")
            db.execute("DELETE FROM defects WHERE id = ?", (old.id,))
            self._bump(db, old.id, "delete", old)

    def _check_version(
        self, db: sqlite3.Connection, defect_id: int, expected_version: int | None, verb: str
    ) -> DefectRecord:
        old = self._select(db, defect_id)
        if old is None:
            deleted = db.execute(
                "SELECT 1 FROM history WHERE defect_id = ? AND action = 'delete'", (int(defect_id),)
            ).fetchone()
            if deleted:
                raise ConflictError(
                    f"defect {defect_id} was deleted by another tab or inspector; nothing to {verb}"
                )
            raise NotFoundError(f"no defect {defect_id} in {self.path}")
        if expected_version is not None and old.version != int(expected_version):
            raise ConflictError(
                f"defect {defect_id} was changed by another tab or inspector (version {old.version}, "
                f"you edited version {expected_version}, last updated {old.updated_utc}); reload it and "
                f"{verb} again"
            )
        return old

    def get(self, defect_id: int) -> DefectRecord | None:
        with self._lock:
            return self._select(self._conn(), defect_id)

    # builtins.list: inside the class, `list` names the method below.
    def list(self) -> builtins.list[DefectRecord]:
        """Every defect, by id."""
        with self._lock:
            rows = self._conn().execute(f"SELECT {_COLUMNS} FROM defects ORDER BY id").fetchall()
        return [_row_to_record(r) for r in rows]

    def revision(self) -> int:
        """A counter that increases with every change by anyone (poll it to notice other tabs' edits)."""
        with self._lock:
            return int(self._conn().execute("SELECT value FROM meta WHERE key = 'revision'").fetchone()[0])

    def history(self, defect_id: int | None = None) -> builtins.list[dict[str, Any]]:
        """Every stored change (oldest first): revision, defect_id, action, at_utc, record (as a dict)."""
        sql = "SELECT revision, defect_id, action, at_utc, record_json FROM history"
        args: tuple[Any, ...] = ()
        if defect_id is not None:
            sql += " WHERE defect_id = ?"
            args = (int(defect_id),)
        with self._lock:
            rows = self._conn().execute(sql + " ORDER BY revision", args).fetchall()
        return [
            {"revision": r, "defect_id": d, "action": a, "at_utc": t, "record": json.loads(j)}
            for r, d, a, t, j in rows
        ]

    def close(self) -> None:
        with self._lock:
            if self._db is not None:
                self._db.close()
                self._db = None

    def __enter__(self) -> DefectStore:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
