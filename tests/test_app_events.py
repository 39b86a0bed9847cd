"""Reviews follow the documented rule (nobody reviews their own correction, admins included),
and the append-only event log records who did what, and when."""

from __future__ import annotations

import sqlite3

import gradio as gr
import pytest
from app_support import EXAMPLE_VIEWS, Req, make_checkpoint

from grasp_demo.app import admin as A
from grasp_demo.app import events
from grasp_demo.app import handlers as H
from grasp_demo.app import records as R
from grasp_demo.app.context import AppContext, User

TOP = "reach:top close:power"


@pytest.fixture(scope="module")
def weights(tmp_path_factory):
    return make_checkpoint(tmp_path_factory.mktemp("w") / "grasp_net.pt")


@pytest.fixture()
def ctx(tmp_path, weights) -> AppContext:
    users = {"ann": User("ann", "a"), "bob": User("bob", "b"), "boss": User("boss", "c", "admin")}
    return AppContext.create(tmp_path / "data", weights, users=users, isolate_jobs=False)


def _save(ctx, who, views=EXAMPLE_VIEWS) -> int:
    return H.save_correction(ctx, Req(who), views, "reach:top fail", TOP, "", "", 1)["id"]


def test_nobody_reviews_their_own_correction_not_even_an_admin(ctx) -> None:
    own = _save(ctx, "boss")
    with pytest.raises(gr.Error, match="cannot review your own"):
        H.review(ctx, Req("boss"), "", own, "accepted")
    H.review(ctx, Req("ann"), "", own, "accepted")
    theirs = _save(ctx, "ann")
    H.review(ctx, Req("boss"), "", theirs, "rejected")  # an admin reviews others' work
    states = {r[0]: r[8] for r in H.list_corrections(ctx)}
    assert states == {own: "accepted", theirs: "rejected"}


def test_local_mode_keeps_the_rule_for_the_local_admin(tmp_path, weights) -> None:
    local = AppContext.create(tmp_path / "local", weights)
    cid = H.save_correction(local, None, EXAMPLE_VIEWS, "reach:top fail", TOP, "me", "", 1)["id"]
    with pytest.raises(gr.Error, match="cannot review your own"):
        H.review(local, None, "me", cid, "accepted")


def test_a_record_history_keeps_every_review_and_its_export_and_delete(ctx) -> None:
    cid = _save(ctx, "ann")
    H.review(ctx, Req("bob"), "", cid, "accepted")
    H.review(ctx, Req("boss"), "", cid, "rejected")  # replaces the state, not the history
    H.export(ctx, Req("bob"), "", "rep", H.filters())
    H.delete(ctx, Req("ann"), "", cid)
    got = events.history(ctx.store, cid)
    assert [(e["actor"], e["action"]) for e in got] == [
        ("ann", "save"), ("bob", "review"), ("boss", "review"), ("bob", "export"),
        ("ann", "delete")]
    assert [e["detail"].get("decision") for e in got[1:3]] == ["accepted", "rejected"]
    assert got[2]["detail"]["before"] == "accepted" and got[2]["detail"]["before_by"] == "bob"
    assert got[0]["detail"]["corrected"] == TOP and got[3]["detail"]["name"] == "rep"
    assert all(b["at"] >= a["at"] for a, b in zip(got, got[1:]))
    rows = R.record_history(ctx, Req("bob"), "", cid)  # what the page shows, after the delete
    assert [r[1] for r in rows] == ["ann", "bob", "boss", "bob", "ann"]
    assert rows[1][2] == f"review (record {cid})" and "decision=accepted" in rows[1][3]
    with pytest.raises(gr.Error, match="no history"):
        R.record_history(ctx, Req("bob"), "", cid + 100)


def test_the_event_log_is_append_only(ctx) -> None:
    _save(ctx, "ann")
    con = sqlite3.connect(ctx.store.db_path)
    for sql in ("UPDATE events SET actor = 'mallory'", "DELETE FROM events"):
        with pytest.raises(sqlite3.IntegrityError, match="append-only"):
            con.execute(sql)
    con.close()
    assert [e["actor"] for e in events.recent(ctx.store)] == ["ann"]


def test_promotions_rollbacks_undo_and_retraining_are_logged(ctx, monkeypatch) -> None:
    newer = make_checkpoint(ctx.store.data_dir / "models" / "v2.pt", seed=1)
    vid = ctx.registry.register(newer, parent=1, data={}, metrics={})
    A.promote(ctx, Req("boss"), "", vid)
    A.rollback(ctx, Req("boss"), "", None)
    a, b = _save(ctx, "ann"), _save(ctx, "bob", EXAMPLE_VIEWS[:3])
    H.undo(ctx, Req("bob"), "")

    def broken(*args, **kwargs):
        raise RuntimeError("no training today")
    monkeypatch.setattr(ctx.retrainer, "_work", broken)
    _save(ctx, "bob", EXAMPLE_VIEWS[:2])
    A.retrain(ctx, Req("boss"), "", epochs=1, n_generated=0)
    ctx.retrainer.join(60)
    log = events.recent(ctx.store)[::-1]
    assert [(e["actor"], e["action"]) for e in log] == [
        ("boss", "promote"), ("boss", "rollback"), ("ann", "save"), ("bob", "save"),
        ("bob", "delete"), ("bob", "save"), ("boss", "retrain started"),
        ("boss", "retrain finished")]
    assert log[0]["detail"] == {"version": vid, "before": 1}
    assert log[1]["detail"] == {"version": 1, "before": vid}
    assert log[4]["record"] == b and log[4]["detail"]["undo"] is True
    assert a in log[6]["detail"]["records"] and log[7]["detail"]["outcome"] == "failed"
    assert "retrain started" in [e["action"] for e in events.history(ctx.store, a)]
