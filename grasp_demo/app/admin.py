"""Handlers for work queues, retraining and model versions (plain functions of AppContext)."""

from __future__ import annotations

import time
from pathlib import Path

from . import sessions
from .checks import plain_name, whole_number
from .context import AppContext
from .handlers import engine_of, fail, identify
from .jobs import LIVE, RetrainParams, job_row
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
        sid = sessions.import_dataset(ctx.store, path, engine_of(ctx), user=user, name=name,
                               progress=cb)
    except (StoreError, ValueError) as exc:
        raise fail(exc) from exc
    done, total = sessions.progress(ctx.store, sid)
    return {"id": sid, "message": f"Imported session {sid} with {total} item(s).",
            "choices": session_choices(ctx)}


def session_choices(ctx: AppContext) -> list[tuple[str, int]]:
    return [(f"{s['id']}: {s['name']} ({s['done']} of {s['total']} done)", s["id"])
            for s in sessions.list_sessions(ctx.store)]


def _trail(trail: dict | None) -> dict:
    """A tab's queue history: the item shown, the items shown before it, the items skipped."""
    t = dict(trail or {})
    return {"shown": t.get("shown"), "history": list(t.get("history") or []),
            "skipped": list(t.get("skipped") or [])}


def _served(ctx: AppContext, sid: int, item, trail: dict, now: str) -> dict:
    """What the page gets for a served item: its views, id, the progress line, the trail."""
    done, total = sessions.progress(ctx.store, sid)
    conf = "" if item.confidence is None else f"; model confidence {item.confidence:.0%}"
    trail["shown"] = item.id
    return {"item": item.id, "files": ctx.outbox.hand(item.view_paths), "trail": trail,
            "progress": f"{done} of {total} done. {now}: scene {item.scene_id}{conf}.",
            "choices": session_choices(ctx)}


def _session(session_id) -> int:
    if session_id in (None, ""):
        raise fail("choose a correction session first (an admin imports one)")
    try:
        return whole_number(session_id, "session")
    except ValueError as exc:
        raise fail(exc) from exc


def next_item(ctx: AppContext, request, annotator: str, session_id, trail=None,
              now: str = "Now") -> dict:
    """The least-confident undone item of a session (skipped ones last), its views and the
    progress line; the item shown before goes on the tab's trail (for Back)."""
    user = identify(ctx, request, annotator)
    sid, t = _session(session_id), _trail(trail)
    try:
        sessions.progress(ctx.store, sid)
        item = sessions.next_item(ctx.store, sid, user, skip=t["skipped"])
    except (StoreError, ValueError) as exc:
        raise fail(exc) from exc
    if t["shown"] is not None and (item is None or t["shown"] != item.id):
        t["history"] = [*t["history"], t["shown"]][-50:]
    if item is None:
        done, total = sessions.progress(ctx.store, sid)
        t["shown"] = None
        return {"item": None, "files": None, "trail": t, "choices": session_choices(ctx),
                "progress": f"{done} of {total} done: nothing left in this session."}
    if item.id in t["skipped"]:
        now = "Only skipped items are left. Now"
        t["skipped"] = [i for i in t["skipped"] if i != item.id]
    return _served(ctx, sid, item, t, now)


def skip_item(ctx: AppContext, request, annotator: str, session_id, item_id=None,
              trail=None) -> dict:
    """Skip: release the item shown (anyone may take it at once), serve the next one; the
    skipped item comes back to this tab only once the rest is done."""
    user = identify(ctx, request, annotator)
    t = _trail(trail)
    current = item_id if item_id is not None else t["shown"]
    if current is not None:
        sessions.release(ctx.store, int(current), user)
        t["skipped"] = [*t["skipped"], int(current)][-200:]
    return next_item(ctx, request, annotator, session_id, t, now="Skipped; now")


def back_item(ctx: AppContext, request, annotator: str, session_id, item_id=None,
              trail=None) -> dict:
    """Back: release the item shown and serve the one shown before it again; one you saved
    is replaced by your next save of it."""
    user = identify(ctx, request, annotator)
    sid, t = _session(session_id), _trail(trail)
    if not t["history"]:
        raise fail("there is no earlier item in this tab; press Next item")
    if item_id is not None:
        sessions.release(ctx.store, int(item_id), user)
    previous = t["history"][-1]
    try:
        item, record = sessions.claim(ctx.store, previous, user)
    except StoreError as exc:
        raise fail(exc) from exc
    t["history"] = t["history"][:-1]
    t["skipped"] = [i for i in t["skipped"] if i != item.id]
    now = "Back" if record is None else f"Back (your record {record}; saving replaces it)"
    return _served(ctx, sid, item, t, now)


