"""A real browser (Playwright driving Debian's Chromium) on the running app.

Upload two views, predict, see the sequence and the saliency, correct a step, use the keyboard
shortcuts, save, and see the record in the table. Saves a screenshot (``APP_SCREENSHOT=path`` to
choose where, e.g. ``docs/app.png``; ``APP_WEIGHTS=weights/grasp_net.pt`` to show a real model
instead of the tiny random one); ``APP_RETRAIN_SCREENSHOT=path`` saves the retraining panel after a
job.
"""

from __future__ import annotations

import itertools
import json
import os
import re
import time

import pytest
from app_support import EXAMPLE_VIEWS, REPO, launch, make_checkpoint
from browser_support import browser_page, needs_chromium, one_chromium

from grasp_demo.app.front import WORKBENCH
from grasp_demo.app.promotion import LIKELIER_ROW

pytestmark = needs_chromium
_one_chromium = one_chromium  # the module's Chromium, stopped after its last test


def _value(page, elem_id: str) -> str:
    return page.locator(f"#{elem_id} textarea, #{elem_id} input").first.input_value()


def _pick(page, elem_id: str, option: str) -> None:
    page.locator(f"#{elem_id} input").first.click()
    page.get_by_role("option", name=option, exact=True).click()


def test_upload_predict_correct_save_in_a_real_browser(tmp_path, monkeypatch) -> None:
    from playwright.sync_api import expect

    from grasp_demo.app import handlers as H

    weights = os.environ.get("APP_WEIGHTS") or make_checkpoint(tmp_path / "w.pt")
    url, _ = launch("browser", tmp_path / "data", weights)
    shot = os.environ.get("APP_SCREENSHOT") or str(tmp_path / "app.png")
    loading, loaded, listed = [True], [], H.list_corrections

    def slow_first_listing(*args, **kwargs):  # the page's load event: it ends after Predict's
        if loading:
            loading.clear()
            time.sleep(3.0)
        out = listed(*args, **kwargs)
        loaded.append(True)
        return out

    monkeypatch.setattr(H, "list_corrections", slow_first_listing)
    with browser_page(1280, 900) as page:
        page.goto(f"{url}{WORKBENCH}?tab=queue")  # a load with work for the server: a tab to open
        # what only views or an answer fill is not drawn empty: not on the page until then
        expect(page.locator("#save-btn")).to_be_visible(timeout=15_000)  # the workspace is drawn
        for empty in ("#input-gallery", "#steps", "#alternatives", "#explain-tabs", "#result"):
            expect(page.locator(empty)).to_have_count(0)
        expect(page.locator("#item-col")).to_be_visible()  # the views' place, with its line
        # a refused Predict, pressed while the page still loads: the message is written where
        # the answer goes, and stays when the load ends; no "Error" pill covers the controls
        page.locator("#predict-btn").click()
        expect(page.locator("#headline")).to_contain_text("Predict failed: no views",
                                                          timeout=15_000)
        assert not loaded, "Predict was answered after the load; the race was not run"
        while not loaded:
            time.sleep(0.1)
        time.sleep(2.0)  # what follows the load event (a deep link's answer: none here) is done
        assert not page.locator("[data-testid=status-tracker] .error").first.is_visible()
        expect(page.locator(".toast-body")).to_have_count(0)  # no toast over the corner
        expect(page.locator("#headline")).to_contain_text("Predict failed")
        expect(page.locator("#next-btn")).to_be_visible()  # the load opened the queue's tab
        page.get_by_role("tab", name="Predict").click()

        # a refused upload says so in the answer's place at once, in no toast
        fake = tmp_path / "fake.png"
        fake.write_text("not an image")
        page.locator("#views input[type=file]").set_input_files([str(fake)])
        expect(page.locator("#headline")).to_contain_text(
            "Reading the views failed: fake.png: not an image", timeout=15_000)
        time.sleep(0.5)
        expect(page.locator(".toast-body")).to_have_count(0)
        page.locator("#views button[aria-label=Clear]").click()
        expect(page.locator("#views tr")).to_have_count(0, timeout=15_000)

        page.locator("#annotator textarea, #annotator input").first.fill("alice")
        page.locator("#views input[type=file]").set_input_files(EXAMPLE_VIEWS[:2])
        expect(page.locator("#views tr")).to_have_count(2, timeout=15_000)
        expect(page.locator("#input-gallery img")).to_have_count(2, timeout=15_000)
        expect(page.locator("#input-gallery")).to_contain_text("view 1 · 128×128")
        page.locator("#predict-btn").click()
        expect(page.locator("#saliency img")).to_be_visible(timeout=30_000)
        assert page.locator("#saliency img").get_attribute("alt")  # not empty
        expect(page.locator("#info")).to_contain_text("model version 1")
        expect(page.locator("#steps")).to_contain_text("<eos>")
        predicted = _value(page, "predicted")
        assert predicted and _value(page, "corrected") == predicted
        prob = page.locator("#alternatives").get_by_role("gridcell").nth(3).inner_text()
        expect(page.locator("#headline .answer-prob")).to_have_text(prob)  # the headline
        first = predicted.split()[0]
        page.locator("#steps").get_by_role("gridcell", name=first, exact=True).first.click()
        expect(page.locator("#explain-token input")).to_have_value(f"1. {first}",
                                                                  timeout=15_000)
        page.locator("#explain-tabs").get_by_role("tab", name="View effects").click()
        expect(page.locator("#share")).to_contain_text(f"Drop in log p({first})",
                                                       timeout=15_000)
        expect(page.locator("#share canvas, #share svg").first).to_be_visible()

        new_first = "flip" if not predicted.startswith("flip") else "fail"
        _pick(page, "edit-token", new_first)
        status = page.locator("#status textarea, #status input").first
        page.locator("#edit-step input").fill("9")  # no such step: refused, in Status
        page.locator("#edit-btn").click()
        expect(status).to_have_value(re.compile(r"^Not done: "), timeout=10_000)
        page.locator("#edit-step input").fill("0")  # refused before the edit runs: inline too
        page.locator("#edit-btn").click()
        expect(status).to_have_value(
            "Not done: Step: 0 is out of range; give a number 1 or more", timeout=10_000)
        expect(page.locator(".toast-body")).to_have_count(0)
        page.locator("#edit-step input").fill("1")
        page.locator("#edit-btn").click()
        expect(page.locator("#corrected textarea, #corrected input").first).to_have_value(
            " ".join([new_first, *predicted.split()[1:]]), timeout=10_000)
        expect(status).to_have_value("", timeout=10_000)  # the refusal went with the success
        page.keyboard.press("Alt+a")  # shortcut: accept the prediction as right
        expect(page.locator("#corrected textarea, #corrected input").first).to_have_value(
            predicted, timeout=10_000)
        page.locator("#edit-btn").click()  # correct step 1 again
        corrected = " ".join([new_first, *predicted.split()[1:]])
        expect(page.locator("#corrected textarea, #corrected input").first).to_have_value(
            corrected, timeout=10_000)
        expect(page.locator("#corrected-hint")).to_contain_text(
            "none of the seven strategies")  # flip or fail first is no strategy
        page.locator("#note textarea").fill("<b>not bold</b>")
        page.keyboard.press("Alt+s")  # shortcut: save
        expect(page.locator("#status textarea, #status input").first).to_have_value(
            re.compile(r"^alice saved a correction as record 1\. .*none of the seven"),
            timeout=15_000)
        page.keyboard.press("Alt+4")  # a whole strategy from the keyboard
        expect(page.locator("#corrected textarea, #corrected input").first).to_have_value(
            "reach:top slide:edge edge-grasp", timeout=10_000)
        expect(page.locator("#corrected-hint")).to_contain_text("EDGE")
        page.get_by_role("tab", name="Corrections").click()
        assert "tab=corrections" in page.url  # the open tab is kept in the address
        table = page.locator("#corrections")
        expect(table.get_by_role("gridcell", name="alice")).to_have_count(1, timeout=10_000)
        expect(table).to_contain_text(corrected)
        expect(table).to_contain_text("<b>not bold</b>")  # the note is text, not HTML
        expect(table).to_contain_text("accepted as is")  # headers in words
        assert table.locator("b").count() == 0
        page.locator("#record-id input").fill("999")  # refused in the tab's line, no toast
        page.locator("#history-btn").click()
        expect(_field(page, "table-status")).to_have_value(
            "Not done: record 999 has no history: no such record was ever saved",
            timeout=10_000)
        expect(page.locator(".toast-body")).to_have_count(0)
        table.get_by_role("gridcell", name="alice").click()  # a row picks its record
        expect(page.locator("#record-id input")).to_have_value("1", timeout=10_000)
        expect(page.locator("#record-views img")).to_have_count(2, timeout=10_000)
        page.locator("#f-version input").fill("abc")  # a bad filter, met as the tab opens
        page.get_by_role("tab", name="Predict").click()
        page.get_by_role("tab", name="Corrections").click()
        expect(_field(page, "table-status")).to_have_value(re.compile(
            r"^Not listed: the filter's model version 'abc' is not a whole number"),
            timeout=10_000)
        expect(page.locator(".toast-body")).to_have_count(0)
        page.locator("#f-version input").fill("")
        page.get_by_role("tab", name="Predict").click()
        time.sleep(0.5)  # let the plot finish drawing before the screenshot
        page.screenshot(path=shot, full_page=True)
        page.locator("#example-top").click()  # one click loads an example set
        expect(page.locator("#views tr")).to_have_count(6, timeout=15_000)
    assert os.path.getsize(shot) > 10_000


