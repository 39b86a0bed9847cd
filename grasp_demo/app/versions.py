"""Model versions: a registry in the store, and the active model swapped in without a restart.

The shipped weights are version 1, registered by path and never written to; retrained models are
saved under ``<data dir>/models/`` as new versions. Nothing changes for users until an admin
promotes a version; rollback promotes an earlier one. The swap loads the new model first and only
then replaces the reference, so a version that fails to load leaves the active one in place.
"""

from __future__ import annotations

import json
import threading
import time
from dataclasses import dataclass
from pathlib import Path

from ..checkpoint import CheckpointError
from . import events
from .engine import Engine
from .store import Store, StoreError

ACTIVE_KEY = "active_version"
# how often a request looks whether another process sharing the data folder promoted a model:
# at most this stale, and not a database read for every prediction
REFRESH_S = 1.0


@dataclass
class Version:
    """One registered model."""

    id: int
    path: str
    parent: int | None
    created: float
    source: str
    data: dict
    metrics: dict
    note: str


def _version(row) -> Version:
    return Version(id=row["id"], path=row["path"], parent=row["parent"], created=row["created"],
                   source=row["source"], data=json.loads(row["data"]),
                   metrics=json.loads(row["metrics"]), note=row["note"])


class Registry:
    """Versions in the store plus the loaded active engine (one per process)."""

    def __init__(self, store: Store, shipped: str | Path, clock=time.monotonic) -> None:
        self.store = store
        self._clock, self._looked = clock, -float("inf")
        self.shipped = Path(shipped).resolve()
        self.models_dir = store.data_dir / "models"
        self._lock = threading.Lock()
        self._engine: Engine | None = None
        self.load_error: str | None = None
        self._register_shipped()
        self._load_active()

    def _register_shipped(self) -> None:
        with self.store.transaction() as con:
            row = con.execute("SELECT id FROM versions WHERE id = 1").fetchone()
            if row is None:
                con.execute("INSERT INTO versions (id, path, parent, created, source, note) "
                            "VALUES (1, ?, NULL, ?, 'shipped', 'the shipped weights')",
                            (str(self.shipped), time.time()))
            if con.execute("SELECT value FROM settings WHERE key = ?",
                           (ACTIVE_KEY,)).fetchone() is None:
                self.store.set_setting(con, ACTIVE_KEY, 1)

    def _load_active(self) -> None:
        vid = self.active_id()
        try:
            self._engine = Engine(self.get(vid).path, vid)
            self.load_error = None
        except (CheckpointError, StoreError, OSError) as exc:
            self._engine, self.load_error = None, f"model version {vid} cannot be loaded: {exc}"

    # ------------------------------------------------------------------ reading

    def active_id(self) -> int:
        return int(self.store.get_setting(ACTIVE_KEY, 1))

    @property
    def engine(self) -> Engine | None:
        """The engine now answering; callers keep their reference for the whole request."""
        return self._engine

    def get(self, vid: int) -> Version:
        rows = self.store.query("SELECT * FROM versions WHERE id = ?", (int(vid),))
        if not rows:
            raise StoreError(f"there is no model version {vid}; see the versions table for ids")
        return _version(rows[0])

    def all(self) -> list[Version]:
        return [_version(r) for r in self.store.query("SELECT * FROM versions ORDER BY id")]

    # ------------------------------------------------------------------ writing

    def clean_leftovers(self) -> list[Path]:
        """Remove what a killed job left in ``models/``: partial ``.tmp`` files and complete
        weights no version points to. Call only when no job is live; returns what went."""
        if not self.models_dir.is_dir():
            return []
        known = {Path(v.path).resolve() for v in self.all()}
        gone = []
        for f in self.models_dir.iterdir():
            if f.is_file() and (f.suffix == ".tmp" or f.name.endswith(".pt.tmp") or
                                (f.suffix == ".pt" and f.resolve() not in known)):
                f.unlink(missing_ok=True)
                gone.append(f)
        return gone

    def new_path(self) -> tuple[int, Path]:
        """The id the next version will get and where its weights go (never the shipped file)."""
        rows = self.store.query("SELECT COALESCE(MAX(id), 0) + 1 AS n FROM versions")
        vid = int(rows[0]["n"])
        return vid, self.models_dir / f"v{vid:03d}_{int(time.time())}.pt"

    def register(self, path: Path, *, parent: int, data: dict, metrics: dict,
                 note: str = "") -> int:
        """Record a new retrained model; it is not active until promoted."""
        if Path(path).resolve() == self.shipped:
            raise StoreError("refusing to register the shipped weights file as a new version")
        with self.store.transaction() as con:
            vid = int(con.execute("SELECT COALESCE(MAX(id), 0) + 1 FROM versions").fetchone()[0])
            con.execute("INSERT INTO versions (id, path, parent, created, source, data, metrics, "
                        "note) VALUES (?, ?, ?, ?, 'retrain', ?, ?, ?)",
                        (vid, str(path), parent, time.time(), json.dumps(data),
                         json.dumps(metrics), note))
        return vid

    def activate(self, vid: int, actor: str = "", action: str = "promote") -> Version:
        """Load version ``vid`` and make it the one answering (promotion and rollback), and log
        it as ``action`` by ``actor``."""
        v = self.get(vid)
        before = self.active_id()
        with self._lock:
            try:
                engine = Engine(v.path, v.id)  # load first: a bad file changes nothing
            except (CheckpointError, OSError) as exc:
                raise StoreError(f"version {vid} cannot be loaded ({exc}); the active model "
                                 f"is still version {self.active_id()}") from exc
            with self.store.transaction() as con:
                self.store.set_setting(con, ACTIVE_KEY, v.id)
                events.log(con, actor or "?", action, version=v.id, before=before)
            self._engine, self.load_error = engine, None
        return v

    def refresh(self) -> None:
        """Pick up a promotion made by another process sharing the data folder (looked for
        once per REFRESH_S; this process's own promotions take effect at once)."""
        now = self._clock()
        if self._engine is not None and now - self._looked < REFRESH_S:
            return
        self._looked = now
        if self._engine is None or self._engine.version != self.active_id():
            with self._lock:
                self._load_active()
