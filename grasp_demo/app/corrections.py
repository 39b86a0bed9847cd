"""Saved corrections: save, list and filter, undo, delete, review, and export.

Every write is one store transaction; a save writes its view files first (content-addressed,
atomic) and then the rows, so a save that was acknowledged is wholly in the database and one that
was cut short leaves at most an unreferenced view file (swept at the next start). A delete removes
the view files no other record uses. Each change adds its event to the log (``events``) in the
same transaction.
"""

from __future__ import annotations

import csv
import shutil
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..data.dataset_io import Record, write_dataset
from ..spec import seq_key, sequence_problem, strategy_name
from . import events
from .files import EXPORT_NAME, PermissionDenied, export_paths, place  # noqa: F401
from .images import View, common_size, gray_of_file
from .store import Store, StoreError

REVIEWS = ("pending", "accepted", "rejected")
_EXPORTING = threading.Lock()  # one export is placed at a time (names are checked, then taken)
COLUMNS = ["id", "created", "annotator", "model_version", "predicted", "corrected", "strategy",
           "accepted_prediction", "review", "reviewer", "note", "views", "predicted_prob"]


@dataclass
class Filters:
    """What the corrections table and the export show; empty fields match everything."""

    annotator: str = ""
    model_version: int | None = None
    strategy: str = ""
    review: str = ""

    def where(self) -> tuple[str, list]:
        clauses, params = ["1 = 1"], []
        if self.annotator:
            clauses.append("annotator = ?")
            params.append(self.annotator)
        if self.model_version is not None:
            clauses.append("model_version = ?")
            params.append(int(self.model_version))
        if self.strategy:
            clauses.append("COALESCE(strategy, 'other') = ?")
            params.append(self.strategy)
        if self.review:
            clauses.append("review = ?")
            params.append(self.review)
        return " AND ".join(clauses), params


def check_tokens(tokens: list[str], what: str = "the corrected sequence") -> list[str]:
    """Only vocabulary tokens, 1..MAX_PRIMITIVES of them; raises ValueError saying what to fix."""
    problem = sequence_problem(tokens, what)
    if problem:
        hint = ": add at least one step (or accept the prediction)" if not tokens else ""
        raise ValueError(problem + hint)
    return list(tokens)


def save(store: Store, views: list[View], *, predicted: list[str], corrected: list[str],
         annotator: str, note: str = "", model_version: int | None = None,
         session_item: int | None = None, predicted_prob: float | None = None,
         prediction_id: str | None = None) -> int:
    """Store the views and one correction in one transaction; returns the correction id.

    A prediction is saved at most once (undo frees it): a second save of the same answer would
    be a duplicate training item, and is what a double key press or a stale page produces.
    """
    check_tokens(corrected)
    with store.transaction() as con:
        if prediction_id:
            dup = con.execute("SELECT id FROM corrections WHERE prediction_id = ?",
                              (prediction_id,)).fetchone()
            if dup is not None:
                raise StoreError(f"this answer was already saved as record {dup['id']}; press "
                                 "Predict (or Next item) for new views, or undo that record")
        if session_item is not None:
            _replace_item_record(con, int(session_item), annotator)
        shas = [store.put_view(con, v.data, ext=v.ext, width=v.width, height=v.height,
                               mode=v.mode) for v in views]
        cur = con.execute(
            "INSERT INTO corrections (created, annotator, model_version, predicted, corrected, "
            "strategy, accepted_prediction, note, session_item, predicted_prob, prediction_id) "
            "VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
            (time.time(), annotator, model_version, seq_key(predicted), seq_key(corrected),
             strategy_name(corrected), int(list(predicted) == list(corrected)), note,
             session_item, predicted_prob, prediction_id or None))
        cid = int(cur.lastrowid)
        con.executemany("INSERT INTO correction_views (correction_id, position, sha256) "
                        "VALUES (?, ?, ?)", [(cid, i, s) for i, s in enumerate(shas)])
        if session_item is not None:
            con.execute("UPDATE session_items SET done_by = ?, done = ?, correction_id = ? "
                        "WHERE id = ?", (annotator, time.time(), cid, session_item))
        events.log(con, annotator, "save", cid, predicted=seq_key(predicted),
                   corrected=seq_key(corrected), model_version=model_version, views=len(shas),
                   prediction_id=prediction_id or None, session_item=session_item)
    return cid