def test_work_queue_without_the_mouse(tmp_path, tiny_dataset) -> None:
    """An imported session: Alt+N loads the least-confident item pre-filled, Alt+A, Alt+S, Alt+N;
    Alt+K skips (the claim is released), Alt+B goes back; the counts follow every save."""
    from playwright.sync_api import expect

    from grasp_demo.app import admin as A

    url, demo = launch("queue", tmp_path / "data", make_checkpoint(tmp_path / "w.pt"))
    ctx = demo.grasp_ctx
    sid = A.import_session(ctx, None, "admin", str(tiny_dataset), "tiny")["id"]
    progress = "#progress textarea, #progress input"
    claimed = "SELECT claimed_by FROM session_items WHERE id = ?"
    with browser_page(1024, 768) as page:  # a laptop
        page.goto(url + WORKBENCH)
        page.locator("#annotator textarea, #annotator input").first.fill("quinn")
        page.get_by_role("tab", name="Work queue").click()
        # a failed import: its message stays in Progress; no pill covers the session list
        page.get_by_text("Admin: import a dataset folder as a session").click()
        _field(page, "import-folder").fill("/no/such/folder")
        page.locator("#import-btn").click()
        expect(page.locator(progress).first).to_have_value(
            re.compile(r"^Not imported: '/no/such/folder' is not a folder"), timeout=15_000)
        time.sleep(0.5)
        pill = page.locator("#session [data-testid=status-tracker] .error")
        assert not pill.first.is_visible()
        expect(page.locator("#session input")).not_to_have_value("Error")
        _pick(page, "session", f"{sid}: tiny (0 of 8 done)")  # clickable at once
        expect(page.locator(progress).first).to_have_value(re.compile(r"^Not imported"))
        page.keyboard.press("Alt+n")
        expect(page.locator(progress).first).to_have_value(
            re.compile(r"^0 of 8 done\. Now: scene s\d+"), timeout=15_000)
        expect(page.locator("#views tr")).to_have_count(6, timeout=15_000)
        expect(page.locator("#predicted textarea, #predicted input").first).not_to_have_value(
            "", timeout=20_000)
        expect(page.locator("#save-btn")).to_be_enabled(timeout=10_000)  # armed: answer in
        for btn, key in (("next-btn", "N"), ("skip-btn", "K"), ("back-btn", "B"),
                         ("accept-btn", "A"), ("save-btn", "S"), ("predict-btn", "P"),
                         ("strategy-EDGE", "4")):
            expect(page.locator(f"#{btn}")).to_contain_text(f"(Alt+{key})")
        first = _scene(page)
        page.keyboard.press("Alt+a")
        note = page.locator("#note textarea")
        note.fill("the first item's note")
        page.keyboard.press("Alt+s")
        expect(page.locator("#status textarea, #status input").first).to_have_value(
            re.compile(r"^quinn accepted the prediction as record 1\."), timeout=15_000)
        expect(page.locator(progress).first).to_have_value(  # counted at once
            re.compile(r"^1 of 8 done\. Saved as record 1"), timeout=15_000)
        expect(page.locator("#session input")).to_have_value(f"{sid}: tiny (1 of 8 done)")
        expect(note).to_have_value("")  # the note went with its record
        assert ctx.store.query("SELECT note FROM corrections WHERE id = 1")[0][0] == \
            "the first item's note"
        page.locator("#undo-btn").click()  # the item just saved is open again, and bound
        expect(page.locator("#status textarea, #status input").first).to_have_value(
            re.compile(r"^Undid record 1 .*Its work-queue item is open again"), timeout=15_000)
        expect(page.locator(progress).first).to_have_value(
            "0 of 8 done. Record 1 undone; this item is open again: Save (Alt+S) saves it anew.",
            timeout=15_000)
        page.keyboard.press("Alt+s")
        expect(page.locator(progress).first).to_have_value(
            re.compile(r"^1 of 8 done\. Saved as record 2"), timeout=15_000)
        saved = ctx.store.query("SELECT i.scene_id FROM session_items i JOIN corrections c "
                                "ON c.id = i.correction_id WHERE c.id = 2")
        assert [r["scene_id"] for r in saved] == [first]  # the same item, done once
        page.keyboard.press("Alt+n")
        expect(page.locator(progress).first).to_have_value(re.compile(r"^1 of 8 done\. Now"),
                                                           timeout=15_000)
        expect(page.locator("#save-btn")).to_be_enabled(timeout=20_000)
        second = _scene(page)
        note.fill("a note for the item about to be skipped")
        page.keyboard.press("Alt+k")  # skip: another item, and the claim is released
        expect(page.locator(progress).first).to_have_value(
            re.compile(r"^1 of 8 done\. Skipped; now: scene"), timeout=15_000)
        expect(note).to_have_value("")  # a new item starts without the last one's note
        assert _scene(page) != second
        skipped = ctx.store.query("SELECT id FROM session_items WHERE scene_id = ?",
                                  (second,))[0][0]
        assert ctx.store.query(claimed, (skipped,))[0][0] is None
        expect(page.locator("#save-btn")).to_be_enabled(timeout=20_000)
        page.keyboard.press("Alt+b")  # back to the skipped one
        expect(page.locator(progress).first).to_have_value(
            re.compile(rf"^1 of 8 done\. Back: scene {second}"), timeout=15_000)
        expect(page.locator("#save-btn")).to_be_enabled(timeout=20_000)
    done = ctx.store.query("SELECT done_by FROM session_items WHERE done IS NOT NULL")
    assert [r["done_by"] for r in done] == ["quinn"]


