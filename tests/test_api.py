"""The HTTP API (``POST /api/v1/predict``) through a real server: answers, refusals, login,
and concurrent requests batched into one forward pass."""

from __future__ import annotations

import base64
import io
import re
import threading
import time
from pathlib import Path

import httpx
import pytest
from app_support import EXAMPLE_VIEWS, image_bytes, launch, make_checkpoint, parts
from PIL import Image

from grasp_demo.app import api as A
from grasp_demo.app import handlers as H
from grasp_demo.app.context import User

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
KEYS = ("sequence", "strategy", "prob", "alternatives", "low_confidence", "model_version")


def batcher_of(demo):
    """The batcher of the API mounted in a launched demo."""
    mount = next(r for r in demo.app.routes if getattr(r, "path", "") == A.PREFIX)
    return mount.app.state.batcher


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    root = tmp_path_factory.mktemp("api")
    url, demo = launch("api", root / "data", make_checkpoint(root / "w" / "grasp_net.pt"))
    return url, demo


@pytest.fixture(scope="module")
def client(server):
    with httpx.Client(base_url=server[0], timeout=60) as c:
        yield c


def test_predict_answers_as_the_page_does(client, server) -> None:
    ctx = server[1].grasp_ctx
    for beam, n_best in ((3, 3), (1, 1), (5, 4)):
        r = client.post("/api/v1/predict", files=parts(EXAMPLE_VIEWS),
                        data={"beam": str(beam), "n_best": str(n_best)})
        assert r.status_code == 200, r.text
        got = r.json()
        want = H.predict(ctx, EXAMPLE_VIEWS, beam, n_best).to_json()
        assert {k: got[k] for k in KEYS} == {k: want[k] for k in KEYS}
        assert len(got["alternatives"]) == min(n_best, beam + 1)
        assert got["ms"] > 0 and got["model_version"] == 1
        assert "unusual" in got and "ood_score" in got  # null: the test model has no statistics


def test_the_defaults_are_the_pages(client, server) -> None:
    r = client.post("/api/v1/predict", files=parts(EXAMPLE_VIEWS[:2]))
    want = H.predict(server[1].grasp_ctx, EXAMPLE_VIEWS[:2]).to_json()
    assert r.status_code == 200 and r.json()["alternatives"] == want["alternatives"]


def _huge_png() -> bytes:
    """A 7000 x 7000 gray PNG: 49 M pixels (past the 40 M limit) in a few tens of kB."""
    buf = io.BytesIO()
    Image.new("L", (7000, 7000)).save(buf, format="PNG")
    return buf.getvalue()


def test_bad_uploads_get_a_4xx_with_a_message(client, monkeypatch) -> None:
    png = image_bytes()
    bad = {
        "no views": (400, [], {}),
        "13 views is too many": (400, parts(EXAMPLE_VIEWS * 2 + EXAMPLE_VIEWS[:1]), {}),
        "not an image file": (400, [("views", ("n.png", b"plain text", "image/png"))], {}),
        "more than the limit of 40,000,000 pixels":
            (400, [("views", ("big.png", _huge_png(), "image/png"))], {}),
        "the file is empty": (400, [("views", ("e.png", b"", "image/png"))], {}),
        "too small": (400, [("views", ("s.png", image_bytes(size=(4, 4)), "image/png"))], {}),
        "views must be files": (400, [], {"views": "v0.png"}),
        "the files came in parts named 'image', 'view'; name each part 'views'":
            (400, [("view", ("a.png", png)), ("image", ("b.png", png))], {}),
        "beam must be a whole number from 1 to 8": (422, [("views", ("a.png", png))],
                                                    {"beam": "9"}),
        "n_best must be a whole number": (422, [("views", ("a.png", png))], {"n_best": "x"}),
        "beam was sent 2 times; send it once": (422, [("views", ("a.png", png))],
                                                {"beam": ["1", "3"]}),
        "beam must be a form field holding a whole number from 1 to 8, not a file":
            (422, [("views", ("a.png", png)), ("beam", ("b.txt", b"3", "text/plain"))], {}),
        "a.png: a damaged PNG file: its header cannot be read":
            (400, [("views", ("a.png", _bad_checksum(png), "image/png"))], {}),
        "the multipart form cannot be read": (400, [("views", ("x" * 5000, png))], {}),
        "the form was refused: Too many files": (400, [("views", ("a.png", png))] * 49, {}),
    }
    for message, (status, files, data) in bad.items():
        r = client.post("/api/v1/predict", files=files or None, data=data)
        assert r.status_code == status, (message, r.text)
        assert message in r.json()["detail"], (message, r.text)
    only_star = (b"--x\r\nContent-Disposition: form-data; name=\"views\"; "  # RFC 5987 alone
                 b"filename*=UTF-8''%E2%9C%93.png\r\nContent-Type: image/png\r\n\r\n" + png
                 + b"\r\n--x--\r\n")
    r = client.post("/api/v1/predict", content=only_star,
                    headers={"content-type": "multipart/form-data; boundary=x"})
    assert r.status_code == 400 and "only filename*=" in r.json()["detail"], r.text
    chunks = iter([b"--x\r\n", b"never read"])  # a stream of unknown length
    r = client.post("/api/v1/predict", content=chunks,
                    headers={"content-type": "multipart/form-data; boundary=x"})
    assert r.status_code == 411 and "Content-Length" in r.json()["detail"]
    monkeypatch.setattr(A, "MAX_BODY", 1000)  # a request past the body limit is not parsed
    r = client.post("/api/v1/predict", files=parts(EXAMPLE_VIEWS))
    assert r.status_code == 413 and "compress or downscale" in r.json()["detail"]


