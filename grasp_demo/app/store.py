"""The annotation store: SQLite (WAL) plus content-addressed view files under the data folder.

One small class over :mod:`sqlite3`: every query parameterised, every write inside
:meth:`Store.transaction` (BEGIN IMMEDIATE ... COMMIT, rolled back and re-raised on error), schema
changes as append-only numbered migrations recorded in ``migrations``, and a fresh connection per
call because Gradio runs handlers in worker threads. View files are named by the sha256 of their
bytes (``views/ab/abcdef....png``), written to a temp file and renamed into place, so the same
image is stored once and a half-written file never carries a real name.

A full or read-only data folder is reported as :class:`DataFolderFull` or
:class:`DataFolderReadOnly` (a :class:`StoreError` whose message names the folder), never as
SQLite's own words. One connection stays open for the store's lifetime, so the WAL and its index
(``-wal``, ``-shm``) are never deleted and re-created: reading keeps working on a full disk.
"""

from __future__ import annotations

import errno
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
    ("event log", """
        CREATE TABLE events (
            id INTEGER PRIMARY KEY AUTOINCREMENT, at REAL NOT NULL, actor TEXT NOT NULL,
            action TEXT NOT NULL, record INTEGER, detail TEXT NOT NULL DEFAULT '{}');
        CREATE INDEX events_record ON events(record);
        CREATE TRIGGER events_no_update BEFORE UPDATE ON events
            BEGIN SELECT RAISE(ABORT, 'the event log is append-only'); END;
        CREATE TRIGGER events_no_delete BEFORE DELETE ON events
            BEGIN SELECT RAISE(ABORT, 'the event log is append-only'); END;
        """),
]


class StoreError(Exception):
    """The store cannot do what was asked; the message says why."""


class DataFolderError(StoreError):
    """The data folder cannot be written (full, read-only, failing); nothing was changed."""


class DataFolderFull(DataFolderError):
    """The data folder's disk (or quota) is full."""


class DataFolderReadOnly(DataFolderError):
    """The data folder (or its database) cannot be written to."""


FULL_ERRNOS = {errno.ENOSPC, errno.EDQUOT}
READ_ONLY_ERRNOS = {errno.EROFS, errno.EACCES, errno.EPERM}


def disk_error(exc: BaseException, data_dir: Path) -> DataFolderError | None:
    """The DataFolderError an OSError or SQLite error stands for, or None when it is another
    failure (a bug, a constraint) that must surface as itself."""
    text = str(exc).lower()
    code = getattr(exc, "errno", None)
    if code in FULL_ERRNOS or "disk is full" in text or "no space" in text:
        return DataFolderFull(f"the data folder {data_dir} is full: nothing was saved. Free "
                              "some space there (or ask the admin to), then try again; "
                              "predictions and reading still work")
    if code in READ_ONLY_ERRNOS or "readonly" in text or "read-only" in text or \
            "unable to open database" in text:
        return DataFolderReadOnly(f"the data folder {data_dir} is read-only: nothing was saved. "
                                  "Make it writable for the app (or ask the admin to), then try "
                                  "again; predictions and reading still work")
    if "disk i/o error" in text or code == errno.EIO:
        return DataFolderError(f"the data folder {data_dir} cannot be written (disk I/O error): "
                               "nothing was saved. Check the disk, then try again")
    return None


def _translated(exc: BaseException, data_dir: Path) -> BaseException:
    if isinstance(exc, (sqlite3.OperationalError, OSError)):
        return disk_error(exc, data_dir) or exc
    return exc


def sha256_bytes(data: bytes) -> str:
    """The hex sha256 of some bytes (a view file's content address)."""
    return hashlib.sha256(data).hexdigest()