def _scene(page) -> str:
    return re.search(r"scene (\S+?)[;.]", _field(page, "progress").input_value()).group(1)


SHIPPED = REPO / "weights" / "grasp_net.pt"
FIELD = "#{} textarea, #{} input"


def _field(page, elem_id: str):
    return page.locator(FIELD.format(elem_id, elem_id)).first


def _bound_records(ctx) -> list[dict]:
    """Every stored record, checked: it names a prediction made on exactly its stored views, its
    predicted sequence is that prediction's, and it is what the model answers on those views."""
    from grasp_demo.app import corrections as C
    from grasp_demo.app import handlers as H
    from grasp_demo.app import predictions as P

    out = []
    for r in ctx.store.query("SELECT * FROM corrections ORDER BY id"):
        shas = C.view_shas(ctx.store, r["id"])
        assert r["prediction_id"], f"record {r['id']} was saved without its prediction id"
        rec = P.lookup(ctx.store, r["prediction_id"])
        assert rec.views == shas and rec.sequence == r["predicted"].split(), dict(r)
        again = H.predict(ctx, [str(ctx.store.view_path(s)) for s in shas], 3, 3)
        assert again.predicted == r["predicted"], (dict(r), again.predicted)
        if r["session_item"] is not None:
            item = ctx.store.query("SELECT views FROM session_items WHERE id = ?",
                                   (r["session_item"],))[0]
            assert json.loads(item["views"]) == shas, dict(r)
        out.append(dict(r))
    return out