def _replace_item_record(con, item_id: int, annotator: str) -> None:
    """A queue item saved again (after Back) by whoever did it replaces its record; one done
    by someone else is refused."""
    prev = con.execute("SELECT done_by, correction_id FROM session_items WHERE id = ? AND "
                       "done IS NOT NULL", (item_id,)).fetchone()
    if prev is None:
        return
    if prev["done_by"] != annotator:
        raise PermissionDenied(f"this work-queue item was already done by {prev['done_by']}; "
                               "press Next item")
    if prev["correction_id"] is not None:
        con.execute("DELETE FROM corrections WHERE id = ?", (prev["correction_id"],))


def rows(store: Store, filters: Filters | None = None, limit: int = 500) -> list[dict]:
    """Corrections matching ``filters``, newest first, as plain dicts (see COLUMNS)."""
    where, params = (filters or Filters()).where()
    out = store.query(
        f"SELECT c.*, (SELECT COUNT(*) FROM correction_views v WHERE v.correction_id = c.id) "
        f"AS views FROM corrections c WHERE {where} ORDER BY c.id DESC LIMIT ?",
        (*params, int(limit)))
    result = []
    for r in out:
        d = {k: r[k] for k in COLUMNS}
        d["created"] = time.strftime("%Y-%m-%d %H:%M:%S %Z", time.localtime(r["created"]))
        d["strategy"] = d["strategy"] or "other"
        d["accepted_prediction"] = bool(d["accepted_prediction"])
        if d["predicted_prob"] is not None:
            d["predicted_prob"] = round(float(d["predicted_prob"]), 4)
        result.append(d)
    return result


def _owner(store: Store, cid: int) -> str:
    found = store.query("SELECT annotator FROM corrections WHERE id = ?", (int(cid),))
    if not found:
        raise StoreError(f"there is no correction {cid}; pick an id from the table")
    return found[0]["annotator"]


@dataclass(frozen=True)
class Reopened:
    """The work-queue item a deleted record had done, now open again, and the prediction the
    record was saved from (an answer can be saved once, so it can be saved again now)."""

    item: int
    prediction_id: str | None


def delete(store: Store, cid: int, user: str, *, admin: bool = False,
           undo: bool = False) -> Reopened | None:
    """Delete one correction: your own, or anyone's for an admin. Its view files go too, unless
    another record or a work-queue item uses them. Returns the queue item it reopens, if any."""
    owner = _owner(store, cid)
    if owner != user and not admin:
        raise PermissionDenied(f"correction {cid} was saved by {owner!r}; only they or an admin "
                               "can delete it")
    with store.releasing_views() as (con, release):
        shas = [r["sha256"] for r in con.execute(
            "SELECT sha256 FROM correction_views WHERE correction_id = ?", (int(cid),))]
        row = con.execute("SELECT corrected, prediction_id FROM corrections WHERE id = ?",
                          (int(cid),)).fetchone()
        item = con.execute("SELECT id FROM session_items WHERE correction_id = ?",
                           (int(cid),)).fetchone()
        con.execute("UPDATE session_items SET done = NULL, done_by = NULL, correction_id = NULL "
                    "WHERE correction_id = ?", (int(cid),))
        con.execute("DELETE FROM corrections WHERE id = ?", (int(cid),))
        release(shas)
        events.log(con, user, "delete", cid, annotator=owner, undo=undo,
                   corrected=row["corrected"] if row else None)
    return Reopened(int(item["id"]), row["prediction_id"] if row else None) if item else None


def undo_last(store: Store, user: str) -> tuple[int, Reopened | None]:
    """Delete the user's most recent correction; returns its id and the queue item it
    reopens."""
    found = store.query("SELECT MAX(id) AS id FROM corrections WHERE annotator = ?", (user,))
    if not found or found[0]["id"] is None:
        raise StoreError(f"{user!r} has no saved correction to undo")
    cid = int(found[0]["id"])
    return cid, delete(store, cid, user, undo=True)


