"""``StaticCache``: the page's build files compressed once, kept, and marked immutable; every
other request served as it was."""

from __future__ import annotations

import pytest
from starlette.applications import Starlette
from starlette.middleware import Middleware
from starlette.responses import FileResponse, PlainTextResponse
from starlette.routing import Route
from starlette.testclient import TestClient

from grasp_demo.app.static_cache import IMMUTABLE, StaticCache

BR = {"Accept-Encoding": "gzip, deflate, br"}


@pytest.fixture
def site(tmp_path):
    """An app serving ``tmp_path`` under /assets/ (as Gradio serves its build), counting the
    requests that reach it."""
    (tmp_path / "Index-abc123.js").write_text("export const x = 1;\n" * 500)
    (tmp_path / "font.woff2").write_bytes(bytes(range(256)) * 8)
    seen = []

    async def asset(request):
        seen.append(request.url.path)
        path = tmp_path / request.path_params["name"]
        if not path.is_file():
            return PlainTextResponse("no such file", status_code=404)
        return FileResponse(path)

    async def page(request):
        seen.append(request.url.path)
        return PlainTextResponse("the page")

    def client(**kw):
        app = Starlette(routes=[Route("/assets/{name}", asset), Route("/", page)],
                        middleware=[Middleware(StaticCache, **kw)])
        return TestClient(app)
    return client, seen, tmp_path


def test_a_build_file_is_compressed_once_and_kept(site) -> None:
    client, seen, root = site
    c = client()
    original = (root / "Index-abc123.js").read_bytes()
    first = c.get("/assets/Index-abc123.js", headers=BR)
    second = c.get("/assets/Index-abc123.js", headers=BR)
    for r in (first, second):
        assert r.status_code == 200
        assert r.headers["content-encoding"] == "br"
        assert r.headers["cache-control"] == IMMUTABLE
        assert "javascript" in r.headers["content-type"]
        assert r.content == original  # the client decoded the Brotli bytes
    assert seen == ["/assets/Index-abc123.js"]  # the second came from the cache
    assert int(first.headers["content-length"]) < len(original) // 10  # as sent


def test_what_it_does_not_keep_is_served_as_before(site) -> None:
    client, seen, root = site
    c = client()
    plain = c.get("/assets/Index-abc123.js", headers={"Accept-Encoding": "identity"})
    assert plain.headers.get("content-encoding") is None
    assert plain.content == (root / "Index-abc123.js").read_bytes()
    assert plain.headers["cache-control"] == IMMUTABLE
    font = c.get("/assets/font.woff2", headers=BR)  # already compressed: not compressed again
    assert font.headers.get("content-encoding") is None
    assert font.content == (root / "font.woff2").read_bytes()
    etag = font.headers["etag"]
    again = c.get("/assets/Index-abc123.js", headers={**BR, "If-None-Match": etag})
    assert again.status_code == 200 and again.content == plain.content
    missing = [c.get("/assets/nothing.js", headers=BR) for _ in range(2)]
    assert [m.status_code for m in missing] == [404, 404]
    assert all("cache-control" not in m.headers for m in missing)
    page = c.get("/", headers=BR)
    assert page.text == "the page" and "cache-control" not in page.headers
    assert seen.count("/assets/nothing.js") == 2 and seen.count("/") == 1
    assert seen.count("/assets/Index-abc123.js") == 2  # identity and If-None-Match


def test_past_its_byte_limit_it_still_answers_but_keeps_nothing(site) -> None:
    client, seen, root = site
    c = client(max_bytes=0)
    for _ in range(2):
        r = c.get("/assets/Index-abc123.js", headers=BR)
        assert r.headers["content-encoding"] == "br"
        assert r.content == (root / "Index-abc123.js").read_bytes()
    assert seen.count("/assets/Index-abc123.js") == 2