@pytest.mark.skipif(not SHIPPED.is_file(), reason="the shipped weights are not installed")
def test_race_example_edge_then_side_then_save(tmp_path) -> None:
    """Predict on example edge, pick example side, press Save: the side views are never stored
    with the edge answer (the shipped model answers the two differently)."""
    from playwright.sync_api import expect

    from grasp_demo.app import handlers as H

    url, demo = launch("race-example", tmp_path / "data", SHIPPED)
    ctx = demo.grasp_ctx
    answer = {n: H.predict(ctx, H.example_files(ctx, n)).predicted for n in ("edge", "side")}
    assert answer["edge"] != answer["side"]
    count = "SELECT COUNT(*) FROM corrections"
    with browser_page(1280, 900) as page:
        page.goto(url + WORKBENCH)
        _field(page, "annotator").fill("rita")
        save, accept = page.locator("#save-btn"), page.locator("#accept-btn")
        expect(save).to_be_disabled(timeout=15_000)  # no answer yet
        page.locator("#example-edge").click()
        expect(page.locator("#views tr")).to_have_count(6, timeout=15_000)
        page.locator("#predict-btn").click()
        expect(_field(page, "predicted")).to_have_value(answer["edge"], timeout=20_000)
        expect(save).to_be_enabled(timeout=10_000)
        page.locator("#example-side").click()
        page.keyboard.press("Alt+s")  # at once, as the annotator did
        expect(save).to_be_disabled(timeout=2_000)
        expect(accept).to_be_disabled()
        expect(_field(page, "predicted")).to_have_value("", timeout=5_000)
        expect(page.locator("#info")).to_contain_text("The views changed")
        page.keyboard.press("Alt+a")
        page.keyboard.press("Alt+s")
        time.sleep(1.0)
        assert ctx.store.query(count)[0][0] == 0
        assert _field(page, "status").input_value() == ""

        # the race in flight: Predict on edge, and side picked before the answer is in
        page.locator("#example-edge").click()
        expect(page.locator("#views tr")).to_have_count(6, timeout=15_000)
        page.locator("#predict-btn").click()
        page.locator("#example-side").click()
        time.sleep(1.5)  # the edge answer has come back by now, for views no longer shown
        page.keyboard.press("Alt+s")
        time.sleep(1.0)
        assert ctx.store.query(count)[0][0] == 0 or _bound_records(ctx)

        # the honest path still works: predict on side, save, and the record is side's
        expect(page.locator("#views tr")).to_have_count(6, timeout=15_000)
        page.locator("#predict-btn").click()
        expect(_field(page, "predicted")).to_have_value(answer["side"], timeout=20_000)
        expect(save).to_be_enabled(timeout=10_000)
        page.keyboard.press("Alt+s")
        expect(_field(page, "status")).to_have_value(
            re.compile(r"^rita accepted the prediction as record \d+\.$"), timeout=15_000)
    records = _bound_records(ctx)
    assert [r["predicted"] for r in records] == [answer["side"]]


