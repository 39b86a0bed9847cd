"""The event log: who did what, and when, to the stored data (append-only).

Saves, deletes (and undos), reviews, exports, retraining jobs (started, finished), promotions and
rollbacks each add one row of ``events`` inside the transaction that does the change, so the log
and the data never disagree. SQLite triggers refuse every UPDATE and DELETE of the table. A
record's history is its own events plus the exports and retraining jobs that used it.
"""

from __future__ import annotations

import json
import sqlite3
import time

from .store import Store

ACTIONS = ("save", "delete", "review", "export", "retrain started", "retrain finished",
           "promote", "rollback")
COLUMNS = ["when", "who", "action", "detail"]


def log(con: sqlite3.Connection, actor: str, action: str, record: int | None = None,
        **detail) -> None:
    """Append one event, in the caller's transaction. ``records`` in ``detail`` lists the
    corrections an export or a retraining used (they show it in their history)."""
    if action not in ACTIONS:
        raise ValueError(f"unknown event {action!r}")
    con.execute("INSERT INTO events (at, actor, action, record, detail) VALUES (?, ?, ?, ?, ?)",
                (time.time(), str(actor), action, None if record is None else int(record),
                 json.dumps(detail, default=str, sort_keys=True)))


def add(store: Store, actor: str, action: str, record: int | None = None, **detail) -> None:
    """Append one event in a transaction of its own (for steps that have none)."""
    with store.transaction() as con:
        log(con, actor, action, record, **detail)


def _row(r) -> dict:
    return {"id": r["id"], "at": r["at"], "actor": r["actor"], "action": r["action"],
            "record": r["record"], "detail": json.loads(r["detail"])}


def history(store: Store, record: int) -> list[dict]:
    """Everything that happened to correction ``record``, oldest first (it may be deleted)."""
    rows = store.query(
        "SELECT * FROM events WHERE record = ? OR EXISTS (SELECT 1 FROM "
        "json_each(events.detail, '$.records') WHERE value = ?) ORDER BY id",
        (int(record), int(record)))
    return [_row(r) for r in rows]


def recent(store: Store, limit: int = 200) -> list[dict]:
    """The latest events, newest first."""
    return [_row(r) for r in store.query("SELECT * FROM events ORDER BY id DESC LIMIT ?",
                                         (int(limit),))]


def _summary(e: dict) -> str:
    d = dict(e["detail"])
    used = d.pop("records", None)
    if used is not None:
        d["records"] = f"{len(used)} record(s)"
    return ", ".join(f"{k}={v}" for k, v in sorted(d.items()) if v not in (None, ""))


def table(events: list[dict]) -> list[list]:
    """Rows of COLUMNS for the page."""
    return [[time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(e["at"])), e["actor"],
             e["action"] if e["record"] is None else f"{e['action']} (record {e['record']})",
             _summary(e)] for e in events]
