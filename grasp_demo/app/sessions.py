"""Correction sessions: a dataset folder imported as a work queue, served least-confident first.

Import stores every scene's views (content-addressed) and the active model's answer with its
probability. ``next_item`` hands an annotator the item the model is least sure of that nobody has
done yet and nobody else is holding (a claim lapses after ``CLAIM_S`` seconds).
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from ..data.dataset_io import DatasetError, read_manifest
from ..spec import seq_key
from .engine import Engine
from .images import read_view
from .store import Store, StoreError

CLAIM_S = 600.0


@dataclass
class Item:
    """One queue item as the annotator gets it."""

    id: int
    session_id: int
    scene_id: str
    view_paths: list[Path]
    label: list[str] | None
    predicted: list[str] | None
    confidence: float | None


def import_dataset(store: Store, folder: str | Path, engine: Engine | None, *, user: str,
                   name: str = "", progress: Callable[[int, int], None] | None = None) -> int:
    """Import a §6 dataset folder (labels optional) as a new session; returns its id. The same
    folder under the same name again is refused: its scenes would be handed out twice."""
    folder = Path(folder).expanduser()
    label = name or folder.name
    twin = store.query("SELECT id FROM sessions WHERE name = ? AND source = ?",
                       (label, str(folder)))
    if twin:
        raise StoreError(f"session {twin[0]['id']} already holds {folder} as {label!r}; work "
                         "in that one, or give this import another name")
    try:
        records = read_manifest(folder)
    except DatasetError as exc:
        raise StoreError(f"cannot import {folder}: {exc}") from exc
    prepared = []
    for i, rec in enumerate(records):
        try:
            views = [read_view(folder / v) for v in rec.views]
        except ValueError as exc:
            raise StoreError(f"cannot import scene {rec.id!r}: {exc}") from exc
        pred, conf = None, None
        if engine is not None:
            p = engine.predict([v.gray for v in views], beam=3, n_best=1)
            pred, conf = p.best.tokens, p.best.prob
        prepared.append((rec, views, pred, conf))
        if progress:
            progress(i + 1, len(records))
    with store.transaction() as con:
        cur = con.execute("INSERT INTO sessions (name, source, created, created_by, model_version)"
                          " VALUES (?, ?, ?, ?, ?)", (name or folder.name, str(folder),
                                                      time.time(), user,
                                                      engine.version if engine else None))
        sid = int(cur.lastrowid)
        for rec, views, pred, conf in prepared:
            shas = [store.put_view(con, v.data, ext=v.ext, width=v.width, height=v.height,
                                   mode=v.mode) for v in views]
            con.execute("INSERT INTO session_items (session_id, scene_id, views, label, "
                        "predicted, confidence) VALUES (?, ?, ?, ?, ?, ?)",
                        (sid, rec.id, json.dumps(shas),
                         seq_key(rec.label) if rec.label else None,
                         seq_key(pred) if pred else None, conf))
    return sid


def list_sessions(store: Store) -> list[dict]:
    """Every session with its progress (done of total)."""
    return [dict(r) for r in store.query(
        "SELECT s.id, s.name, s.source, s.created_by, s.model_version, "
        "COUNT(i.id) AS total, COUNT(i.done) AS done FROM sessions s "
        "LEFT JOIN session_items i ON i.session_id = s.id GROUP BY s.id ORDER BY s.id")]


def progress(store: Store, session_id: int) -> tuple[int, int]:
    """(done, total) of a session."""
    r = store.query("SELECT COUNT(done) AS done, COUNT(*) AS total FROM session_items "
                    "WHERE session_id = ?", (int(session_id),))[0]
    if not r["total"]:
        raise StoreError(f"there is no session {session_id} (or it has no items)")
    return int(r["done"]), int(r["total"])


def _item(store: Store, row) -> Item:
    shas = json.loads(row["views"])
    return Item(id=row["id"], session_id=row["session_id"], scene_id=row["scene_id"],
                view_paths=[store.view_path(s) for s in shas],
                label=row["label"].split(" ") if row["label"] else None,
                predicted=row["predicted"].split(" ") if row["predicted"] else None,
                confidence=row["confidence"])


def next_item(store: Store, session_id: int, user: str, skip: tuple[int, ...] | list[int] = ()
              ) -> Item | None:
    """Claim and return the least-confident item not done and not held by someone else.

    Items in ``skip`` (what this annotator skipped) come only once nothing else is left."""
    now = time.time()
    skipped = [int(i) for i in skip]
    marks = ", ".join("?" for _ in skipped) or "NULL"
    with store.transaction() as con:
        row = con.execute(
            "SELECT * FROM session_items WHERE session_id = ? AND done IS NULL AND "
            "(claimed_by IS NULL OR claimed_by = ? OR claimed < ?) "
            f"ORDER BY (id IN ({marks})) ASC, (claimed_by = ?) ASC, "
            "COALESCE(confidence, 0) ASC, id ASC LIMIT 1",
            (int(session_id), user, now - CLAIM_S, *skipped, user)).fetchone()
        if row is None:
            return None
        con.execute("UPDATE session_items SET claimed_by = ?, claimed = ? WHERE id = ?",
                    (user, now, row["id"]))
    return _item(store, row)


def release(store: Store, item_id: int, user: str) -> None:
    """Give up ``user``'s claim on an undone item (Skip, Back): anyone may take it at once."""
    with store.transaction() as con:
        con.execute("UPDATE session_items SET claimed_by = NULL, claimed = NULL "
                    "WHERE id = ? AND claimed_by = ? AND done IS NULL", (int(item_id), user))


def claim(store: Store, item_id: int, user: str) -> tuple[Item, int | None]:
    """Take a given item again (Back): (the item, the record ``user`` saved for it or None).

    Refused when someone else holds it or has done it."""
    now = time.time()
    with store.transaction() as con:
        row = con.execute("SELECT * FROM session_items WHERE id = ?", (int(item_id),)).fetchone()
        if row is None:
            raise StoreError(f"there is no work-queue item {item_id}")
        if row["done"] is not None and row["done_by"] != user:
            raise StoreError(f"scene {row['scene_id']} was done by {row['done_by']}; only they "
                             "can change it (in the corrections table)")
        if (row["done"] is None and row["claimed_by"] not in (None, user)
                and (row["claimed"] or 0) >= now - CLAIM_S):
            raise StoreError(f"{row['claimed_by']} is working on scene {row['scene_id']} now; "
                             "press Next item instead")
        con.execute("UPDATE session_items SET claimed_by = ?, claimed = ? WHERE id = ?",
                    (user, now, row["id"]))
    return _item(store, row), row["correction_id"]


def done_record(store: Store, item_id: int) -> int | None:
    """The record an item was saved as, or None while it is not done."""
    rows = store.query("SELECT correction_id FROM session_items WHERE id = ? AND done IS NOT NULL",
                       (int(item_id),))
    return rows[0]["correction_id"] if rows else None


def still_open(store: Store, item_id: int) -> bool:
    """Whether an item is still being worked on: claimed and not saved (not skipped, not done)."""
    rows = store.query("SELECT 1 FROM session_items WHERE id = ? AND done IS NULL AND "
                       "claimed_by IS NOT NULL", (int(item_id),))
    return bool(rows)
