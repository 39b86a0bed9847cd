"""Predictions the server remembers, so that a save is bound to the views it was predicted on.

``/predict`` records, under a fresh random id, the sha256 of every view (the store's own content
address), the answer, its probability and the model version. A save that names the id must carry
the same views in the same order, and takes the answer, probability and version from this record,
never from the client. Records live in SQLite (they survive a restart) and lapse after ``TTL_S``.
"""

from __future__ import annotations

import json
import secrets
import time
from dataclasses import dataclass

from ..spec import seq_key
from .images import View
from .store import DataFolderError, Store, StoreError, sha256_bytes

TTL_S = 7 * 24 * 3600.0  # a week: long enough for any pause, short enough to keep the table small
UNWRITTEN_MAX = 1000     # predictions kept in memory while the data folder cannot be written


class BindingError(StoreError):
    """A save that does not match the prediction (or queue item) it names; the message says why."""


@dataclass
class Recorded:
    """One remembered prediction."""

    id: str
    views: list[str]          # sha256 of each view's bytes, in upload order
    sequence: list[str]
    prob: float
    model_version: int | None


def view_hashes(views: list[View]) -> list[str]:
    """The content address of each view, as the store names its files."""
    return [sha256_bytes(v.data) for v in views]


def record(store: Store, views: list[View], sequence: list[str], prob: float,
           model_version: int | None) -> str:
    """Remember one answer for these views; returns its id (and drops lapsed records)."""
    pid = secrets.token_hex(16)
    now = time.time()
    row = {"id": pid, "created": now, "views": json.dumps(view_hashes(views)),
           "predicted": seq_key(sequence), "prob": float(prob), "model_version": model_version}
    try:
        with store.transaction() as con:
            con.execute("DELETE FROM predictions WHERE created < ?", (now - TTL_S,))
            con.execute("INSERT INTO predictions (id, created, views, predicted, prob, "
                        "model_version) VALUES (:id, :created, :views, :predicted, :prob, "
                        ":model_version)", row)
    except DataFolderError:  # a full or read-only folder: the answer still counts, in memory
        while len(store.unwritten) >= UNWRITTEN_MAX:
            store.unwritten.pop(next(iter(store.unwritten)))
        store.unwritten[pid] = row
    return pid


def lookup(store: Store, pid: str) -> Recorded:
    """The prediction recorded under ``pid``; raises BindingError when there is none."""
    rows = store.query("SELECT * FROM predictions WHERE id = ? AND created >= ?",
                       (str(pid).strip(), time.time() - TTL_S))
    if not rows and str(pid).strip() in store.unwritten:
        rows = [store.unwritten[str(pid).strip()]]
    if not rows:
        raise BindingError(f"there is no prediction {str(pid)[:40]!r} (unknown, or older than "
                           f"{TTL_S / 86400:.0f} days); press Predict again, then save")
    r = rows[0]
    return Recorded(id=r["id"], views=json.loads(r["views"]), sequence=r["predicted"].split(" "),
                    prob=float(r["prob"]), model_version=r["model_version"])


def _differ(saved: list[str], expected: list[str]) -> str:
    if len(saved) != len(expected):
        return f"{len(saved)} view(s) against {len(expected)}"
    changed = [str(k + 1) for k, (a, b) in enumerate(zip(saved, expected)) if a != b]
    return f"view(s) {', '.join(changed)} differ"


def check(store: Store, pid: str, views: list[View]) -> Recorded:
    """The prediction ``pid``, if ``views`` are exactly the views it was made on; else refuse."""
    rec = lookup(store, pid)
    saved = view_hashes(views)
    if saved != rec.views:
        raise BindingError(f"these views are not the ones the answer was predicted on "
                           f"({_differ(saved, rec.views)}): the views changed after Predict; "
                           "press Predict for these views, then save")
    return rec


def check_item(store: Store, item_id: int, views: list[View]) -> None:
    """Refuse a queue save whose views are not the claimed item's own views."""
    rows = store.query("SELECT views FROM session_items WHERE id = ?", (int(item_id),))
    if not rows:
        raise BindingError(f"there is no work-queue item {item_id}; press Next item")
    saved = view_hashes(views)
    expected = json.loads(rows[0]["views"])
    if saved != expected:
        raise BindingError(f"these views are not the views of work-queue item {item_id} "
                           f"({_differ(saved, expected)}); press Next item again, then save")


def matches(store: Store, pid: str | None, views: list[View]) -> bool:
    """Whether ``pid`` names a prediction made on exactly these views (no message)."""
    if not pid:
        return False
    try:
        check(store, pid, views)
    except BindingError:
        return False
    return True