@pytest.mark.skipif(not SHIPPED.is_file(), reason="the shipped weights are not installed")
def test_race_queue_next_accept_save_in_quick_succession(tmp_path, tiny_dataset) -> None:
    """Alt+N, Alt+A, Alt+S in quick succession, item after item, half the answers late: no
    record pairs the previous item's answer with the next item's views.

    The keys are 250 ms apart, or 1.5 times the time an answer takes to arrive on this machine
    if that is longer (the slower of two items saved first), so that the prompt
    answers arrive between Alt+N and Alt+A and can be saved, and the late ones arrive only after
    Alt+S."""
    from playwright.sync_api import expect

    from grasp_demo.app import admin as A

    url, demo = launch("race-queue", tmp_path / "data", SHIPPED)
    ctx = demo.grasp_ctx
    sid = A.import_session(ctx, None, "admin", str(tiny_dataset), "tiny")["id"]
    answers = {r["predicted"] for r in ctx.store.query("SELECT predicted FROM session_items")}
    assert len(answers) > 1  # else a swapped answer could not be told from the right one
    engine = ctx.registry.engine
    answer_now = engine.predict
    with browser_page(1024, 768) as page:
        page.goto(url + WORKBENCH)
        _field(page, "annotator").fill("quinn")
        page.get_by_role("tab", name="Work queue").click()
        _pick(page, "session", f"{sid}: tiny (0 of 8 done)")
        took = []
        for k in (1, 2):  # two items at the pace of this machine (it varies from item to item)
            t0 = time.perf_counter()
            page.keyboard.press("Alt+n")
            expect(page.locator("#save-btn")).to_be_enabled(timeout=30_000)
            took.append(time.perf_counter() - t0)
            page.keyboard.press("Alt+a")
            page.keyboard.press("Alt+s")
            expect(_field(page, "status")).to_have_value(
                re.compile(rf"^quinn accepted the prediction as record {k}\."), timeout=15_000)
        gap = max(0.25, 1.5 * max(took))
        # Every other answer now takes 3 gaps more (as on a busy server): it arrives after the
        # Alt+A and Alt+S that follow 1 and 2 gaps after Alt+N; the others arrive before them.
        delays = itertools.cycle([0.0, 3 * gap])
        engine.predict = lambda *a, **k: (time.sleep(next(delays)), answer_now(*a, **k))[1]
        for _ in range(3):  # prompt, late, prompt
            for key in ("Alt+n", "Alt+a", "Alt+s"):
                page.keyboard.press(key)
                time.sleep(gap)
        time.sleep(2 * gap)  # the last saves land
    engine.predict = answer_now
    records = _bound_records(ctx)
    assert len(records) >= 3, f"the guard let no prompt save through ({gap:.2f} s apart)"
    items = [r["session_item"] for r in records]
    assert len(set(items)) == len(items)  # no item saved twice


