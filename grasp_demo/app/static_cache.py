"""Gradio's build files, compressed once and kept, and marked immutable.

A fresh page asks for about 100 of them (``/assets/``: the page's scripts and stylesheets, whose
names carry a hash of their content). Gradio compresses each on every request (Brotli, on the
two cores the browser and the model share) and sends no ``Cache-Control``, so a browser asks
again on every visit. This ASGI middleware, inside Gradio's own, keeps each file's Brotli bytes
after the first request and says they never change, so a return visit asks for none of them
(docs/app.md, "Where the page load goes").
"""

from __future__ import annotations

import brotli
from starlette.datastructures import Headers, MutableHeaders
from starlette.types import ASGIApp, Message, Receive, Scope, Send

ASSETS = "/assets/"
IMMUTABLE = "public, max-age=31536000, immutable"
COMPRESSIBLE = (".js", ".css", ".json", ".svg", ".map")
QUALITY = 5          # Gradio compresses at 4 on each request; once, a little more costs little
MAX_BYTES = 32 << 20  # kept in all; a Gradio build's files take about 1 MB compressed


class StaticCache:
    """Serves ``/assets/`` files from a cache of their compressed bytes, with ``IMMUTABLE``."""

    def __init__(self, app: ASGIApp, max_bytes: int = MAX_BYTES) -> None:
        self.app = app
        self.max_bytes = max_bytes
        self.kept: dict[str, tuple[list[tuple[bytes, bytes]], bytes]] = {}
        self.size = 0

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        path = scope.get("path", "") if scope["type"] == "http" else ""
        if not path.startswith(ASSETS) or scope["method"] != "GET":
            await self.app(scope, receive, send)
            return
        req = Headers(scope=scope)
        cacheable = (path.endswith(COMPRESSIBLE) and "br" in req.get("accept-encoding", "")
                     and not any(h in req for h in ("range", "if-none-match",
                                                    "if-modified-since")))
        if not cacheable:  # served by Gradio as it would be, marked immutable when found
            await self.app(scope, receive, _marked(send))
            return
        hit = self.kept.get(path)
        if hit is None:
            status, headers, body = await _capture(self.app, scope, receive)
            if status != 200 or "content-encoding" in Headers(raw=headers):
                await _send(send, status, headers, body)
                return
            hit = self._keep(path, headers, body)
        headers, body = hit
        await _send(send, 200, headers, body)

    def _keep(self, path: str, headers: list, body: bytes) -> tuple[list, bytes]:
        out = MutableHeaders(raw=[(k, v) for k, v in headers
                                  if k.lower() not in (b"content-length", b"cache-control")])
        packed = brotli.compress(body, quality=QUALITY)
        out["content-encoding"] = "br"
        out["content-length"] = str(len(packed))
        out["cache-control"] = IMMUTABLE
        out["vary"] = "Accept-Encoding"
        hit = (out.raw, packed)
        if path not in self.kept and self.size + len(packed) <= self.max_bytes:
            self.kept[path] = hit  # (two first requests at once compress it twice, keep one)
            self.size += len(packed)
        return hit


def _marked(send: Send) -> Send:
    async def marked(message: Message) -> None:
        if message["type"] == "http.response.start" and message["status"] in (200, 304):
            MutableHeaders(scope=message)["cache-control"] = IMMUTABLE
        await send(message)
    return marked


async def _capture(app: ASGIApp, scope: Scope, receive: Receive) -> tuple[int, list, bytes]:
    """The inner app's whole response: status, raw headers, body."""
    start: dict = {}
    chunks: list[bytes] = []

    async def keep(message: Message) -> None:
        if message["type"] == "http.response.start":
            start.update(message)
        elif message["type"] == "http.response.body":
            chunks.append(message.get("body", b""))

    await app(scope, receive, keep)
    return start["status"], list(start.get("headers", [])), b"".join(chunks)


async def _send(send: Send, status: int, headers: list, body: bytes) -> None:
    await send({"type": "http.response.start", "status": status, "headers": headers})
    await send({"type": "http.response.body", "body": body})
