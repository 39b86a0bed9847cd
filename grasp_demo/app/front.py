"""The front page at ``/``: a plain HTML page that answers through the API, not a Gradio page.

Gradio's client needs about a second on two cores to build even a page of two buttons, and more
than that for the workbench's 170 components (docs/app.md, "Where the page load goes"). The
front page is what a visitor and a robot's operator open first: views or an example in, the
answer out through ``POST /api/v1/predict``, in one request of about 19 kB with its script and
styles inside. The workbench (explanations, corrections, the work queue, retraining) is the
Gradio page at ``/app``; each answer links to it.

With logins the front page sends everyone to the workbench, whose login page comes first: the
API would otherwise ask the browser for HTTP Basic credentials. ``/?tab=`` (the workbench's
deep link before it moved) goes there too; ``/?example=`` answers that example here.
"""

from __future__ import annotations

import base64
import hashlib
import html
import json
import re
from functools import lru_cache
from pathlib import Path

from starlette.requests import Request
from starlette.responses import FileResponse, HTMLResponse, RedirectResponse, Response
from starlette.routing import Route

from ..spec import MAX_VIEWS, MEANINGS, STRATEGIES
from . import handlers
from .api import PREFIX
from .context import AppContext
from .engine import MAX_BEAM
from .images import MAX_FILE_BYTES, SUFFIXES
from .texts import TITLE

WORKBENCH = "app"  # the Gradio page's path, without slashes
VIEWS_PATH = "/example-views"
ASSETS = Path(__file__).with_name("front")
CACHE = "public, max-age=3600"  # example views change only with a new release


def workbench_url(query: str = "") -> str:
    """The workbench's address relative to the front page (works behind a path prefix)."""
    return f"./{WORKBENCH}" + (f"?{query}" if query else "")


@lru_cache(maxsize=1)
def _assets() -> tuple[str, str, str]:
    return tuple((ASSETS / name).read_text(encoding="utf-8")
                 for name in ("page.html", "page.css", "page.js"))


def _example_views(ctx: AppContext) -> dict[str, dict[str, Path]]:
    """Each example set's views, in ring order: their paths under VIEWS_PATH, and their files."""
    root = ctx.examples_dir
    return {name: {Path(f).relative_to(root).as_posix(): Path(f)
                   for f in handlers.example_files(ctx, name)}
            for name in handlers.examples(ctx)}


def render(examples: dict[str, dict[str, Path]]) -> str:
    """The whole page, its script and styles inlined, the examples (``_example_views``) and
    limits filled in."""
    page, css, js = _assets()
    settings = {"api": f".{PREFIX}/predict", "handoff": f".{PREFIX}/handoff",
                "workbench": workbench_url(),
                "examples": {name: [f".{VIEWS_PATH}/{path}" for path in views]
                             for name, views in examples.items()},
                "maxViews": MAX_VIEWS, "maxBytes": MAX_FILE_BYTES, "meanings": MEANINGS}
    beams = "".join(f'<option value="{b}"{" selected" if b == 3 else ""}>{b}</option>'
                    for b in range(1, MAX_BEAM + 1))
    strategies = "".join(
        f"<tr><th scope=row>{html.escape(name)}</th><td><code>{html.escape(' '.join(seq))}"
        f"</code></td></tr>" for name, seq in STRATEGIES.items())
    fields = {"TITLE": html.escape(TITLE), "CSS": css, "JS": js, "ACCEPT": ",".join(SUFFIXES),
              "MAX_VIEWS": str(MAX_VIEWS), "MAX_MB": str(MAX_FILE_BYTES // 2 ** 20), "BEAMS": beams,
              "STRATEGIES": strategies, "WORKBENCH": workbench_url(),
              "DOCS": f".{PREFIX}/docs",
              # a JSON island: "</" is escaped so no value can end the script element
              "SETTINGS": json.dumps(settings).replace("</", "<\\/")}
    # one pass over the template: a field's value is never searched for other fields
    return re.sub(r"\{\{(\w+)\}\}", lambda m: fields[m.group(1)], page)


def policy() -> str:
    """The page's Content-Security-Policy: its own inline script and styles (by their hashes),
    pictures from this server or the visitor's files, requests to this server only."""
    _, css, js = _assets()
    digest = lambda text: base64.b64encode(hashlib.sha256(text.encode()).digest()).decode()
    return (f"default-src 'none'; script-src 'sha256-{digest(js)}'; "
            f"style-src 'sha256-{digest(css)}'; img-src 'self' blob:; connect-src 'self'; "
            "base-uri 'none'; form-action 'none'; frame-ancestors 'self'")


def routes(ctx: AppContext) -> list[Route]:
    """``/`` and the example views, to be put ahead of Gradio's own routes."""
    examples = _example_views(ctx)
    page = render(examples)
    headers = {"Cache-Control": "no-cache", "Content-Security-Policy": policy(),
               "X-Content-Type-Options": "nosniff"}
    served = {path: file for views in examples.values() for path, file in views.items()}

    def front(request: Request) -> Response:
        if ctx.auth_on or "tab" in request.query_params:
            return RedirectResponse(workbench_url(request.url.query), status_code=307)
        return HTMLResponse(page, headers=headers)

    def example_view(request: Request) -> Response:
        path = served.get(request.path_params["path"])
        if path is None:
            return Response(f"no example view {request.path_params['path']}: the front page "
                            "lists them", status_code=404, media_type="text/plain")
        return FileResponse(path, headers={"Cache-Control": CACHE})

    return [Route("/", front, methods=["GET", "HEAD"]),
            Route(VIEWS_PATH + "/{path:path}", example_view, methods=["GET", "HEAD"])]