def _bad_checksum(png: bytes) -> bytes:
    """The PNG with one byte of its IHDR chunk's CRC flipped (bytes 29..32 hold it)."""
    out = bytearray(png)
    out[29] ^= 0xFF
    return bytes(out)


def test_docs_and_schema_are_served_offline(client) -> None:
    r = client.get("/api/v1/docs")
    assert r.status_code == 200 and "/api/v1/openapi.json" in r.text
    assert "cdn." not in r.text  # the page's scripts come from this server
    assert client.get("/api/v1/static-offline-docs/swagger-ui-bundle.js").status_code == 200
    schema = client.get("/api/v1/openapi.json").json()
    body = schema["paths"]["/predict"]["post"]["requestBody"]["content"]["multipart/form-data"]
    assert body["schema"]["properties"]["views"]["maxItems"] == 12
    r = client.post("/api/v1/token")  # this server runs without --auth: as the schema says
    assert r.status_code == 404 and "without --auth" in r.json()["detail"]
    assert "404" in schema["paths"]["/token"]["post"]["responses"]


def test_the_pages_build_files_are_compressed_once_and_immutable(client) -> None:
    """The app's server keeps Gradio's build files compressed (``static_cache``); the page
    itself, which holds the user's config, is never marked cacheable."""
    page = client.get("/app")  # the workbench
    assert page.status_code == 200 and "cache-control" not in page.headers
    script = re.search(r'src="\./(assets/index-[^"]+\.js)"', page.text).group(1)
    first, second = (client.get(script, headers={"Accept-Encoding": "br"}) for _ in range(2))
    for r in (first, second):
        assert r.status_code == 200 and r.headers["content-encoding"] == "br"
        assert r.headers["cache-control"] == "public, max-age=31536000, immutable"
    assert first.content == second.content and b"import" in first.content


def _views_of(name: str, n: int) -> list[str]:
    return sorted(str(p) for p in (EXAMPLES / name).glob("s*/v*.png"))[:n]


