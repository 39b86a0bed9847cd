"""The app's handlers, imported and called directly (no server, no UI)."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import gradio as gr
import numpy as np
import pytest
from app_support import EXAMPLE_VIEWS, image_bytes, make_checkpoint, write

from grasp_demo.app import admin as A
from grasp_demo.app import corrections as C
from grasp_demo.app import handlers as H
from grasp_demo.app import records as R
from grasp_demo.app.context import AppContext, User
from grasp_demo.data.dataset_io import read_manifest
from grasp_demo.spec import MEANINGS, PRIMITIVES

TOP = "reach:top close:power"


@pytest.fixture(scope="module")
def weights(tmp_path_factory):
    return make_checkpoint(tmp_path_factory.mktemp("w") / "grasp_net.pt")


@pytest.fixture()
def ctx(tmp_path, weights) -> AppContext:
    return AppContext.create(tmp_path / "data", weights)


class Req:
    """Stands in for gr.Request: only ``username`` is read."""

    def __init__(self, username):
        self.username = username


def test_predict_returns_consistent_probabilities(ctx) -> None:
    out = H.predict(ctx, EXAMPLE_VIEWS, beam=3, n_best=3)
    r = out.to_json()
    assert r["views"] == 6 and r["model_version"] == 1
    assert all(t in PRIMITIVES for t in r["sequence"])
    assert math.isclose(np.prod(r["token_probs"]) * r["eos_prob"], r["prob"], rel_tol=1e-5)
    probs = [a["prob"] for a in r["alternatives"]]
    assert probs == sorted(probs, reverse=True) and len(probs) == 3
    assert r["markov"] is not None and r["markov"]["sequence"]
    steps, info = H.step_rows(out.best), H.info_line(out)
    assert [row[1] for row in steps] == r["sequence"] + ["<eos>"]
    assert steps[0][2] == MEANINGS[r["sequence"][0]]
    choices = H.token_choices(out.best.tokens)
    assert choices[0] == H.WHOLE and len(choices) == len(r["sequence"]) + 2
    assert [row[2] for row in H.alternative_rows(out.prediction)] == [
        " ".join(a["sequence"]) for a in r["alternatives"]]
    assert "model version 1" in info and "6 view(s)" in info
    assert "colored_views" not in vars(out.prediction)  # pictures are visualize's job
    assert r["low_confidence"] is (r["prob"] < H.LOW_CONFIDENCE)
    assert ("Low confidence" in info) is r["low_confidence"]
    json.dumps(r)  # plain data, as the page's JSON component and /predict need


def test_confidence_note_flags_only_answers_below_the_threshold() -> None:
    assert H.confidence_note(H.LOW_CONFIDENCE) == "" and H.confidence_note(0.99) == ""
    note = H.confidence_note(0.42)
    assert "Low confidence" in note and "42.0%" in note and "70%" in note


def test_visualize_draws_pseudo_colour_saliency_and_shares(ctx) -> None:
    seq = H.predict(ctx, EXAMPLE_VIEWS).predicted
    out = H.visualize(ctx, EXAMPLE_VIEWS, seq)
    assert math.isclose(sum(out["shares"]), 1.0, rel_tol=1e-5) and len(out["shares"]) == 6
    # one picture per panel: six 256-px cells (32-px inputs upscaled), three to a row
    assert out["saliency"].shape[2] == 3 and out["saliency"].shape[1] >= 3 * 256
    assert out["saliency"].shape[0] >= 2 * 256
    assert out["pseudo"].dtype == np.uint8 and out["pseudo"].shape[1] == out["saliency"].shape[1]
    assert out["saliency"].shape[0] > out["pseudo"].shape[0]  # the colour scale under the maps
    assert out["saliency_label"].endswith(H.WHOLE)
    plot = out["share"]  # the bar plot's data: one row per view, in upload order
    assert list(plot["view"]) == [f"view {k}" for k in range(1, 7)]
    assert list(plot["drop in log p"]) == out["effects"]
    assert "whole sequence" in out["effects_label"] and "left out" in out["effects_label"]
    with pytest.raises(gr.Error, match="press Predict first"):
        H.visualize(ctx, EXAMPLE_VIEWS, "")


def test_explain_one_token_gives_other_maps(ctx) -> None:
    out = H.predict(ctx, EXAMPLE_VIEWS[:2])
    choices = H.token_choices(out.best.tokens)
    one = H.explain(ctx, EXAMPLE_VIEWS[:2], out.predicted, choices[1])
    assert one["saliency"].shape[1] < 3 * 256 and "token 1." in one["saliency_label"]
    whole = H.visualize(ctx, EXAMPLE_VIEWS[:2], out.predicted)["saliency"]
    assert not np.array_equal(one["saliency"], whole) \
        or len(choices) == 2  # a one-token answer explains the same score
    with pytest.raises(gr.Error, match="not a step"):
        H.explain(ctx, EXAMPLE_VIEWS[:2], out.predicted, "7. flip")


def test_any_mode_and_size_can_be_predicted(ctx, tmp_path) -> None:
    files = [write(tmp_path / "a.tif", image_bytes("TIFF", "I;16", size=(300, 90))),
             write(tmp_path / "b.png", image_bytes("PNG", "P", size=(50, 50))),
             write(tmp_path / "c.webp", image_bytes("WEBP", "RGBA", size=(64, 80)))]
    assert H.predict(ctx, files).to_json()["views"] == 3


def test_edit_sequence_only_allows_vocabulary_tokens() -> None:
    s = H.edit_sequence(TOP, "replace", 2, "close:pinch")
    assert s == "reach:top close:pinch"
    assert H.edit_sequence(s, "insert before", 2, "flip") == "reach:top flip close:pinch"
    assert H.edit_sequence(s, "append", None, "fail") == "reach:top close:pinch fail"
    assert H.edit_sequence(s, "remove", 1, None) == "close:pinch"
    assert H.edit_sequence(s, "move down", 1, None) == "close:pinch reach:top"
    assert H.edit_sequence(s, "move up", 2, None) == "close:pinch reach:top"
    with pytest.raises(gr.Error, match="step 1 is already first; nothing moved"):
        H.edit_sequence(s, "move up", 1, None)
    with pytest.raises(gr.Error, match="step 2 is already last; nothing moved"):
        H.edit_sequence(s, "move down", 2, None)
    with pytest.raises(gr.Error, match="choose a token"):
        H.edit_sequence(s, "replace", 1, "<b>jump</b>")
    with pytest.raises(gr.Error, match="step 5 does not exist"):
        H.edit_sequence(s, "remove", 5, None)
    with pytest.raises(gr.Error, match="unknown token"):
        H.parse_tokens("reach:top grab")


def _save(ctx, who, corrected=TOP, views=EXAMPLE_VIEWS, note="", req=None):
    return H.save_correction(ctx, req, views, "reach:top close:pinch", corrected, who, note, 1)


def test_save_list_filter_undo_delete_review(ctx) -> None:
    with pytest.raises(gr.Error, match="fill in your name"):
        _save(ctx, "  ")
    a = _save(ctx, "ann", note="<script>x</script>")["id"]
    b = _save(ctx, "bob", corrected="reach:top slide:edge edge-grasp")["id"]
    assert _save(ctx, "ann", corrected="reach:top close:pinch")["message"].startswith(
        "ann accepted")
    rows = H.list_corrections(ctx)
    assert [r[0] for r in rows] == [b + 1, b, a]
    assert rows[-1][10] == "<script>x</script>"  # stored and shown verbatim, as text
    assert [r[0] for r in H.list_corrections(ctx, annotator="bob")] == [b]
    assert [r[0] for r in H.list_corrections(ctx, strategy="EDGE")] == [b]
    assert H.list_corrections(ctx, version="2") == []
    # the same six views were stored once although three corrections use them
    assert ctx.store.query("SELECT COUNT(*) FROM view_files")[0][0] == 6
    assert "Undid record 3" in H.undo(ctx, None, "ann")
    assert f"Undid record {b}" in H.undo(ctx, None, "bob")
    with pytest.raises(gr.Error, match="'bob' has no saved correction"):
        H.undo(ctx, None, "bob")
    H.review(ctx, None, "rev", a, "accepted")
    assert H.list_corrections(ctx, review="accepted")[0][0] == a
    with pytest.raises(gr.Error, match="there is no correction 99"):
        H.delete(ctx, None, "ann", 99)


def test_permissions_with_auth(tmp_path, weights) -> None:
    users = {"ann": User("ann", "pw"), "boss": User("boss", "pw", "admin")}
    ctx = AppContext.create(tmp_path / "d", weights, users=users)
    cid = _save(ctx, "typed-name-is-ignored", req=Req("ann"))["id"]
    assert H.list_corrections(ctx)[0][2] == "ann"
    with pytest.raises(gr.Error, match="not logged in"):
        _save(ctx, "ann", req=Req(None))
    with pytest.raises(gr.Error, match="cannot review your own"):
        H.review(ctx, Req("ann"), "", cid, "accepted")
    cid2 = _save(ctx, "", req=Req("boss"))["id"]
    with pytest.raises(gr.Error, match="only they or an admin"):
        H.delete(ctx, Req("ann"), "", cid2)
    H.delete(ctx, Req("boss"), "", cid)  # admins may delete anyone's
    for fn in (lambda: A.promote(ctx, Req("ann"), "", 1),
               lambda: A.rollback(ctx, Req("ann"), "", 1),
               lambda: A.retrain(ctx, Req("ann"), ""),
               lambda: A.import_session(ctx, Req("ann"), "", str(tmp_path))):
        with pytest.raises(gr.Error, match="ann is not an admin"):
            fn()


def test_export_writes_a_dataset_and_csv_inside_the_data_dir(ctx) -> None:
    _save(ctx, "ann", note="=HYPERLINK(1)")
    _save(ctx, "bob", corrected="reach:side close:power", views=EXAMPLE_VIEWS[:3])
    out = H.export(ctx, None, "ann", "all", H.filters())
    recs = read_manifest(out["folder"])
    assert [r.label for r in recs] == [TOP.split(), ["reach:side", "close:power"]]
    assert [len(r.views) for r in recs] == [6, 3]
    with open(out["files"][1], newline="", encoding="utf-8") as fh:
        table = list(csv.DictReader(fh))
    assert [t["annotator"] for t in table] == ["ann", "bob"]
    assert table[0]["note"] == "'=HYPERLINK(1)"  # no formula injection in spreadsheets
    only_bob = H.export(ctx, None, "ann", "bob", H.filters(annotator="bob"))
    assert len(read_manifest(only_bob["folder"])) == 1
    for bad in ("../escape", "/tmp/x", "a/b", "..", ""):
        with pytest.raises(gr.Error, match="export name"):
            H.export(ctx, None, "ann", bad, H.filters())
    assert str(ctx.store.data_dir) in out["folder"]


def test_bad_upload_stores_nothing(ctx, tmp_path) -> None:
    bad = write(tmp_path / "x.png", b"not an image")
    with pytest.raises(gr.Error, match="not an image"):
        H.save_correction(ctx, None, [EXAMPLE_VIEWS[0], bad], TOP, TOP, "ann", "", 1)
    assert ctx.store.query("SELECT COUNT(*) FROM corrections")[0][0] == 0
    assert ctx.store.query("SELECT COUNT(*) FROM view_files")[0][0] == 0


def test_session_queue_serves_least_confident_first(ctx, tiny_dataset) -> None:
    sid = A.import_session(ctx, None, "admin", str(tiny_dataset), "tiny")["id"]
    conf = sorted(r["confidence"] for r in ctx.store.query(
        "SELECT confidence FROM session_items WHERE session_id = ?", (sid,)))
    first = A.next_item(ctx, None, "ann", sid)
    got = ctx.store.query("SELECT confidence FROM session_items WHERE id = ?",
                          (first["item"],))[0][0]
    assert got == conf[0] and len(first["files"]) == 6 and first["progress"].startswith("0 of 8")
    other = A.next_item(ctx, None, "bob", sid)  # bob does not get the item ann holds
    assert other["item"] != first["item"]
    H.save_correction(ctx, None, first["files"], TOP, TOP, "ann", "", 1, first["item"])
    assert A.next_item(ctx, None, "ann", sid)["progress"].startswith("1 of 8")
    with pytest.raises(gr.Error, match="not a folder"):
        A.import_session(ctx, None, "admin", "/nonexistent/folder")
    with pytest.raises(gr.Error, match=rf"session {sid} already holds .* as 'tiny'; work in"):
        A.import_session(ctx, None, "admin", str(tiny_dataset), "tiny")  # its scenes twice
    again = A.import_session(ctx, None, "admin", str(tiny_dataset), "tiny, second pass")["id"]
    assert again != sid  # under another name it is a deliberate second session


def test_versions_promote_and_rollback(ctx, tmp_path) -> None:
    newer = make_checkpoint(ctx.store.data_dir / "models" / "v2.pt", seed=1)
    vid = ctx.registry.register(newer, parent=1, data={}, metrics={})
    before = ctx.registry.engine
    assert "version 2" in A.promote(ctx, None, "admin", vid)
    assert ctx.registry.engine is not before and ctx.registry.engine.version == 2
    assert H.predict(ctx, EXAMPLE_VIEWS[:1]).to_json()["model_version"] == 2
    with pytest.raises(gr.Error, match="earlier version"):
        A.rollback(ctx, None, "admin", 2)
    with pytest.raises(gr.Error, match="there is no model version 5"):  # not "use promote"
        A.rollback(ctx, None, "admin", 5)
    assert "version 1" in A.rollback(ctx, None, "admin", None)  # back to the parent
    broken = write(tmp_path / "broken.pt", b"garbage")
    bad = ctx.registry.register(broken, parent=1, data={}, metrics={})
    with pytest.raises(gr.Error, match="still version 1"):
        A.promote(ctx, None, "admin", bad)
    assert ctx.registry.engine.version == 1
    with pytest.raises(Exception, match="shipped"):
        ctx.registry.register(ctx.registry.shipped, parent=1, data={}, metrics={})


def test_a_promotion_by_another_process_is_seen_within_refresh_s(ctx) -> None:
    """Two registries on one data folder, as two app processes have: a promotion made by one
    is answered by the other once REFRESH_S has passed, without a database read per request
    before that."""
    from grasp_demo.app.versions import REFRESH_S, Registry

    now = [0.0]
    other = Registry(ctx.store, ctx.registry.shipped, clock=lambda: now[0])
    newer = make_checkpoint(ctx.store.data_dir / "models" / "v2.pt", seed=1)
    vid = ctx.registry.register(newer, parent=1, data={}, metrics={})
    other.refresh()
    A.promote(ctx, None, "admin", vid)  # in the first process: answering at once there
    assert ctx.registry.engine.version == vid and other.engine.version == 1
    now[0] = REFRESH_S / 2
    reads = []
    other.store = type("Counting", (), {"get_setting": lambda self, *a: reads.append(a)})()
    other.refresh()
    assert reads == [] and other.engine.version == 1  # looked a moment ago: no read
    other.store = ctx.store
    now[0] = REFRESH_S
    other.refresh()
    assert other.engine.version == vid


def test_an_app_that_warms_up_does_so_again_for_each_version_made_active(ctx,
                                                                          monkeypatch) -> None:
    warmed = []
    monkeypatch.setattr(ctx, "keep_warm", False)  # and back to what it was, after
    monkeypatch.setattr(ctx.retrainer, "warm_up", lambda n: warmed.append(
        ctx.registry.active_id()))
    newer = make_checkpoint(ctx.store.data_dir / "models" / "v2.pt", seed=1)
    vid = ctx.registry.register(newer, parent=1, data={}, metrics={})
    A.promote(ctx, None, "admin", vid)
    assert warmed == []  # started without the warm-up (--no-warm-up, tests): none later
    ctx.warm_up()
    A.rollback(ctx, None, "admin", None)
    A.promote(ctx, None, "admin", vid)
    assert warmed == [vid, 1, vid]  # at start, then each version made active


def test_missing_weights_give_a_clear_message(tmp_path) -> None:
    ctx = AppContext.create(tmp_path / "d", tmp_path / "no" / "grasp_net.pt")
    assert "version 1 cannot be loaded" in ctx.registry.load_error
    with pytest.raises(gr.Error, match="no model is loaded"):
        H.predict(ctx, EXAMPLE_VIEWS[:1])
    note = H.model_missing(ctx)  # the page's note, drawn with the page: says what to do
    assert note.startswith("**No model is loaded**") and "Install the weights" in note
    assert ctx.registry.load_error in note


def test_a_loaded_model_gives_no_missing_model_note(ctx) -> None:
    assert H.model_missing(ctx) is None


# --------------------------------------------------------------------------- binding


def _stored(ctx) -> list:
    return ctx.store.query("SELECT * FROM corrections ORDER BY id")


def test_predict_records_the_views_answer_probability_and_version(ctx) -> None:
    from grasp_demo.app import predictions as P
    from grasp_demo.app.store import sha256_bytes

    out = H.predict(ctx, EXAMPLE_VIEWS[:3])
    pid = out.prediction_id
    assert pid and out.to_json()["prediction_id"] == pid
    rec = P.lookup(ctx.store, pid)
    assert rec.views == [sha256_bytes(open(p, "rb").read()) for p in EXAMPLE_VIEWS[:3]]
    assert rec.sequence == out.to_json()["sequence"] and rec.model_version == 1
    assert math.isclose(rec.prob, out.to_json()["prob"])
    assert H.predict(ctx, EXAMPLE_VIEWS[:3]).prediction_id != pid  # one id per answer


def test_race_predict_edge_pick_side_save_is_refused(ctx) -> None:
    """The reported race: predict on example edge, pick example side, press Save."""
    edge, side = H.example_files(ctx, "edge"), H.example_files(ctx, "side")
    out = H.predict(ctx, edge)
    with pytest.raises(gr.Error, match="not the ones the answer was predicted on"):
        H.save_correction(ctx, None, side, out.predicted, out.predicted, "ann", "",
                          out.version, None, out.prediction_id)
    with pytest.raises(gr.Error, match="view\\(s\\) 1, 2"):  # says which views differ
        H.save_correction(ctx, None, side[:2] + edge[2:], out.predicted, out.predicted,
                          "ann", "", 1, None, out.prediction_id)
    with pytest.raises(gr.Error, match="6 view\\(s\\) against 5"):
        H.save_correction(ctx, None, side[:6], "", TOP, "ann", "", 1, None,
                          H.predict(ctx, side[:5]).prediction_id)
    assert _stored(ctx) == []


def test_a_bound_save_takes_answer_probability_and_version_from_the_server(ctx) -> None:
    out = H.predict(ctx, EXAMPLE_VIEWS)
    # a client that lies about the prediction and the version is not believed
    saved = H.save_correction(ctx, None, EXAMPLE_VIEWS, "fail", TOP, "ann", "", 99, None,
                              out.prediction_id)
    row = _stored(ctx)[0]
    assert row["predicted"] == out.predicted and row["model_version"] == 1
    assert math.isclose(row["predicted_prob"], out.to_json()["prob"])
    assert row["prediction_id"] == out.prediction_id
    listed = dict(zip(H.corrections.COLUMNS, H.list_corrections(ctx)[0]))
    assert listed["predicted_prob"] == round(out.to_json()["prob"], 4)
    # the same answer is saved once; an undo frees it
    with pytest.raises(gr.Error, match=f"already saved as record {saved['id']}"):
        H.save_correction(ctx, None, EXAMPLE_VIEWS, "", TOP, "ann", "", 1, None,
                          out.prediction_id)
    H.undo(ctx, None, "ann")
    H.save_correction(ctx, None, EXAMPLE_VIEWS, "", TOP, "ann", "", 1, None,
                      out.prediction_id)
    with pytest.raises(gr.Error, match="there is no prediction 'nope'"):
        H.save_correction(ctx, None, EXAMPLE_VIEWS, "", TOP, "ann", "", 1, None, "nope")
    assert len(_stored(ctx)) == 1


def test_an_unbound_save_still_works_without_a_probability(ctx) -> None:
    cid = _save(ctx, "ann")["id"]
    row = _stored(ctx)[0]
    assert row["id"] == cid and row["predicted_prob"] is None and row["prediction_id"] is None
    with pytest.raises(gr.Error, match="press Predict first"):
        H.save_correction(ctx, None, EXAMPLE_VIEWS, "", TOP, "ann", "", 1, None, "  ")


def test_race_next_accept_save_never_stores_the_previous_answer(ctx, tiny_dataset) -> None:
    """The reported queue race, as the page's events reach the server: Alt+N claims the next
    item, but Alt+A and Alt+S fire before its answer is in, carrying the previous answer (and,
    when Next has not returned yet, the previous views)."""
    sid = A.import_session(ctx, None, "admin", str(tiny_dataset), "tiny")["id"]
    first = A.next_item(ctx, None, "ann", sid)
    p1 = H.predict(ctx, first["files"])
    H.save_correction(ctx, None, first["files"], p1.predicted, p1.predicted, "ann", "",
                      1, first["item"], p1.prediction_id)
    second = A.next_item(ctx, None, "ann", sid)
    assert second["files"] != first["files"]
    stale = (p1.predicted, p1.predicted, "ann", "", 1)
    with pytest.raises(gr.Error, match="not the ones the answer was predicted on"):
        H.save_correction(ctx, None, second["files"], *stale, second["item"],
                          p1.prediction_id)
    with pytest.raises(gr.Error, match=f"not the views of work-queue item {second['item']}"):
        H.save_correction(ctx, None, first["files"], *stale, second["item"])
    with pytest.raises(gr.Error, match="already saved"):  # Save pressed twice (no item then)
        H.save_correction(ctx, None, first["files"], *stale, None, p1.prediction_id)
    with pytest.raises(gr.Error, match="no work-queue item 999"):
        H.save_correction(ctx, None, first["files"], *stale, 999)
    assert len(_stored(ctx)) == 1
    p2 = H.predict(ctx, second["files"])  # the answer for the second item arrives
    H.save_correction(ctx, None, second["files"], "", p2.predicted, "ann", "", 1,
                      second["item"], p2.prediction_id)
    rows = ctx.store.query("SELECT i.id, i.views, c.predicted FROM session_items i JOIN "
                           "corrections c ON c.id = i.correction_id ORDER BY c.id")
    assert [(r["id"], r["predicted"]) for r in rows] == [
        (first["item"], p1.predicted), (second["item"], p2.predicted)]


def test_bound_tells_the_page_when_to_arm_accept_and_save(ctx) -> None:
    out = H.predict(ctx, EXAMPLE_VIEWS[:2])
    assert H.bound(ctx, EXAMPLE_VIEWS[:2], out.prediction_id)
    assert not H.bound(ctx, EXAMPLE_VIEWS[1:3], out.prediction_id)
    assert not H.bound(ctx, EXAMPLE_VIEWS[:2], "")
    assert not H.bound(ctx, None, out.prediction_id)


def test_skip_releases_the_item_and_back_returns_to_it(ctx, tiny_dataset) -> None:
    sid = A.import_session(ctx, None, "admin", str(tiny_dataset), "tiny")["id"]
    first = A.next_item(ctx, None, "ann", sid)
    claimed = "SELECT claimed_by FROM session_items WHERE id = ?"
    assert ctx.store.query(claimed, (first["item"],))[0][0] == "ann"
    second = A.skip_item(ctx, None, "ann", sid, first["item"], first["trail"])
    assert second["item"] != first["item"] and second["progress"].startswith("0 of 8 done. Skip")
    assert ctx.store.query(claimed, (first["item"],))[0][0] is None  # bob may take it at once
    assert A.next_item(ctx, None, "bob", sid)["item"] == first["item"]
    # ann's skipped item is not served to her again while others are left
    third = A.next_item(ctx, None, "ann", sid, second["trail"])
    assert third["item"] not in (first["item"], second["item"])
    back = A.back_item(ctx, None, "ann", sid, third["item"], third["trail"])
    assert back["item"] == second["item"] and back["progress"].startswith("0 of 8 done. Back")
    assert ctx.store.query(claimed, (third["item"],))[0][0] is None
    with pytest.raises(gr.Error, match="bob is working on scene"):  # bob holds the first one
        A.back_item(ctx, None, "ann", sid, back["item"], back["trail"])
    with pytest.raises(gr.Error, match="no earlier item"):
        A.back_item(ctx, None, "ann", sid, None, None)


def test_progress_counts_a_save_and_back_replaces_the_record(ctx, tiny_dataset) -> None:
    sid = A.import_session(ctx, None, "admin", str(tiny_dataset), "tiny")["id"]
    first = A.next_item(ctx, None, "ann", sid)
    assert A.after_save(ctx, sid, first["trail"]) is None  # not saved yet
    H.save_correction(ctx, None, first["files"], TOP, TOP, "ann", "", 1, first["item"])
    line = A.after_save(ctx, sid, first["trail"])
    assert line["progress"] == "1 of 8 done. Saved as record 1; press Next item (Alt+N) for " \
                               "the next one."
    assert line["choices"] == [(f"{sid}: tiny (1 of 8 done)", sid)]  # the list is not stale
    second = A.next_item(ctx, None, "ann", sid, first["trail"])
    back = A.back_item(ctx, None, "ann", sid, second["item"], second["trail"])
    assert back["item"] == first["item"] and "your record 1; saving replaces it" in \
        back["progress"]
    H.save_correction(ctx, None, back["files"], TOP, "reach:top close:pinch", "ann", "", 1,
                      back["item"])
    rows = ctx.store.query("SELECT id, corrected FROM corrections")
    assert [tuple(r) for r in rows] == [(2, "reach:top close:pinch")]  # replaced, not doubled
    assert A.after_save(ctx, sid, back["trail"])["progress"].startswith("1 of 8 done. Saved "
                                                                        "as record 2")
    with pytest.raises(gr.Error, match="already done by ann"):
        H.save_correction(ctx, None, back["files"], TOP, TOP, "bob", "", 1, back["item"])


def test_corrections_show_their_zone_and_a_picked_record_its_views(ctx) -> None:
    H.save_correction(ctx, None, EXAMPLE_VIEWS[:3], TOP, TOP, "ann")
    row = H.list_corrections(ctx)[0]
    assert row[1].endswith(__import__("time").strftime("%Z"))
    views = R.record_views(ctx, None, "", row[0], check=False)  # what a row click shows
    stored = [ctx.store.view_path(s) for s in C.view_shas(ctx.store, row[0])]
    assert len(views) == len(stored) == 3
    for copy, original in zip(views, stored):  # checked copies, never the stored files
        assert ctx.store.data_dir not in Path(copy).parents
        assert Path(copy).read_bytes() == original.read_bytes()


def test_one_view_has_no_view_effects(ctx) -> None:
    seq = H.predict(ctx, EXAMPLE_VIEWS[:1]).predicted
    out = H.visualize(ctx, EXAMPLE_VIEWS[:1], seq)
    assert out["effects"] is None and out["effects_label"].startswith("One view")
    assert len(out["share"]) == 0


def test_retraining_progress_gives_a_fraction_and_the_time_left(ctx, monkeypatch) -> None:
    import time

    now = time.time()
    assert A._eta({"step": 10, "total": 110, "since": [now - 10, 0], "at": now}) == \
        pytest.approx(100.0, abs=0.5)  # 1 s a step so far, 100 steps left
    assert A._eta({"step": 0, "total": 110, "since": [now, 0], "at": now}) is None
    job = {"id": 3, "started_by": "boss", "state": "running", "message": "training",
           "result": {}, "progress": {"step": 0, "total": None, "epoch": 1, "epochs": 2}}
    monkeypatch.setattr(A, "job_row", lambda store, job_id=None: job)
    assert "starting the training process" in A.retrain_status(ctx)["line"]
    for state in ("cancelled", "failed"):  # ended before its first step was counted
        job["state"] = state
        o = A.retrain_status(ctx)
        assert o["line"] == f"Job 3 (boss): {state} · training" and o["bar"] is None
    job["state"] = "running"
    job["progress"] = {"step": 5, "total": 20, "loss": 0.5, "epoch": 1, "epochs": 2,
                       "since": [now - 4, 1], "at": now, "history": [[1, 0.9], [5, 0.5]]}
    o = A.retrain_status(ctx)
    assert o["bar"]["fraction"] == 0.25 and o["bar"]["eta_s"] == pytest.approx(15, abs=0.5)
    assert o["losses"] == [[1, 0.9], [5, 0.5]]
    from grasp_demo.app import wiring as W
    done = {"running": True, "bar": {"fraction": 1.0, "eta_s": 0.0}, "losses": []}
    monkeypatch.setattr(W.admin, "retrain_status", lambda ctx: done)  # steps done, still on
    assert "100 % of the training steps · now scoring the new model" in W._progress(ctx)[0]
    monkeypatch.undo()
    monkeypatch.setattr(A, "job_row", lambda store, job_id=None: job)
    job.update(state="succeeded", result={"version": 1})  # the version answering now
    assert "version 1 is answering now" in A.retrain_status(ctx)["line"]
    job.update(result={"version": 2})
    assert "promote it to use it" in A.retrain_status(ctx)["line"]


def test_with_no_job_yet_the_progress_draws_nothing(ctx) -> None:
    from grasp_demo.app.wiring import _progress

    o = A.retrain_status(ctx)
    assert o["state"] == "none" and o["bar"] is None and o["losses"] == []
    html, plot = _progress(ctx)  # what the timer's tick draws: no bar, the plot hidden
    assert html == "" and plot["visible"] is False


def test_corrections_table_widths_name_every_column() -> None:
    from grasp_demo.app.texts import TABLE_HEADERS, TABLE_WIDTHS

    assert list(TABLE_WIDTHS) == C.COLUMNS and set(TABLE_HEADERS) == set(C.COLUMNS)
    assert sum(TABLE_WIDTHS.values()) <= 1280 - 64  # fits the page at 1280 px, no side scroll


def test_a_queue_items_pictures_are_drawn_only_while_it_is_open(ctx, tiny_dataset) -> None:
    from grasp_demo.app import sessions as S

    sid = A.import_session(ctx, None, "admin", str(tiny_dataset), "tiny")["id"]
    first = A.next_item(ctx, None, "ann", sid)
    assert S.still_open(ctx.store, first["item"])  # shown and unsaved: its pictures are drawn
    second = A.skip_item(ctx, None, "ann", sid, first["item"], first["trail"])
    assert not S.still_open(ctx.store, first["item"])  # skipped: released, no pictures
    answer = H.predict(ctx, second["files"])
    H.save_correction(ctx, None, second["files"], answer.predicted, answer.predicted,
                      "ann", "", None, second["item"], answer.prediction_id)
    assert not S.still_open(ctx.store, second["item"])  # saved: no pictures