def review(store: Store, cid: int, reviewer: str, decision: str) -> None:
    """A reviewer accepts or rejects someone else's correction; nobody, admins included,
    reviews their own. A later review replaces the state; the log keeps every one."""
    if decision not in REVIEWS:
        raise ValueError(f"review must be one of {', '.join(REVIEWS)}, not {decision!r}")
    if _owner(store, cid) == reviewer:
        raise PermissionDenied("you cannot review your own correction; ask another reviewer")
    with store.transaction() as con:
        before = con.execute("SELECT review, reviewer FROM corrections WHERE id = ?",
                             (int(cid),)).fetchone()
        con.execute("UPDATE corrections SET review = ?, reviewer = ?, reviewed = ? WHERE id = ?",
                    (decision, reviewer, time.time(), int(cid)))
        events.log(con, reviewer, "review", cid, decision=decision,
                   before=before["review"] if before else None,
                   before_by=before["reviewer"] if before else None)


def view_shas(store: Store, cid: int) -> list[str]:
    return [r["sha256"] for r in store.query(
        "SELECT sha256 FROM correction_views WHERE correction_id = ? ORDER BY position",
        (int(cid),))]


def load_gray(store: Store, sha: str) -> np.ndarray:
    """A stored view as an 8-bit gray array, read as uploads are (``images.read_view``)."""
    return gray_of_file(store.view_path(sha))


def training_items(store: Store, accepted_only: bool = False) -> list[tuple[list[np.ndarray],
                                                                           list[str], int]]:
    """(gray views, corrected tokens, id) of every correction (or only reviewed-accepted ones)."""
    where = "review = 'accepted'" if accepted_only else "review != 'rejected'"
    out = []
    for r in store.query(f"SELECT id, corrected FROM corrections WHERE {where} ORDER BY id"):
        grays = [load_gray(store, s) for s in view_shas(store, r["id"])]
        out.append((grays, r["corrected"].split(" "), int(r["id"])))
    return out


def export(store: Store, name: str, filters: Filters | None = None, *,
           user: str = "") -> tuple[Path, Path, Path]:
    """Write the matching corrections as a §6 dataset folder, a CSV and a zip of the folder, in
    ``user``'s own export folder; returns the three paths. Everything is written aside and
    moved into place only when complete; a name already used is refused (``files``)."""
    paths = export_paths(store, user, name)
    found = rows(store, filters, limit=1_000_000)
    if not found:
        raise StoreError("no corrections match the filter; nothing to export")
    items = []
    for r in found[::-1]:
        grays = [load_gray(store, s) for s in view_shas(store, r["id"])]
        views = common_size(grays)
        items.append((Record(id=f"c{r['id']:06d}", views=[], azimuth_deg=[
            round(360.0 * k / len(grays), 6) for k in range(len(grays))],
            label=r["corrected"].split(" "), scene={"source": "correction", **{
                k: r[k] for k in ("annotator", "model_version", "predicted", "predicted_prob",
                                  "review", "note")}}), views))
    flt = (filters or Filters()).__dict__
    staging = Path(tempfile.mkdtemp(prefix=f".{name}.", suffix=".partial", dir=paths.owner_dir))
    try:
        write_dataset(staging / "data", items, info={"made_by": "grasp_demo app export",
                                                     "filters": flt, "n": len(items)})
        with open(staging / "data.csv", "w", newline="", encoding="utf-8") as fh:
            w = csv.DictWriter(fh, fieldnames=COLUMNS)
            w.writeheader()
            w.writerows({k: _cell(v) for k, v in r.items()} for r in found[::-1])
        shutil.make_archive(str(staging / "data"), "zip", root_dir=staging / "data")
        with _EXPORTING, store.transaction() as con:
            events.log(con, user, "export", None, name=name, n=len(items), filters=flt,
                       records=[int(r["id"]) for r in found[::-1]])
            done = []
            try:  # the event commits only if all three are in place
                for staged, dest in ((staging / "data.csv", paths.csv),
                                     (staging / "data.zip", paths.zip),
                                     (staging / "data", paths.folder)):
                    place(staged, dest)
                    done.append(dest)
            except BaseException:
                for dest in done:
                    shutil.rmtree(dest) if dest.is_dir() else dest.unlink(missing_ok=True)
                raise
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return paths.folder, paths.csv, paths.zip


def _cell(value):
    """A CSV cell that a spreadsheet will not run as a formula."""
    if isinstance(value, str) and value[:1] in ("=", "+", "-", "@", "\t", "\r"):
        return "'" + value
    return value