def _login(page, url: str, name: str, password: str) -> None:
    page.goto(url + WORKBENCH)
    page.get_by_label("username").fill(name)
    page.get_by_label("password").fill(password)
    page.get_by_role("button", name="Login").click()


def test_with_logins_an_annotator_sees_no_admin_controls(tmp_path) -> None:
    from playwright.sync_api import expect

    from grasp_demo.app.auth import User

    users = {"boss": User("boss", "boss-pw", "admin"), "ann": User("ann", "ann-pw", "annotator")}
    url, _ = launch("roles", tmp_path / "data", make_checkpoint(tmp_path / "w.pt"), users)
    admin_only = ("#retrain-btn", "#promote-btn", "#rollback-btn", "#delete-btn",
                  "#import-panel", "#cancel-btn")
    with browser_page(1280, 900) as page:
        _login(page, url, "ann", "ann-pw")
        expect(page.locator("#who")).to_contain_text("Logged in as ann (annotator)",
                                                     timeout=20_000)
        expect(page.locator("#logout-btn")).to_be_visible()
        expect(page.locator("#annotator")).to_be_hidden()
        for tab in ("Work queue", "Corrections", "Retraining and versions"):
            page.get_by_role("tab", name=tab).click()
            for sel in admin_only:
                expect(page.locator(sel)).to_have_count(0)
        expect(page.locator("#versions")).to_be_visible()  # reading is for everyone
        page.locator("#logout-btn").click()
        expect(page.get_by_role("button", name="Login")).to_be_visible(timeout=15_000)

        _login(page, url, "boss", "boss-pw")
        expect(page.locator("#who")).to_contain_text("Logged in as boss (admin)",
                                                     timeout=20_000)
        page.get_by_role("tab", name="Retraining and versions").click()
        expect(page.locator("#retrain-btn")).to_be_visible()
        expect(page.locator("#promote-btn")).to_be_visible()


