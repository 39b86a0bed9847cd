"""Handlers for work queues, retraining and model versions (plain functions of AppContext)."""

from __future__ import annotations

import json
import time
from dataclasses import replace
from pathlib import Path

from . import sessions as S
from .checks import plain_name, whole_number
from .context import AppContext
from .handlers import engine_of, fail, identify
from .jobs import RetrainParams, job_row
from .promotion import COMPARISON_COLUMNS, comparison_rows  # noqa: F401 (the page's headers)
from .store import StoreError

VERSION_COLUMNS = ["version", "active", "source", "parent", "created", "valid (regression set)",
                   "right (held-out corrections)", "recommendation", "note"]


# --------------------------------------------------------------------------- sessions


def import_session(ctx: AppContext, request, annotator: str, folder: str, name: str = "",
                   progress=None) -> dict:
    """Admin: import a dataset folder on the server as a work queue."""
    user = identify(ctx, request, annotator, admin=True)
    path = Path((folder or "").strip()).expanduser()
    if not str(folder or "").strip() or not path.is_dir():
        raise fail(f"{folder!r} is not a folder on the server; give the path of a dataset "
                   "folder (one holding manifest.jsonl)")
    cb = None if progress is None else (lambda i, n: progress((i, n), desc="scoring scenes"))
    try:
        name = plain_name(name, "the session name") if str(name or "").strip() else ""
        sid = S.import_dataset(ctx.store, path, engine_of(ctx), user=user, name=name,
                               progress=cb)
    except (StoreError, ValueError) as exc:
        raise fail(exc) from exc
    done, total = S.progress(ctx.store, sid)
    return {"id": sid, "message": f"Imported session {sid} with {total} item(s).",
            "choices": session_choices(ctx)}


def session_choices(ctx: AppContext) -> list[tuple[str, int]]:
    return [(f"{s['id']}: {s['name']} ({s['done']} of {s['total']} done)", s["id"])
            for s in S.list_sessions(ctx.store)]


def next_item(ctx: AppContext, request, annotator: str, session_id) -> dict:
    """The least-confident undone item of a session, its views and the progress line."""
    user = identify(ctx, request, annotator)
    if session_id in (None, ""):
        raise fail("choose a correction session first (an admin imports one)")
    try:
        sid = whole_number(session_id, "session")
        done, total = S.progress(ctx.store, sid)
        item = S.next_item(ctx.store, sid, user)
        files = None if item is None else ctx.outbox.hand(item.view_paths)
    except (StoreError, ValueError) as exc:
        raise fail(exc) from exc
    if item is None:
        return {"item": None, "files": None,
                "progress": f"{done} of {total} done: nothing left in this session."}
    conf = "" if item.confidence is None else f"; model confidence {item.confidence:.0%}"
    return {"item": item.id, "files": files,
            "progress": f"{done} of {total} done. Now: scene {item.scene_id}{conf}."}


# --------------------------------------------------------------------------- retraining


def retrain(ctx: AppContext, request, annotator: str, epochs=None, n_generated=None,
            accepted_only=False, lr=None, again=False) -> dict:
    """Admin: start a background retraining job on the saved corrections (blank settings keep
    the recipe's defaults; ``again`` runs a job identical to a finished one)."""
    user = identify(ctx, request, annotator, admin=True)
    try:
        params = RetrainParams.of_form(epochs=None if epochs is None else int(epochs),
                                       n_generated=None if n_generated is None
                                       else int(n_generated),
                                       lr=None if lr is None else float(lr),
                                       accepted_only=bool(accepted_only))
        params = replace(params, regression_n=ctx.regression_n)
        job_id = ctx.retrainer.start(user, params, again=bool(again))
    except (StoreError, ValueError, TypeError) as exc:
        raise fail(exc) from exc
    return {"job": job_id, "message": f"Retraining job {job_id} started by {user}; the app "
                                      "stays usable while it runs."}


def comparison(result: dict) -> list[list]:
    """Old vs new model, scene by scene, on the regression set and the held-out corrections."""
    from ..training.regression import Paired
    pairs = {k: Paired(**v) for k, v in (result.get("comparison") or {}).items()}
    return comparison_rows(pairs)


