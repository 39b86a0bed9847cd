"""The annotation store: SQLite (WAL) plus content-addressed view files under the data folder.

One small class over :mod:`sqlite3`: every query parameterised, every write inside
:meth:`Store.transaction` (BEGIN IMMEDIATE ... COMMIT, rolled back and re-raised on error), schema
changes as append-only numbered migrations recorded in ``migrations``, and a fresh connection per
call because Gradio runs handlers in worker threads. View files are named by the sha256 of their
bytes (``views/ab/abcdef....png``), written to a temp file and renamed into place, so the same
image is stored once and a half-written file never carries a real name.
"""

from __future__ import annotations

import hashlib
import json
import os
import sqlite3
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

DB_NAME = "grasp_app.sqlite3"

# Append-only: never edit a migration that has shipped; add a new one at the end.
MIGRATIONS: list[tuple[str, str]] = [
    ("views and corrections", """
        CREATE TABLE view_files (
            sha256 TEXT PRIMARY KEY, path TEXT NOT NULL, width INTEGER NOT NULL,
            height INTEGER NOT NULL, mode TEXT NOT NULL, created REAL NOT NULL);
        CREATE TABLE corrections (
            id INTEGER PRIMARY KEY AUTOINCREMENT, created REAL NOT NULL,
            annotator TEXT NOT NULL, model_version INTEGER, predicted TEXT NOT NULL,
            corrected TEXT NOT NULL, strategy TEXT, accepted_prediction INTEGER NOT NULL,
            note TEXT NOT NULL DEFAULT '', review TEXT NOT NULL DEFAULT 'pending',
            reviewer TEXT, reviewed REAL, session_item INTEGER);
        CREATE TABLE correction_views (
            correction_id INTEGER NOT NULL REFERENCES corrections(id) ON DELETE CASCADE,
            position INTEGER NOT NULL, sha256 TEXT NOT NULL REFERENCES view_files(sha256),
            PRIMARY KEY (correction_id, position));
        CREATE INDEX corrections_annotator ON corrections(annotator);
        """),
    ("annotation sessions", """
        CREATE TABLE sessions (
            id INTEGER PRIMARY KEY AUTOINCREMENT, name TEXT NOT NULL, source TEXT NOT NULL,
            created REAL NOT NULL, created_by TEXT NOT NULL, model_version INTEGER);
        CREATE TABLE session_items (
            id INTEGER PRIMARY KEY AUTOINCREMENT,
            session_id INTEGER NOT NULL REFERENCES sessions(id) ON DELETE CASCADE,
            scene_id TEXT NOT NULL, views TEXT NOT NULL, label TEXT, predicted TEXT,
            confidence REAL, done_by TEXT, done REAL, correction_id INTEGER,
            claimed_by TEXT, claimed REAL);
        CREATE INDEX session_items_queue ON session_items(session_id, done, confidence);
        """),
    ("model versions and settings", """
        CREATE TABLE versions (
            id INTEGER PRIMARY KEY, path TEXT NOT NULL, parent INTEGER, created REAL NOT NULL,
            source TEXT NOT NULL, data TEXT NOT NULL DEFAULT '{}',
            metrics TEXT NOT NULL DEFAULT '{}', note TEXT NOT NULL DEFAULT '');
        CREATE TABLE settings (key TEXT PRIMARY KEY, value TEXT NOT NULL);
        """),
    ("retraining jobs", """
        CREATE TABLE jobs (
            id INTEGER PRIMARY KEY AUTOINCREMENT, created REAL NOT NULL, started_by TEXT NOT NULL,
            state TEXT NOT NULL, params TEXT NOT NULL, progress TEXT NOT NULL DEFAULT '{}',
            message TEXT NOT NULL DEFAULT '', result TEXT NOT NULL DEFAULT '{}',
            owner TEXT NOT NULL, heartbeat REAL, finished REAL);
        """),
    ("predictions bound to their views", """
        CREATE TABLE predictions (
            id TEXT PRIMARY KEY, created REAL NOT NULL, views TEXT NOT NULL,
            predicted TEXT NOT NULL, prob REAL NOT NULL, model_version INTEGER);
        CREATE INDEX predictions_created ON predictions(created);
        ALTER TABLE corrections ADD COLUMN predicted_prob REAL;
        ALTER TABLE corrections ADD COLUMN prediction_id TEXT;
        CREATE UNIQUE INDEX corrections_prediction ON corrections(prediction_id);
        """),
]


class StoreError(Exception):
    """The store cannot do what was asked; the message says why."""


def sha256_bytes(data: bytes) -> str:
    """The hex sha256 of some bytes (a view file's content address)."""
    return hashlib.sha256(data).hexdigest()


