"""The front page at ``/`` (``grasp_demo/app/front.py``): over HTTP, and in a real browser.

It answers through ``POST /api/v1/predict``, so its answers are checked against the API's for the
same files; the workbench (the Gradio page) has moved to ``/app``.
"""

from __future__ import annotations

import json
import os
import re
from pathlib import Path

import httpx
import pytest
from app_support import EXAMPLE_VIEWS, REPO, launch, make_checkpoint, parts
from browser_support import browser_page, needs_chromium, one_chromium

from grasp_demo.app import front
from grasp_demo.app.context import User

SHIPPED = REPO / "weights" / "grasp_net.pt"
# FRONT_SCREENSHOTS=docs saves docs/front.png (1280 px) and docs/front_phone.png (390 px)
SHOTS = os.environ.get("FRONT_SCREENSHOTS")
_one_chromium = one_chromium  # the module's Chromium, stopped after its last test
browser = needs_chromium  # the browser tests; the HTTP ones run without Chromium


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    return launch("front", tmp_path_factory.mktemp("front") / "data", SHIPPED)


@pytest.fixture(scope="module")
def client(server):
    with httpx.Client(base_url=server[0], timeout=60) as c:
        yield c


def _settings(page: str) -> dict:
    return json.loads(re.search(r'<script type="application/json" id="settings">(.*?)</script>',
                                page, re.S).group(1).replace("<\\/", "</"))


def _answer(client, paths) -> dict:
    r = client.post("/api/v1/predict", files=parts(paths), data={"beam": "3", "n_best": "3"})
    assert r.status_code == 200, r.text
    return r.json()


def test_the_front_page_is_one_small_request_holding_the_examples(client, server) -> None:
    r = client.get("/")
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/html")
    assert len(r.content) < 40_000  # script and styles inside: no second request to show it
    assert "<script src" not in r.text and "<link" not in r.text
    s = _settings(r.text)
    assert sorted(s["examples"]) == front.handlers.examples(server[1].grasp_ctx)
    assert sorted(s["examples"]) == ["edge", "fail", "flip", "pinch", "side", "top", "wall"]
    assert len(s["examples"]["edge"]) == 6
    assert s["api"] == "./api/v1/predict" and s["workbench"] == "./app"
    assert 'href="./app"' in r.text and 'href="./api/v1/docs"' in r.text
    assert client.head("/").status_code == 200
    csp = r.headers["content-security-policy"]  # its own inline script and styles, no other
    assert "default-src 'none'" in csp and "script-src 'sha256-" in csp
    assert "unsafe-inline" not in csp and r.headers["x-content-type-options"] == "nosniff"


def test_the_example_views_are_served_and_nothing_else(client) -> None:
    s = _settings(client.get("/").text)
    for url in s["examples"]["edge"]:
        r = client.get(url.removeprefix("."))
        assert r.status_code == 200 and r.headers["content-type"] == "image/png"
        assert r.content == (REPO / "examples" / url.split("/example-views/")[1]).read_bytes()
        assert "max-age" in r.headers["cache-control"]
    for bad in ("/example-views/edge/s000003/v99.png",  # not a view of the set
                "/example-views/nope/s000003/v00.png",  # not a set
                "/example-views/edge/s000003/manifest.jsonl",
                "/example-views/edge/%2e%2e/make_examples.py",  # out of the set's folder
                "/example-views/edge/..%2F..%2Fweights/grasp_net.pt"):
        r = client.get(bad)
        assert r.status_code == 404, bad
        assert "no example view" in r.text or "Not Found" in r.text


def test_the_workbench_moved_to_app_and_old_links_follow_it(client) -> None:
    r = client.get("/app")
    assert r.status_code == 200 and "gradio" in r.text.lower()
    r = client.get("/?tab=queue")
    assert r.status_code == 307 and r.headers["location"] == "./app?tab=queue"
    assert client.get("/?example=edge").status_code == 200  # answered on the front page


def test_with_logins_the_front_page_sends_everyone_to_the_workbench(tmp_path) -> None:
    users = {"ann": User("ann", "ann-pw", "annotator")}
    url, _ = launch("front-auth", tmp_path / "data", make_checkpoint(tmp_path / "w.pt"), users)
    r = httpx.get(url + "?example=edge", timeout=30)
    assert r.status_code == 307 and r.headers["location"] == "./app?example=edge"
    assert httpx.get(url + front.WORKBENCH, timeout=30).status_code == 200  # its login page


# ---------------------------------------------------------------------------------- browser


def _overflow(page) -> int:
    return page.evaluate("document.scrollingElement.scrollWidth - window.innerWidth")