def test_concurrent_requests_are_batched_with_the_same_answers(client, server) -> None:
    ctx = server[1].grasp_ctx
    batcher = batcher_of(server[1])
    sets = [_views_of(name, n) for name, n in
            (("top", 6), ("side", 5), ("edge", 4), ("wall", 6), ("flip", 3), ("pinch", 1),
             ("fail", 6), ("top", 2))]
    want = [H.predict(ctx, s).to_json() for s in sets]
    before, submitted = sum(k * v for k, v in batcher.sizes.items() if k > 1), batcher.submitted
    got: list = [None] * len(sets)

    def call(k: int) -> None:
        with httpx.Client(base_url=server[0], timeout=60) as c:
            got[k] = c.post("/api/v1/predict", files=parts(sets[k]))

    engine = ctx.registry.engine
    with engine._lock:  # the model is busy: the requests queue up behind the first
        threads = [threading.Thread(target=call, args=(k,)) for k in range(len(sets))]
        for t in threads:
            t.start()
        deadline = time.monotonic() + 30
        while batcher.submitted - submitted < len(sets) and time.monotonic() < deadline:
            time.sleep(0.01)
    for t in threads:
        t.join(60)
    batched = sum(k * v for k, v in batcher.sizes.items() if k > 1) - before
    assert batched >= len(sets) - 1  # at least the seven queued behind the first share a pass
    for r, w in zip(got, want):
        assert r.status_code == 200, r.text
        a = r.json()
        assert a["sequence"] == w["sequence"] and a["strategy"] == w["strategy"]
        assert a["prob"] == pytest.approx(w["prob"], rel=1e-5)
        assert [x["sequence"] for x in a["alternatives"]] == \
            [x["sequence"] for x in w["alternatives"]]
        assert [x["prob"] for x in a["alternatives"]] == \
            pytest.approx([x["prob"] for x in w["alternatives"]], rel=1e-5, abs=1e-7)


def test_past_the_waiting_limit_a_request_gets_503_with_retry_after(client, server,
                                                                     monkeypatch) -> None:
    batcher = batcher_of(server[1])
    monkeypatch.setattr(batcher, "max_waiting", 1)
    got: dict[int, httpx.Response] = {}

    def call(k: int) -> None:
        with httpx.Client(base_url=server[0], timeout=60) as c:
            got[k] = c.post("/api/v1/predict", files=parts(EXAMPLE_VIEWS[:2]))

    def until(done) -> None:
        deadline = time.monotonic() + 30
        while not done() and time.monotonic() < deadline:
            time.sleep(0.01)
        assert done()

    submitted = batcher.submitted
    threads = [threading.Thread(target=call, args=(k,)) for k in range(2)]
    with server[1].grasp_ctx.registry.engine._lock:  # the first prediction runs, and waits
        threads[0].start()
        until(lambda: batcher.submitted == submitted + 1 and batcher._queue.qsize() == 0)
        threads[1].start()  # waits behind it: the one place there is
        until(lambda: batcher.submitted == submitted + 2)
        t0 = time.monotonic()
        call(2)  # refused at once, its views not decoded
        refused_s = time.monotonic() - t0
    for t in threads:
        t.join(60)
    assert got[2].status_code == 503 and got[2].headers["retry-after"] == "1"
    assert "busy: its queue of predictions is full (1 waiting); retry" in got[2].json()["detail"]
    assert refused_s < 5  # not after the two before it
    assert got[0].status_code == got[1].status_code == 200
    assert batcher.submitted == submitted + 2


def test_views_that_cannot_be_decoded_now_get_503_with_retry_after(client, monkeypatch) -> None:
    from grasp_demo.app import images
    budget = images.DecodeBudget(limit=1, max_waiting=0)
    monkeypatch.setattr(images, "BUDGET", budget)
    with budget.hold(1):  # other large views hold the whole decode budget
        t0 = time.monotonic()
        r = client.post("/api/v1/predict", files=parts(EXAMPLE_VIEWS[:1]))
        refused_s = time.monotonic() - t0
    assert r.status_code == 503 and r.headers["retry-after"] == "2", r.text
    assert "the server is decoding other large images" in r.json()["detail"]
    assert "retry in a few seconds" in r.json()["detail"] and refused_s < 5
    r = client.post("/api/v1/predict", files=parts(EXAMPLE_VIEWS[:1]))  # free again
    assert r.status_code == 200 and budget.used == 0


@pytest.fixture(scope="module")
def auth_server(tmp_path_factory):
    from grasp_demo.app.auth import hash_password
    root = tmp_path_factory.mktemp("api-auth")
    users = {"ann": User("ann", hash_password("ann-pw")), "boss": User("boss", "b", "admin"),
             "jörg": User("jörg", hash_password("pässwort"))}
    url, _ = launch("api-auth", root / "data", make_checkpoint(root / "w.pt"), users=users)
    return url