def _atomic_write(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` via a temp file in the same folder, fsync and rename."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


class Store:
    """SQLite database and view files under one data folder."""

    def __init__(self, data_dir: str | os.PathLike) -> None:
        self.data_dir = Path(data_dir).resolve()
        self.data_dir.mkdir(parents=True, exist_ok=True)
        self.db_path = self.data_dir / DB_NAME
        self.views_dir = self.data_dir / "views"
        self.migrate()

    # ------------------------------------------------------------------ connections

    def connect(self) -> sqlite3.Connection:
        """A new connection (WAL, foreign keys on, rows as sqlite3.Row, 30 s busy timeout)."""
        con = sqlite3.connect(self.db_path, timeout=30.0, isolation_level=None)
        con.row_factory = sqlite3.Row
        con.execute("PRAGMA journal_mode=WAL")
        con.execute("PRAGMA synchronous=NORMAL")  # WAL + NORMAL survives a killed process
        con.execute("PRAGMA foreign_keys=ON")
        return con

    @contextmanager
    def transaction(self) -> Iterator[sqlite3.Connection]:
        """BEGIN IMMEDIATE ... COMMIT on a fresh connection; roll back and re-raise on error."""
        con = self.connect()
        try:
            con.execute("BEGIN IMMEDIATE")
            try:
                yield con
            except BaseException:
                con.execute("ROLLBACK")
                raise
            con.execute("COMMIT")
        finally:
            con.close()

    def query(self, sql: str, params: tuple | dict = ()) -> list[sqlite3.Row]:
        """Run a read-only query and return all rows."""
        con = self.connect()
        try:
            return con.execute(sql, params).fetchall()
        finally:
            con.close()

    def migrate(self) -> list[int]:
        """Apply every migration not yet recorded; returns the numbers applied now."""
        applied: list[int] = []
        with self.transaction() as con:
            con.execute("CREATE TABLE IF NOT EXISTS migrations (number INTEGER PRIMARY KEY, "
                        "name TEXT NOT NULL, applied REAL NOT NULL)")
            done = {r["number"] for r in con.execute("SELECT number FROM migrations")}
            for number, (name, sql) in enumerate(MIGRATIONS, 1):
                if number in done:
                    continue
                for stmt in (s.strip() for s in sql.split(";")):
                    if stmt:
                        con.execute(stmt)
                con.execute("INSERT INTO migrations (number, name, applied) VALUES (?, ?, ?)",
                            (number, name, time.time()))
                applied.append(number)
        return applied

    def schema_version(self) -> int:
        rows = self.query("SELECT MAX(number) AS n FROM migrations")
        return int(rows[0]["n"] or 0)

    # ------------------------------------------------------------------ view files

    def put_view(self, con: sqlite3.Connection, data: bytes, *, ext: str, width: int,
                 height: int, mode: str) -> str:
        """Store an image's bytes once (content-addressed) and record it; returns its sha256."""
        sha = sha256_bytes(data)
        row = con.execute("SELECT path FROM view_files WHERE sha256 = ?", (sha,)).fetchone()
        if row is not None and (self.data_dir / row["path"]).is_file():
            return sha
        rel = Path("views") / sha[:2] / f"{sha}{ext}"
        _atomic_write(self.data_dir / rel, data)
        con.execute("INSERT OR REPLACE INTO view_files (sha256, path, width, height, mode, "
                    "created) VALUES (?, ?, ?, ?, ?, ?)",
                    (sha, rel.as_posix(), width, height, mode, time.time()))
        return sha

    def view_path(self, sha: str, con: sqlite3.Connection | None = None) -> Path:
        """The file of a stored view."""
        rows = (con.execute("SELECT path FROM view_files WHERE sha256 = ?", (sha,)).fetchall()
                if con is not None else
                self.query("SELECT path FROM view_files WHERE sha256 = ?", (sha,)))
        if not rows:
            raise StoreError(f"view {sha[:12]} is not in the store")
        return self.data_dir / rows[0]["path"]

    # ------------------------------------------------------------------ settings

    def get_setting(self, key: str, default: Any = None) -> Any:
        rows = self.query("SELECT value FROM settings WHERE key = ?", (key,))
        return json.loads(rows[0]["value"]) if rows else default

    def set_setting(self, con: sqlite3.Connection, key: str, value: Any) -> None:
        con.execute("INSERT INTO settings (key, value) VALUES (?, ?) "
                    "ON CONFLICT(key) DO UPDATE SET value = excluded.value",
                    (key, json.dumps(value)))

    def integrity_check(self) -> str:
        """SQLite's own verdict on the database file ("ok" when consistent)."""
        return str(self.query("PRAGMA integrity_check")[0][0])