@browser
def test_an_example_answers_as_the_api_does_on_a_phone(client, server, tmp_path) -> None:
    url = server[0]
    want = _answer(client, front.handlers.example_files(server[1].grasp_ctx, "edge"))
    with browser_page(390, 844) as page:
        errors = []
        page.on("pageerror", lambda e: errors.append(str(e)))
        page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
        page.goto(url)  # a script, style or picture the page's policy refuses is an error
        page.click("#example-edge")
        page.wait_for_selector("#result:not([hidden])")
        assert page.inner_text("#headline").startswith(want["strategy"])
        steps = page.locator("#steps li code").all_inner_texts()
        assert steps == want["sequence"]
        rows = page.locator("#alternatives tbody tr").count()
        assert rows == len(want["alternatives"])
        assert page.locator("#thumbs img").count() == 6
        assert page.get_attribute("#example-edge", "aria-pressed") == "true"
        assert page.get_attribute("#explain", "href") == "./app?example=edge"
        assert _overflow(page) <= 0  # nothing wider than a phone
        # the answer, below the views on a phone, is brought up
        for _ in range(50):  # (wait_for_function would need the eval the page's policy bars)
            if page.evaluate("(() => { const r = document.querySelector('#headline')"
                             ".getBoundingClientRect(); return r.top >= 0 && "
                             "r.bottom <= window.innerHeight; })()"):
                break
            page.wait_for_timeout(100)
        else:
            raise AssertionError("the answer was not scrolled into view")
        page.evaluate("window.scrollTo(0, 0)")
        page.screenshot(path=str(Path(SHOTS or tmp_path) / "front_phone.png"), full_page=True)
        page.click("#explain")  # the workbench opens the same example, without Gradio's bar
        page.wait_for_selector("#save-btn")
        assert page.url.endswith("/app?example=edge")
        assert not page.locator(".nav-holder").is_visible()
        assert errors == []


@browser
def test_uploaded_views_and_bad_files_in_a_real_browser(client, server, tmp_path) -> None:
    url = server[0]
    want = _answer(client, EXAMPLE_VIEWS)
    bad = tmp_path / "notes.png"
    bad.write_text("not an image")
    with browser_page(1280, 900) as page:
        page.goto(url)
        page.set_input_files("#files", EXAMPLE_VIEWS)
        assert page.locator("#thumbs img").count() == len(EXAMPLE_VIEWS)
        page.click("#predict")
        page.wait_for_selector("#result:not([hidden])")
        assert page.locator("#steps li code").all_inner_texts() == want["sequence"]
        assert not page.is_visible("#warnings")  # a sure answer on usual views: no warning
        page.screenshot(path=str(Path(SHOTS or tmp_path) / "front.png"))
        page.set_input_files("#files", [str(bad)])
        assert page.is_hidden("#result")  # an answer never stays beside other views
        page.wait_for_selector("#thumbs .no-preview")  # no broken picture for it
        page.click("#predict")
        page.wait_for_selector("#error:not([hidden])")
        assert "notes.png" in page.inner_text("#error")  # the API's message, naming the file
        page.set_input_files("#files", [EXAMPLE_VIEWS[0]] * 13)
        assert "choose 1 to 12" in page.inner_text("#error")
        page.goto(url + "?example=nope")
        assert "no example set" in page.inner_text("#error")


@browser
def test_a_late_answer_never_shows_beside_newer_views(client, server) -> None:
    url, ctx = server[0], server[1].grasp_ctx
    late, soon = (_answer(client, front.handlers.example_files(ctx, n)) for n in ("edge", "top"))
    assert late["strategy"] != soon["strategy"]
    with browser_page(1280, 900) as page:
        # the first prediction's answer comes back 1.5 s late
        page.add_init_script("""(() => { const real = window.fetch; let n = 0;
          window.fetch = (u, o) => { const p = real(u, o);
            if (String(u).includes('predict') && n++ === 0)
              return p.then(r => new Promise(ok => setTimeout(() => ok(r), 1500)));
            return p; }; })();""")
        page.goto(url)
        page.click("#example-edge")
        page.wait_for_selector("#predict[aria-busy=true]")
        page.click("#example-top")
        page.wait_for_selector("#result:not([hidden])")
        page.wait_for_timeout(2000)  # the late answer has arrived by now
        assert page.inner_text("#headline").startswith(soon["strategy"])
        assert page.get_attribute("#example-top", "aria-pressed") == "true"
        assert page.get_attribute("#predict", "aria-busy") is None
    with browser_page(1280, 900) as page:  # a link to an example answers it on opening
        page.goto(url + "?example=top")
        page.wait_for_selector("#result:not([hidden])")
        assert page.inner_text("#headline").startswith(soon["strategy"])
        assert page.locator("#steps li code").all_inner_texts() == soon["sequence"]