def test_with_auth_a_login_is_required(auth_server) -> None:
    with httpx.Client(base_url=auth_server, timeout=60) as c:
        r = c.post("/api/v1/predict", files=parts(EXAMPLE_VIEWS))
        assert r.status_code == 401 and "log in" in r.json()["detail"]
        assert r.headers["www-authenticate"].startswith("Basic")
        r = c.post("/api/v1/predict", files=parts(EXAMPLE_VIEWS), auth=("ann", "nope"))
        assert r.status_code == 401 and "wrong user name or password" in r.json()["detail"]
        r = c.post("/api/v1/predict", files=parts(EXAMPLE_VIEWS), auth=("ann", "ann-pw"))
        assert r.status_code == 200 and r.json()["sequence"]
        token = c.post("/api/v1/token", auth=("boss", "b")).json()["token"]
        bearer = {"Authorization": f"Bearer {token}"}
        r = c.post("/api/v1/predict", files=parts(EXAMPLE_VIEWS), headers=bearer)
        assert r.status_code == 200 and r.json()["sequence"]
        r = c.post("/api/v1/predict", files=parts(EXAMPLE_VIEWS),
                   headers={"Authorization": "Bearer not-a-token"})
        assert r.status_code == 401 and "unknown or expired" in r.json()["detail"]
        r = c.post("/api/v1/token", auth=("boss", "wrong"))
        assert r.status_code == 401
        # UTF-8 names and passwords (RFC 7617), as the page's login takes them
        r = c.post("/api/v1/predict", files=parts(EXAMPLE_VIEWS[:1]), auth=("jörg", "pässwort"))
        assert r.status_code == 200, r.text
        assert c.post("/api/v1/token", auth=("jörg", "pässwort")).status_code == 200
        for bad in ("Basic !!!", "Basic " + base64.b64encode(b"no-colon").decode(),
                    "Basic " + base64.b64encode(b"\xff\xfe:pw").decode()):
            r = c.post("/api/v1/token", headers={"Authorization": bad})
            assert r.status_code == 401 and "not valid HTTP Basic" in r.json()["detail"], bad
            assert r.headers["www-authenticate"].startswith("Basic")


def test_without_auth_credentials_are_ignored(client) -> None:
    r = client.post("/api/v1/predict", files=parts(EXAMPLE_VIEWS[:1]),
                    headers={"Authorization": "Basic !!!"})
    assert r.status_code == 200, r.text


def test_api_logins_are_throttled_like_the_page(tmp_path) -> None:
    users = {"ann": User("ann", "ann-pw"), "boss": User("boss", "b", "admin")}
    url, _ = launch("api-throttle", tmp_path / "data", make_checkpoint(tmp_path / "w.pt"),
                    users=users)
    with httpx.Client(base_url=url, timeout=60) as c:
        codes = [c.post("/api/v1/predict", files=parts(EXAMPLE_VIEWS[:1]),
                        auth=("ann", f"wrong{i}")).status_code for i in range(11)]
        last = c.post("/api/v1/predict", files=parts(EXAMPLE_VIEWS[:1]), auth=("ann", "ann-pw"))
    assert codes[:10] == [401] * 10 and codes[10] == 429
    assert last.status_code == 429 and "too many failed logins" in last.json()["detail"]
    assert 0 < int(last.headers["retry-after"]) <= 300


def test_a_client_that_leaves_mid_upload_leaves_no_traceback(client, server, caplog) -> None:
    import logging
    import socket
    from urllib.parse import urlsplit
    url = urlsplit(server[0])
    body = (b"--x\r\nContent-Disposition: form-data; name=\"views\"; filename=\"v.png\"\r\n"
            b"Content-Type: image/png\r\n\r\n" + image_bytes()[:40])
    seen = logging.getLogger("uvicorn.error")  # where the server logs a failed request
    seen.addHandler(caplog.handler)
    try:
        with socket.create_connection((url.hostname, url.port), timeout=10) as s:
            s.sendall(b"POST /api/v1/predict HTTP/1.1\r\nHost: x\r\nContent-Length: 100000\r\n"
                      b"Content-Type: multipart/form-data; boundary=x\r\n\r\n" + body)
        # the server notices the closed connection; the next request is answered as usual
        r = client.post("/api/v1/predict", files=parts(EXAMPLE_VIEWS[:1]))
        time.sleep(0.5)
    finally:
        seen.removeHandler(caplog.handler)
    assert r.status_code == 200
    assert "Traceback" not in caplog.text and "ClientDisconnect" not in caplog.text, caplog.text
