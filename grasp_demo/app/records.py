"""Handlers that show stored data to the users allowed to see it: a record's history and
views, and earlier exports (plain functions of AppContext, like ``handlers``)."""

from __future__ import annotations

import json
import time

from . import corrections, events
from .checks import whole_number
from .context import AppContext
from .files import owned_export
from .handlers import fail, identify
from .store import StoreError

HISTORY_COLUMNS = events.COLUMNS


def _record_id(cid) -> int:
    try:
        return whole_number(cid, "record id")
    except ValueError as exc:
        raise fail(exc) from exc


def record_history(ctx: AppContext, request, annotator: str, cid) -> list[list]:
    """Every event of a record (saved, reviewed, exported, used for retraining, deleted), oldest
    first; any logged-in user may read it, as they may read the corrections table."""
    identify(ctx, request, annotator)
    found = events.history(ctx.store, _record_id(cid))
    if not found:
        raise fail(f"record {int(cid)} has no history: no such record was ever saved")
    return events.table(found)


def record_views(ctx: AppContext, request, annotator: str, cid, check: bool = True
                 ) -> list[str]:
    """Copies of a record's stored views, in their order (for a reviewer to look at).

    With ``check`` (the Views button) the caller must be logged in and the record must still
    exist; a click on a row of the corrections table, which everyone may read, passes False
    (a record deleted since the table was drawn then shows no views)."""
    if check:
        identify(ctx, request, annotator)
    rid = _record_id(cid)
    try:
        if check and not ctx.store.query("SELECT 1 FROM corrections WHERE id = ?", (rid,)):
            raise StoreError(f"there is no correction {rid}; pick an id from the table")
        shas = corrections.view_shas(ctx.store, rid)
        return ctx.outbox.hand([ctx.store.view_path(s) for s in shas])
    except StoreError as exc:
        raise fail(exc) from exc


def export_choices(ctx: AppContext, request, annotator: str) -> list[tuple[str, int]]:
    """The exports the user may download (their own; an admin's: everyone's), newest first,
    as (label, event id)."""
    user, admin = _who(ctx, request, annotator)
    rows = ctx.store.query("SELECT id, at, actor, detail FROM events WHERE action = 'export' "
                           "ORDER BY id DESC LIMIT 500")
    out = []
    for r in rows:
        if r["actor"] == user or admin:
            d = json.loads(r["detail"])
            when = time.strftime("%Y-%m-%d %H:%M", time.localtime(r["at"]))
            out.append((f"{d['name']} ({r['actor']}, {when}, {d.get('n')} records)",
                        int(r["id"])))
    return out


def _who(ctx: AppContext, request, annotator: str) -> tuple[str, bool]:
    user = identify(ctx, request, annotator)
    return user, ctx.identify(request, annotator)[1]


def download_export(ctx: AppContext, request, annotator: str, export_id) -> list[str]:
    """Copies of an earlier export's zip and CSV, for its owner or an admin."""
    user, admin = _who(ctx, request, annotator)
    if export_id in (None, ""):
        raise fail("choose an export from the list (press Refresh exports first)")
    try:
        eid = whole_number(export_id, "export")
    except ValueError as exc:
        raise fail(exc) from exc
    rows = ctx.store.query("SELECT actor, detail FROM events WHERE id = ? AND action = 'export'",
                           (eid,))
    if not rows:
        raise fail(f"there is no export {eid}; choose one from the list")
    try:
        event = {"actor": rows[0]["actor"], "detail": json.loads(rows[0]["detail"])}
        return ctx.outbox.hand(owned_export(ctx.store, event, user, admin))
    except StoreError as exc:
        raise fail(exc) from exc