@browser
def test_unsure_answers_and_unusual_views_are_flagged(client, server, tmp_path) -> None:
    import numpy as np
    from PIL import Image

    stripes = (np.indices((128, 128)).sum(0) % 16 < 8).astype(np.uint8) * 255  # no object
    paths = []
    for k in range(3):
        paths.append(str(tmp_path / f"stripes{k}.png"))
        Image.fromarray(stripes).save(paths[-1])
    want = _answer(client, paths)
    assert want["low_confidence"] and want["unusual"]  # the shipped model's reading of them
    with browser_page(1280, 900) as page:
        page.goto(server[0])
        page.set_input_files("#files", paths)
        page.click("#predict")
        page.wait_for_selector("#result:not([hidden])")
        warnings = page.inner_text("#warnings")
        assert "Low confidence" in warnings and "unlike the world" in warnings
        assert page.is_visible("#warnings")


# ---------------------------------------------------------------------------------- handoff


def test_handoffs_expire_and_the_oldest_go_past_the_byte_limit() -> None:
    from grasp_demo.app.handoff import Handed, Handoffs, safe_name

    now = [0.0]
    kept = Handoffs(ttl_s=60, max_bytes=10, clock=lambda: now[0])
    a = kept.put([Handed("v01.png", b"12345")])
    b = kept.put([Handed("v01.png", b"67890")])
    assert kept.get(a)[0].data == b"12345" and kept.get(b)[0].data == b"67890"
    assert kept.get(a) is not None  # a reload of the workbench opens them again
    c = kept.put([Handed("v01.png", b"abc")])  # 13 bytes in all: the oldest goes
    assert kept.get(a) is None and kept.get(b) is not None and kept.get(c) is not None
    now[0] = 61.0
    assert kept.get(b) is None and len(kept) == 0 and kept.get("unknown") is None
    assert len(a) >= 40 and a != b
    assert safe_name(0, "../../etc/pass wd.PNG", ".png") == "v01-pass_wd.png"
    assert safe_name(11, "...", ".jpg") == "v12.jpg"


def test_the_api_hands_views_over_checked_as_predict_checks_them(client, server) -> None:
    ctx = server[1].grasp_ctx
    r = client.post("/api/v1/handoff", files=parts(EXAMPLE_VIEWS))
    assert r.status_code == 200, r.text
    got = r.json()
    assert got["expires_in"] == 600
    handed = ctx.handoffs.get(got["id"])
    assert [v.data for v in handed] == [Path(p).read_bytes() for p in EXAMPLE_VIEWS]
    assert [v.name for v in handed][:2] == ["v01-v00.png", "v02-v01.png"]
    before = len(ctx.handoffs)
    r = client.post("/api/v1/handoff", files=[("views", ("notes.png", b"not an image",
                                                         "image/png"))])
    assert r.status_code == 400 and "notes.png" in r.json()["detail"]
    assert len(ctx.handoffs) == before  # nothing kept of a refused upload
    assert "/handoff" in client.get("/api/v1/openapi.json").json()["paths"]


@browser
def test_own_views_open_in_the_workbench_with_their_answer(client, server) -> None:
    from playwright.sync_api import expect

    url = server[0]
    want = _answer(client, EXAMPLE_VIEWS)
    with browser_page(1280, 900) as page:
        page.goto(url)
        page.set_input_files("#files", EXAMPLE_VIEWS)
        page.click("#predict")
        page.wait_for_selector("#result:not([hidden])")
        page.click("#explain")
        page.wait_for_url(re.compile(r"/app\?views="))
        expect(page.locator("#input-gallery img")).to_have_count(len(EXAMPLE_VIEWS),
                                                                 timeout=30_000)
        expect(page.locator("#steps")).to_contain_text(want["sequence"][-1], timeout=30_000)
        expect(page.locator("#headline")).to_contain_text(want["strategy"])
        page.goto(url + front.WORKBENCH + "?views=gone")  # expired, or from before a restart
        expect(page.locator("#info")).to_contain_text("are gone", timeout=30_000)


@browser
def test_a_busy_server_is_asked_again_once_after_its_retry_after(client, server) -> None:
    want = _answer(client, front.handlers.example_files(server[1].grasp_ctx, "edge"))
    with browser_page(1280, 900) as page:
        # the first prediction gets the API's 503 for a full queue; then the server's answer
        page.add_init_script("""(() => { const real = window.fetch; let n = 0;
          window.fetch = (u, o) => {
            if (String(u).includes('predict') && n++ === 0)
              return Promise.resolve(new Response(JSON.stringify({detail: "busy: try again"}),
                {status: 503, headers: {"Retry-After": "1"}}));
            return real(u, o); }; })();""")
        page.goto(server[0])
        page.click("#example-edge")
        page.wait_for_selector("#result:not([hidden])", timeout=10_000)
        assert page.inner_text("#headline").startswith(want["strategy"])
        assert page.is_hidden("#error")
        calls = page.evaluate("performance.getEntriesByType('resource')"
                              ".filter(e => e.name.includes('/api/v1/predict')).length")
        assert calls == 1  # the 503 was the page's own stand-in; one real request