def _statements(sql: str) -> Iterator[str]:
    """The statements of a migration, in order (a trigger's body keeps its own ';')."""
    buf = ""
    for part in sql.split(";"):
        buf += part + ";"
        if sqlite3.complete_statement(buf):
            if buf.strip(" \n;"):
                yield buf.strip()
            buf = ""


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
        self.db_path = self.data_dir / DB_NAME
        self.views_dir = self.data_dir / "views"
        # predictions that could not be written (full or read-only folder), by id, so a save
        # of one still gets the clear refusal rather than "no such prediction"
        self.unwritten: dict[str, dict] = {}
        try:
            self.data_dir.mkdir(parents=True, exist_ok=True)
            self._keeper = sqlite3.connect(self.db_path, check_same_thread=False)
            self._keeper.execute("PRAGMA journal_mode=WAL").fetchone()
        except (sqlite3.OperationalError, OSError) as exc:
            raise _translated(exc, self.data_dir) from exc
        self.migrate()
        self._keeper.execute("SELECT COUNT(*) FROM migrations").fetchone()  # holds -wal, -shm

    @staticmethod
    def check_writable(data_dir: str | os.PathLike) -> None:
        """Raise DataFolderReadOnly or DataFolderFull unless a file can be written in
        ``data_dir`` (made if missing). Effective permissions decide, so it holds for root too:
        a read-only mount refuses everyone."""
        folder = Path(data_dir).resolve()
        try:
            folder.mkdir(parents=True, exist_ok=True)
            fd, probe = tempfile.mkstemp(prefix=".write-check.", dir=folder)
            try:
                os.write(fd, b"ok")
                os.fsync(fd)
            finally:
                os.close(fd)
                os.unlink(probe)
        except OSError as exc:
            raise disk_error(exc, folder) or DataFolderError(
                f"the data folder {folder} cannot be used ({exc})") from exc

    # ------------------------------------------------------------------ connections

    def connect(self) -> sqlite3.Connection:
        """A new connection (WAL, foreign keys on, rows as sqlite3.Row, 30 s busy timeout)."""
        try:  # WAL is a property of the file, set once by __init__
            con = sqlite3.connect(self.db_path, timeout=30.0, isolation_level=None)
            con.row_factory = sqlite3.Row
            con.execute("PRAGMA synchronous=NORMAL")  # WAL + NORMAL survives a killed process
            con.execute("PRAGMA foreign_keys=ON")
        except sqlite3.OperationalError as exc:
            raise _translated(exc, self.data_dir) from exc
        return con

    @contextmanager
    def transaction(self) -> Iterator[sqlite3.Connection]:
        """BEGIN IMMEDIATE ... COMMIT on a fresh connection; roll back and re-raise on error (a
        full or read-only data folder as a DataFolderError)."""
        con = self.connect()
        try:
            con.execute("BEGIN IMMEDIATE")
            try:
                yield con
            except BaseException:
                try:
                    con.execute("ROLLBACK")
                except sqlite3.Error:  # closing the connection rolls back all the same
                    pass
                raise
            con.execute("COMMIT")
        except (sqlite3.OperationalError, OSError) as exc:
            new = _translated(exc, self.data_dir)
            if new is exc:
                raise
            raise new from exc
        finally:
            con.close()

    def query(self, sql: str, params: tuple | dict = ()) -> list[sqlite3.Row]:
        """Run a read-only query and return all rows."""
        con = self.connect()
        try:
            return con.execute(sql, params).fetchall()
        except sqlite3.OperationalError as exc:
            new = _translated(exc, self.data_dir)
            if new is exc:
                raise
            raise new from exc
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
                for stmt in _statements(sql):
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

    def view_in_use(self, con: sqlite3.Connection, sha: str) -> bool:
        """Whether a correction or a work-queue item still references this view."""
        return con.execute(
            "SELECT 1 FROM correction_views WHERE sha256 = ? UNION ALL "
            "SELECT 1 FROM session_items WHERE instr(views, ?) > 0 LIMIT 1",
            (sha, sha)).fetchone() is not None

    @contextmanager
    def releasing_views(self) -> Iterator[tuple[sqlite3.Connection, Any]]:
        """A transaction that may drop views: ``release(shas)`` inside it forgets the views no
        record references any more and moves their files aside; they are deleted once the
        transaction commits and put back if it fails (a save of the same image waits for the
        transaction, so it never loses its file)."""
        moved: list[tuple[Path, Path]] = []

        def release(con: sqlite3.Connection, shas) -> None:
            for sha in dict.fromkeys(shas):
                if self.view_in_use(con, sha):
                    continue
                row = con.execute("SELECT path FROM view_files WHERE sha256 = ?",
                                  (sha,)).fetchone()
                con.execute("DELETE FROM view_files WHERE sha256 = ?", (sha,))
                path = self.data_dir / row["path"] if row else None
                if path is not None and path.is_file():
                    aside = path.with_name(f".{path.name}.deleted")
                    os.replace(path, aside)
                    moved.append((aside, path))

        try:
            with self.transaction() as con:
                yield con, lambda shas: release(con, shas)
        except BaseException:
            for aside, path in moved:
                os.replace(aside, path)
            raise
        for aside, _ in moved:
            aside.unlink(missing_ok=True)

    def sweep_views(self) -> list[str]:
        """Drop view files nothing references (a save cut short, a delete killed before its
        files went); returns the sha256 of each. Run at start, inside one transaction."""
        if not self.views_dir.is_dir():
            return []
        with self.releasing_views() as (con, release):
            for stale in [*self.views_dir.glob("??/.*.deleted"), *self.views_dir.glob("??/.*.tmp")]:
                stale.unlink(missing_ok=True)  # writers hold the lock we hold: these are dead
            known = {r["sha256"] for r in con.execute("SELECT sha256 FROM view_files")}
            on_disk = {p.name.split(".")[0]: p for p in self.views_dir.glob("??/*")
                       if p.is_file() and not p.name.startswith(".")}
            gone = [sha for sha in known if not self.view_in_use(con, sha)]
            release(gone)
            for sha, path in on_disk.items():
                if sha not in known:
                    path.unlink(missing_ok=True)
                    gone.append(sha)
        return gone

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
