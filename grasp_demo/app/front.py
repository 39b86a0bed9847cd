"""The front page at ``/``: a plain HTML page that answers through the API, not a Gradio page.

Gradio's client needs about a second on two cores to build even a page of two buttons, and more
than that for the workbench's 170 components (docs/app.md, "Where the page load goes"). The
front page is what a visitor and a robot's operator open first: views or an example in, the
answer out through ``POST /api/v1/predict``, in one request of about 20 kB with its script and
styles inside. The workbench (explanations, corrections, the work queue, retraining) is the
Gradio page at ``/app``; each answer links to it.

With logins the front page sends everyone to the workbench, whose login page comes first: the
API would otherwise ask the browser for HTTP Basic credentials. ``/?tab=`` (the workbench's
deep link before it moved) goes there too; ``/?example=`` answers that example here.
"""

from __future__ import annotations

import html
import json
from functools import lru_cache
from pathlib import Path

import gradio as gr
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


def _examples(ctx: AppContext) -> dict[str, list[str]]:
    """Each example set's view addresses on this server, in ring order."""
    root = ctx.examples_dir
    return {name: [f".{VIEWS_PATH}/{Path(f).relative_to(root).as_posix()}"
                   for f in handlers.example_files(ctx, name)]
            for name in handlers.examples(ctx)}


def render(ctx: AppContext) -> str:
    """The whole page, its script and styles inlined, the examples and limits filled in."""
    page, css, js = _assets()
    settings = {"api": f".{PREFIX}/predict", "workbench": workbench_url(),
                "examples": _examples(ctx), "maxViews": MAX_VIEWS, "maxBeam": MAX_BEAM,
                "maxBytes": MAX_FILE_BYTES, "strategies": {k: list(v) for k, v in
                                                           STRATEGIES.items()},
                "meanings": MEANINGS}
    beams = "".join(f'<option value="{b}"{" selected" if b == 3 else ""}>{b}</option>'
                    for b in range(1, MAX_BEAM + 1))
    strategies = "".join(
        f"<tr><th scope=row>{html.escape(name)}</th><td><code>{html.escape(' '.join(seq))}"
        f"</code></td></tr>" for name, seq in STRATEGIES.items())
    fields = {"TITLE": html.escape(TITLE), "CSS": css,
              "JS": js, "ACCEPT": ",".join(SUFFIXES), "MAX_VIEWS": str(MAX_VIEWS),
              "MAX_MB": str(MAX_FILE_BYTES // 2 ** 20), "BEAMS": beams,
              "STRATEGIES": strategies, "WORKBENCH": workbench_url(),
              "DOCS": f".{PREFIX}/docs",
              # a JSON island: "</" is escaped so no value can end the script element
              "SETTINGS": json.dumps(settings).replace("</", "<\\/")}
    for key, value in fields.items():
        page = page.replace("{{" + key + "}}", value)
    return page


def routes(ctx: AppContext) -> list[Route]:
    """``/`` and the example views, to be put ahead of Gradio's own routes."""
    built: list[str] = []  # the page, rendered on its first request

    def front(request: Request) -> Response:
        query = request.url.query
        if ctx.auth_on or "tab" in request.query_params:
            return RedirectResponse(workbench_url(query), status_code=307)
        if not built:
            built.append(render(ctx))
        return HTMLResponse(built[0], headers={"Cache-Control": "no-cache"})

    def example_view(request: Request) -> Response:
        name, scene, file = (request.path_params[k] for k in ("name", "scene", "file"))
        want = str(ctx.examples_dir / name / scene / file)
        try:
            files = handlers.example_files(ctx, name)
        except gr.Error:  # an unknown set: the same 404 as an unknown view
            files = []
        if want not in files:
            return Response(f"no example view {name}/{scene}/{file}", status_code=404,
                            media_type="text/plain")
        return FileResponse(want, media_type="image/png" if file.endswith(".png") else None,
                            headers={"Cache-Control": CACHE})

    return [Route("/", front, methods=["GET", "HEAD"]),
            Route(VIEWS_PATH + "/{name}/{scene}/{file}", example_view, methods=["GET", "HEAD"])]