def test_phone_deep_link_opens_an_example_with_its_answer_first(tmp_path, tiny_dataset) -> None:
    """?example=edge opens that example with its answer; at 390 px the answer comes before
    the inputs; ?tab= opens a tab; in the work queue Next / Skip / Back stay on the screen
    beside Save."""
    from playwright.sync_api import expect

    from grasp_demo.app import admin as A

    weights = os.environ.get("APP_WEIGHTS") or make_checkpoint(tmp_path / "w.pt")
    url, demo = launch("phone", tmp_path / "data", weights)
    sid = A.import_session(demo.grasp_ctx, None, "admin", str(tiny_dataset), "tiny")["id"]
    shot = os.environ.get("APP_SCREENSHOT_PHONE") or str(tmp_path / "app_phone.png")
    with browser_page(390, 844) as page:
        joins = []  # the events the page sends to the queue
        page.on("request", lambda r: joins.append(r.url) if "/queue/join" in r.url else None)
        page.goto(url + WORKBENCH)  # a plain load: nothing for the server to do, so no queue call
        expect(page.locator("#save-btn")).to_be_attached(timeout=30_000)
        page.wait_for_timeout(2000)
        assert joins == [], joins
        # what the server knows now, not what it knew when it built the page (the session was
        # imported after the server started): listed when its tab is opened
        page.get_by_role("tab", name="Work queue").click()
        page.locator("#session input").first.click()
        expect(page.get_by_role("option", name=f"{sid}: tiny (0 of 8 done)",
                                exact=True)).to_be_visible(timeout=20_000)
        page.keyboard.press("Escape")
        page.goto(f"{url}{WORKBENCH}?example=edge")
        expect(page.locator("#headline .has-answer")).to_be_visible(timeout=30_000)
        assert len(joins) > 1, joins  # the load, then the example's answer
        expect(page.locator("#views tr")).to_have_count(6)
        expect(page.locator("#save-btn")).to_be_enabled(timeout=10_000)
        answer = page.locator("#headline").bounding_box()
        inputs = page.locator("#views").bounding_box()
        assert answer["y"] < inputs["y"] and answer["y"] < 844  # on the first screen
        page_width = page.evaluate("document.documentElement.scrollWidth")
        assert page_width <= 390  # nothing wider than the phone
        page.locator("#saliency").scroll_into_view_if_needed()  # a lazy image: loads in view
        expect(page.locator("#saliency img")).to_be_visible(timeout=30_000)
        _scroll_through(page)
        page.screenshot(path=shot, full_page=True)
        page.goto(f"{url}{WORKBENCH}?tab=corrections")
        expect(page.locator("#corrections")).to_be_visible(timeout=20_000)
        expect(page.locator("#workspace")).to_be_hidden()
        expect(page.locator("#next-btn")).to_be_hidden()  # the queue's bar is the queue's

        page.goto(f"{url}{WORKBENCH}?tab=queue")
        _field(page, "annotator").fill("pat")
        _pick(page, "session", f"{sid}: tiny (0 of 8 done)")
        page.locator("#next-btn").click()
        save = page.locator("#save-btn")
        expect(save).to_be_enabled(timeout=30_000)
        save.scroll_into_view_if_needed()
        boxes = {b: page.locator(f"#{b}-btn").bounding_box() for b in ("save", "next", "skip",
                                                                      "back")}
        assert all(0 <= b["y"] and b["y"] + b["height"] <= 844 for b in boxes.values()), boxes
        assert boxes["save"]["y"] + boxes["save"]["height"] <= boxes["next"]["y"], boxes
        shown = _value(page, "progress")
        page.locator("#skip-btn").click()  # the bar at the foot of the screen works
        expect(_field(page, "progress")).not_to_have_value(shown, timeout=30_000)
    assert os.path.getsize(shot) > 10_000


def _scroll_through(page) -> None:
    """Scroll down the page and back, so lazily loaded images are in a full-page screenshot."""
    height = page.evaluate("document.body.scrollHeight")
    for y in range(0, height, 600):
        page.evaluate(f"window.scrollTo(0, {y})")
        time.sleep(0.15)
    page.evaluate("window.scrollTo(0, 0)")
    time.sleep(0.5)