def retrain_status(ctx: AppContext, job_id=None) -> dict:
    """The latest (or a given) job: state, progress line, comparison rows; 'running' flag."""
    job = job_row(ctx.store, int(job_id) if job_id not in (None, "", 0) else None)
    if job is None:
        return {"state": "none", "running": False, "line": "No retraining job yet.",
                "comparison": [], "job": {}}
    p = job["progress"]
    line = f"Job {job['id']} ({job['started_by']}): {job['state']}"
    if p.get("step") is not None:
        loss = "-" if p.get("loss") is None else f"{p['loss']:.3f}"
        line += f" · epoch {p.get('epoch')}/{p.get('epochs')} · step {p['step']}/{p.get('total')}"\
                f" · loss {loss}"
    if job["message"]:
        line += f" · {job['message']}"
    return {"state": job["state"], "running": job["state"] in ("queued", "running",
                                                               "cancelling"),
            "line": line, "comparison": comparison(job["result"]), "job": job}


def cancel_retrain(ctx: AppContext, request, annotator: str) -> str:
    identify(ctx, request, annotator, admin=True)
    job = job_row(ctx.store)
    if job is None or job["state"] not in ("queued", "running"):
        raise fail("no retraining job is running")
    ctx.retrainer.cancel(job["id"])
    return f"Asked job {job['id']} to stop."


# --------------------------------------------------------------------------- versions


def _valid(v, where: str) -> str:
    got = ((v.metrics.get(where) or {}).get("new") or {}).get("valid_rate")
    if got is None and v.source == "shipped":
        return "(the reference)"
    return "-" if got is None else f"{got:.3f}"


def versions_table(ctx: AppContext) -> list[list]:
    active = ctx.registry.active_id()
    rows = []
    for v in ctx.registry.all():
        d = v.metrics.get("decision") or {}
        rec = "" if not d else ("promote" if d.get("promote") else "do not promote")
        rows.append([v.id, "yes" if v.id == active else "", v.source,
                     "" if v.parent is None else v.parent,
                     time.strftime("%Y-%m-%d %H:%M %Z", time.localtime(v.created)),
                     _valid(v, "regression"), _valid(v, "corrections"), rec, v.note])
    return rows


def _activate(ctx: AppContext, version, user: str, action: str) -> str:
    try:
        v = ctx.registry.activate(whole_number(version, "version"), user, action)
    except (StoreError, ValueError, TypeError) as exc:
        raise fail(exc) from exc
    return f"Model version {v.id} ({v.source}) is now answering."


def promote(ctx: AppContext, request, annotator: str, version, confirm=False) -> str:
    """Admin: make a version the active model, in the running app. A version significantly
    worse than its parent on the regression set is promoted only with ``confirm``."""
    user = identify(ctx, request, annotator, admin=True)
    if version in (None, ""):
        raise fail("give the version number to promote (see the versions table)")
    try:
        v = ctx.registry.get(whole_number(version, "version"))
    except (StoreError, ValueError, TypeError) as exc:
        raise fail(exc) from exc
    d = v.metrics.get("decision") or {}
    if d.get("needs_confirm") and not confirm:
        raise fail(f"version {v.id} is significantly worse than version {v.parent} on the "
                   f"regression set ({d.get('reason')}). Tick 'promote anyway' to promote it "
                   "all the same")
    return _activate(ctx, v.id, user, "promote")


def rollback(ctx: AppContext, request, annotator: str, version=None) -> str:
    """Admin: return to an earlier version (default: the active version's parent)."""
    user = identify(ctx, request, annotator, admin=True)
    active = ctx.registry.get(ctx.registry.active_id())
    try:
        target = active.parent if version in (None, "", 0) else whole_number(version, "version")
    except ValueError as exc:
        raise fail(exc) from exc
    if target is None:
        raise fail(f"version {active.id} has no parent; give the version to roll back to")
    if int(target) >= active.id:
        raise fail(f"rollback goes to an earlier version than {active.id}; use promote for "
                   f"version {target}")
    return _activate(ctx, target, user, "rollback")


def job_json(ctx: AppContext) -> str:
    return json.dumps(retrain_status(ctx)["job"], default=str)