def after_save(ctx: AppContext, session_id, trail=None) -> dict | None:
    """The progress line once the item shown was saved (None when the save was no queue
    item's)."""
    t = _trail(trail)
    if session_id in (None, "") or t["shown"] is None:
        return None
    record = sessions.done_record(ctx.store, int(t["shown"]))
    if record is None:
        return None
    done, total = sessions.progress(ctx.store, int(session_id))
    left = ("nothing is left in this session." if done == total else
            "press Next item (Alt+N) for the next one.")
    return {"progress": f"{done} of {total} done. Saved as record {record}; {left}",
            "choices": session_choices(ctx)}


def after_undo(ctx: AppContext, session_id, trail, cid: int, bound: bool) -> dict | None:
    """The progress line once an undo reopened a queue item (None outside a session);
    ``bound``: it is the item shown, which the next Save saves again."""
    if session_id in (None, "") or _trail(trail)["shown"] is None:
        return None
    done, total = sessions.progress(ctx.store, int(session_id))
    what = ("this item is open again: Save (Alt+S) saves it anew" if bound else
            "its item goes back to the queue")
    return {"progress": f"{done} of {total} done. Record {cid} undone; {what}.",
            "choices": session_choices(ctx)}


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
                                       accepted_only=bool(accepted_only),
                                       regression_n=ctx.regression_n)
        job_id = ctx.retrainer.start(user, params, again=bool(again))
    except (StoreError, ValueError, TypeError) as exc:
        raise fail(exc) from exc
    return {"job": job_id, "message": f"Retraining job {job_id} started by {user}; the app "
                                      "stays usable while it runs."}


def comparison(result: dict) -> list[list]:
    """Old vs new model, scene by scene, on the regression set and the held-out corrections."""
    from ..training.regression import Likelier, Paired
    pairs = {k: Paired(**v) for k, v in (result.get("comparison") or {}).items()}
    likelier = result.get("likelier")
    return comparison_rows(pairs, Likelier(**likelier) if likelier else None)


def retrain_status(ctx: AppContext, job_id=None) -> dict:
    """The latest (or a given) job: state, progress line, comparison rows; 'running' flag."""
    job = job_row(ctx.store, int(job_id) if job_id not in (None, "", 0) else None)
    if job is None:
        return {"state": "none", "running": False, "line": "No retraining job yet.",
                "comparison": [], "job": {}, "bar": None, "losses": []}
    p = job["progress"]
    line = f"Job {job['id']} ({job['started_by']}): {job['state']}"
    bar = None
    if p.get("step") is not None and not p.get("total"):  # no step counted yet
        if job["state"] in LIVE:  # (a job cancelled or failed then has none to show)
            line += " · starting the training process (loading the model and the data)"
    elif p.get("step") is not None:
        loss = "-" if p.get("loss") is None else f"{p['loss']:.3f}"
        line += f" · epoch {p.get('epoch')}/{p.get('epochs')} · step {p['step']}/{p.get('total')}"\
                f" · loss {loss}"
        bar = {"fraction": min(1.0, p["step"] / p["total"]), "eta_s": _eta(p)
               if job["state"] in LIVE else None}
    if job["message"]:
        line += f" · {job['message']}"
    version = (job["result"] or {}).get("version")
    if job["state"] == "succeeded" and version is not None:
        active = ctx.registry.active_id()
        line += (f" · version {version} is answering now" if version == active else
                 f" · version {version} is not answering (version {active} is): promote it to "
                 "use it")
    return {"state": job["state"], "running": job["state"] in LIVE,
            "line": line, "comparison": comparison(job["result"]), "job": job, "bar": bar,
            "losses": [h for h in p.get("history") or [] if h[1] is not None]}


def _eta(p: dict) -> float | None:
    """Seconds left at the rate since the first reported step, or None before a rate exists."""
    since, at = p.get("since") or [], p.get("at")
    if len(since) != 2 or at is None or p["step"] <= since[1] or at <= since[0]:
        return None
    rate = (at - since[0]) / (p["step"] - since[1])  # seconds a step
    return max(0.0, rate * (p["total"] - p["step"]) - (time.time() - at))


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
    ctx.activated()  # its regression scores, before the next job needs them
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
    try:
        ctx.registry.get(int(target))  # a version that does not exist is named as such
    except StoreError as exc:
        raise fail(exc) from exc
    if int(target) >= active.id:
        raise fail(f"rollback goes to an earlier version than {active.id}; use promote for "
                   f"version {target}")
    return _activate(ctx, target, user, "rollback")