@pytest.mark.skipif(not SHIPPED.is_file(), reason="the shipped weights are not installed")
def test_a_keyboard_annotator_corrects_every_item_without_a_mismatch(tmp_path,
                                                                     tiny_dataset) -> None:
    """benchmarks/bench_queue_keys.py's scripted annotator: Alt+N, Alt+<strategy>, Alt+S for
    each item at 1280x800; every record bound to its own views and its item's label (the
    seconds per item are the benchmark's to report, not a test's)."""
    import sys

    from grasp_demo.app import admin as A
    from grasp_demo.data.dataset_io import read_manifest

    sys.path.insert(0, str(REPO / "benchmarks"))
    from bench_queue_keys import annotate, mismatches

    labels = {r.id: list(r.label) for r in read_manifest(tiny_dataset)}
    url, demo = launch("keys", tmp_path / "data", SHIPPED)
    ctx = demo.grasp_ctx
    sid = A.import_session(ctx, None, "admin", str(tiny_dataset), "tiny")["id"]
    with browser_page(1280, 800) as page:
        page.goto(f"{url}{WORKBENCH}?tab=queue")
        _field(page, "annotator").fill("kim")
        _pick(page, "session", f"{sid}: tiny (0 of 8 done)")
        for btn in ("#next-btn", "#save-btn", "#accept-btn", "#strategy-FAIL"):
            box = page.locator(btn).bounding_box()  # all on the first screen
            assert box and box["y"] + box["height"] <= 800, btn
        times = annotate(page, labels, 8)
    assert len(times) == 8 and mismatches(ctx, labels) == []
    assert ctx.store.query("SELECT COUNT(*) FROM corrections")[0][0] == 8


def test_retraining_from_the_page_shows_a_bar_a_loss_plot_and_the_promotion(tmp_path) -> None:
    """An admin starts a tiny job from the form (every field reaches its parameter): the bar,
    the loss plot, the comparison with its set sizes, version 1 as the reference, and after a
    promote the status line says the new version answers."""
    from playwright.sync_api import expect

    from grasp_demo.app import handlers as H

    url, demo = launch("retrain", tmp_path / "data", make_checkpoint(tmp_path / "w.pt"))
    ctx = demo.grasp_ctx
    for k, seq in enumerate(["reach:top close:power", "reach:side close:power",
                             "reach:top close:pinch"]):
        H.save_correction(ctx, None, EXAMPLE_VIEWS[k:k + 3], "reach:top fail", seq, "ann", "", 1)
    line = "#retrain-status textarea, #retrain-status input"
    with browser_page(1280, 900) as page:
        page.goto(url + WORKBENCH)  # a plain load: the tab lists the versions when it is opened
        page.get_by_role("tab", name="Retraining and versions").click()
        _field(page, "annotator").fill("admin")
        expect(page.locator("#versions")).to_contain_text("(the reference)",
                                                          timeout=20_000)
        page.locator("#rt-epochs input").fill("1")
        page.locator("#rt-generated input").fill("6")
        page.locator("#rt-lr input").fill("0.001")
        page.locator("#retrain-btn").click()
        expect(page.locator(line).first).to_have_value(re.compile(r"^Job 1 \(admin\)"),
                                                       timeout=20_000)
        page.locator("#retrain-btn").click()  # a second job is refused, in a line of its own
        msg = _field(page, "retrain-msg")
        expect(msg).to_have_value(re.compile(r"^Not started: .*job 1 is still running"),
                                  timeout=20_000)
        time.sleep(2.5)  # the status timer (1 s) rewrites the status line, not this one
        expect(msg).to_have_value(re.compile(r"^Not started: .*job 1 is still running"))
        expect(page.locator("#retrain-bar [role=progressbar]")).to_be_visible(
            timeout=120_000)
        expect(page.locator("#loss-plot")).to_be_visible(timeout=60_000)
        expect(page.locator(line).first).to_have_value(
            re.compile(r"succeeded.*version 2 is not answering.*promote it"),
            timeout=180_000)
        expect(page.locator("#retrain-bar")).to_contain_text("100 % of the training steps")
        expect(page.locator("#comparison")).to_contain_text("regression")
        expect(page.locator("#comparison").get_by_role("gridcell", name="40",
                                                       exact=True)).to_have_count(1)
        expect(page.locator("#comparison")).to_contain_text(LIKELIER_ROW)
        if os.environ.get("APP_RETRAIN_SCREENSHOT"):  # the panel after a job, to look at
            page.locator("#comparison").scroll_into_view_if_needed()
            page.screenshot(path=os.environ["APP_RETRAIN_SCREENSHOT"], full_page=True)
        page.locator("#version-number input").fill("2")
        page.locator("#promote-anyway input").check()
        page.locator("#promote-btn").click()
        expect(_field(page, "version-status")).to_have_value(
            "Model version 2 (retrain) is now answering.", timeout=20_000)
        expect(page.locator(line).first).to_have_value(
            re.compile(r"version 2 is answering now$"), timeout=20_000)
    assert ctx.registry.active_id() == 2
