"""A real browser (Playwright driving Debian's Chromium) on the running app.

Upload two views, predict, see the sequence and the saliency, correct a step, use the keyboard
shortcuts, save, and see the record in the table. Saves a screenshot (``APP_SCREENSHOT=path`` to
choose where, e.g. ``docs/app.png``; ``APP_WEIGHTS=weights/grasp_net.pt`` to show a real model
instead of the tiny random one).
"""

from __future__ import annotations

import os
import re
import shutil
import time

import pytest
from app_support import EXAMPLE_VIEWS, launch, make_checkpoint

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
        "--disable-background-networking", "--disable-component-update", "--disable-sync"]

pytestmark = pytest.mark.skipif(not os.path.exists(CHROMIUM),
                                reason="Debian's chromium is not installed (.ci/run installs it)")


def _value(page, elem_id: str) -> str:
    return page.locator(f"#{elem_id} textarea, #{elem_id} input").first.input_value()


def _pick(page, elem_id: str, option: str) -> None:
    page.locator(f"#{elem_id} input").first.click()
    page.get_by_role("option", name=option, exact=True).click()


def test_upload_predict_correct_save_in_a_real_browser(tmp_path) -> None:
    from playwright.sync_api import expect, sync_playwright

    weights = os.environ.get("APP_WEIGHTS") or make_checkpoint(tmp_path / "w.pt")
    url, _ = launch("browser", tmp_path / "data", weights)
    shot = os.environ.get("APP_SCREENSHOT") or str(tmp_path / "app.png")
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=ARGS)
        try:
            page = browser.new_page(viewport={"width": 1280, "height": 900})
            page.goto(url)
            page.locator("#annotator textarea, #annotator input").first.fill("alice")
            page.locator("#views input[type=file]").set_input_files(EXAMPLE_VIEWS[:2])
            expect(page.locator("#views tr")).to_have_count(2, timeout=15_000)
            expect(page.locator("#input-gallery img")).to_have_count(2, timeout=15_000)
            page.locator("#predict-btn").click()
            expect(page.locator("#saliency img")).to_be_visible(timeout=30_000)
            expect(page.locator("#share img, #share svg").first).to_be_visible(timeout=10_000)
            expect(page.locator("#info")).to_contain_text("model version 1")
            expect(page.locator("#steps")).to_contain_text("<eos>")
            predicted = _value(page, "predicted")
            assert predicted and _value(page, "corrected") == predicted
            first = predicted.split()[0]
            page.locator("#steps").get_by_role("gridcell", name=first, exact=True).first.click()
            expect(page.locator("#explain-token input")).to_have_value(f"1. {first}",
                                                                      timeout=15_000)

            new_first = "flip" if not predicted.startswith("flip") else "fail"
            _pick(page, "edit-token", new_first)
            page.locator("#edit-btn").click()
            expect(page.locator("#corrected textarea, #corrected input").first).to_have_value(
                " ".join([new_first, *predicted.split()[1:]]), timeout=10_000)
            page.keyboard.press("Alt+a")  # shortcut: accept the prediction as right
            expect(page.locator("#corrected textarea, #corrected input").first).to_have_value(
                predicted, timeout=10_000)
            page.locator("#edit-btn").click()  # correct step 1 again
            corrected = " ".join([new_first, *predicted.split()[1:]])
            expect(page.locator("#corrected textarea, #corrected input").first).to_have_value(
                corrected, timeout=10_000)
            page.locator("#note textarea").fill("<b>not bold</b>")
            page.keyboard.press("Alt+s")  # shortcut: save
            expect(page.locator("#status textarea, #status input").first).to_have_value(
                "alice saved a correction as record 1.", timeout=15_000)
            table = page.locator("#corrections")
            expect(table.get_by_role("gridcell", name="alice")).to_have_count(1, timeout=10_000)
            expect(table).to_contain_text(corrected)
            expect(table).to_contain_text("<b>not bold</b>")  # the note is text, not HTML
            assert table.locator("b").count() == 0
            time.sleep(0.5)  # let the plot finish drawing before the screenshot
            page.screenshot(path=shot, full_page=True)
            page.locator("#example-top").click()  # one click loads an example set
            expect(page.locator("#views tr")).to_have_count(6, timeout=15_000)
        finally:
            browser.close()
    assert os.path.getsize(shot) > 10_000


def test_work_queue_without_the_mouse(tmp_path, tiny_dataset) -> None:
    """An imported session: Alt+N loads the least-confident item pre-filled, Alt+A, Alt+S, Alt+N."""
    from playwright.sync_api import expect, sync_playwright

    from grasp_demo.app import admin as A

    url, demo = launch("queue", tmp_path / "data", make_checkpoint(tmp_path / "w.pt"))
    sid = A.import_session(demo.grasp_ctx, None, "admin", str(tiny_dataset), "tiny")["id"]
    progress = "#progress textarea, #progress input"
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=ARGS)
        try:
            page = browser.new_page(viewport={"width": 1024, "height": 768})  # a laptop
            page.goto(url)
            page.locator("#annotator textarea, #annotator input").first.fill("quinn")
            page.get_by_role("tab", name="Work queue").click()
            _pick(page, "session", f"{sid}: tiny (0 of 8 done)")
            page.keyboard.press("Alt+n")
            expect(page.locator(progress).first).to_have_value(
                re.compile(r"^0 of 8 done\. Now: scene s\d+"), timeout=15_000)
            expect(page.locator("#views tr")).to_have_count(6, timeout=15_000)
            expect(page.locator("#predicted textarea, #predicted input").first).not_to_have_value(
                "", timeout=20_000)
            page.keyboard.press("Alt+a")
            page.keyboard.press("Alt+s")
            expect(page.locator("#status textarea, #status input").first).to_have_value(
                "quinn accepted the prediction as record 1.", timeout=15_000)
            page.keyboard.press("Alt+n")
            expect(page.locator(progress).first).to_have_value(re.compile(r"^1 of 8 done"),
                                                               timeout=15_000)
        finally:
            browser.close()
    done = demo.grasp_ctx.store.query("SELECT done_by FROM session_items WHERE done IS NOT NULL")
    assert [r["done_by"] for r in done] == ["quinn"]
