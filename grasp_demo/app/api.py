"""The robot-facing HTTP API: ``POST /api/v1/predict`` beside the page, on the app's own server.

A FastAPI app mounted at ``/api/v1`` (docs at ``/api/v1/docs``, their scripts served by the
``fastapi-offline`` package, not a CDN): multipart views in, the answer as JSON out, with none
of the page's queue in between. Uploads are checked by ``images.py`` exactly as the page checks
them, the answer comes from the registry's active model, and requests that arrive together share
one forward pass (``batching.Batcher``). With ``--auth``
the users of the users file log in with HTTP Basic, or with a bearer token from
``POST /api/v1/token`` (no scrypt check per request), throttled as the page's login is.
"""

from __future__ import annotations

import asyncio
import base64
import binascii
import secrets
import threading
import time

from fastapi import Depends, FastAPI, HTTPException, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.security import (
    HTTPAuthorizationCredentials,
    HTTPBasic,
    HTTPBasicCredentials,
    HTTPBearer,
)
from fastapi_offline import FastAPIOffline
from pydantic import BaseModel, Field
from starlette.datastructures import UploadFile
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.requests import ClientDisconnect
from starlette.routing import Mount

from ..spec import MAX_VIEWS
from .answer import LOW_CONFIDENCE, Answered
from .auth import login_client
from .batching import Batcher, Busy
from .context import AppContext
from .engine import MAX_BEAM, Engine
from .handoff import Handed, safe_name
from .images import (
    MAX_FILE_BYTES,
    DecodeBusy,
    UploadError,
    View,
    check_count,
    check_size,
    view_of_bytes,
)

PREFIX = "/api/v1"
TOKEN_TTL_S = 12 * 3600.0
MAX_BODY = MAX_VIEWS * MAX_FILE_BYTES + 2 ** 20  # twelve views at the limit, plus the form


class AlternativeOut(BaseModel):
    sequence: list[str] = Field(description="primitive tokens, without <eos>")
    strategy: str | None = Field(description="the §1 strategy it spells, or null")
    prob: float = Field(description="p(sequence, <eos> | views)")


class PredictOut(BaseModel):
    sequence: list[str] = Field(description="the best sequence of primitive tokens")
    strategy: str | None = Field(description="its strategy's name, or null if it is none")
    prob: float = Field(description="its probability given the views")
    alternatives: list[AlternativeOut] = Field(description="the n_best answers, best first")
    low_confidence: bool = Field(description=f"prob below {LOW_CONFIDENCE}: check the answer")
    model_version: int | None = Field(description="the model version that answered")
    ms: float = Field(description="server time for this request (upload checks + model), ms")
    unusual: bool | None = Field(None, description="views unlike the training world (null: "
                                 "the model has no out-of-distribution statistics)")
    ood_score: float | None = Field(None, description="the out-of-distribution score")


class HandoffOut(BaseModel):
    id: str = Field(description="open /app?views=<id> to see the views in the workbench")
    expires_in: int = Field(description="seconds the views are kept")


class TokenOut(BaseModel):
    token: str
    token_type: str = "bearer"
    expires_in: int = Field(description="seconds")


VIEWS_BODY = {"required": True, "content": {"multipart/form-data": {"schema": {
    "type": "object", "required": ["views"], "properties": {
        "views": {"type": "array", "minItems": 1, "maxItems": MAX_VIEWS,
                  "items": {"type": "string", "format": "binary"},
                  "description": f"1 to {MAX_VIEWS} views of one object, in ring order (PNG, "
                                 f"JPEG, WebP, BMP or TIFF, at most "
                                 f"{MAX_FILE_BYTES // 2 ** 20} MB each)"},
        "beam": {"type": "integer", "minimum": 1, "maximum": MAX_BEAM, "default": 3},
        "n_best": {"type": "integer", "minimum": 1, "maximum": MAX_BEAM + 1, "default": 3,
                   "description": "answers returned (at most beam + 1)"}}}}}}
ERRORS = {400: {"description": "a bad upload; `detail` says what to do"},
          401: {"description": "not logged in (only with --auth)"},
          411: {"description": "no Content-Length header (a chunked upload)"},
          413: {"description": "the request is larger than twelve views at the limit"},
          422: {"description": "beam or n_best is not a whole number in range"},
          429: {"description": "too many failed logins"},
          503: {"description": "no model is loaded, or the server is busy: too many "
                                "predictions wait (then with Retry-After: 1), or other large "
                                "images hold its decoding (Retry-After: 2)"}}


class Tokens:
    """Bearer tokens handed out by ``POST /token``, in memory (a restart asks for new ones)."""

    def __init__(self, ttl_s: float = TOKEN_TTL_S, clock=time.monotonic) -> None:
        self.ttl, self.clock = ttl_s, clock
        self._users: dict[str, tuple[str, float]] = {}
        self._lock = threading.Lock()

    def issue(self, name: str) -> str:
        token = secrets.token_urlsafe(32)
        now = self.clock()
        with self._lock:
            self._users = {t: v for t, v in self._users.items() if v[1] > now}
            self._users[token] = (name, now + self.ttl)
        return token

    def user(self, token: str) -> str | None:
        with self._lock:
            name, until = self._users.get(token, (None, 0.0))
        return name if until > self.clock() else None


class Basic(HTTPBasic):
    """HTTP Basic credentials decoded as UTF-8 (RFC 7617; FastAPI's own decodes ASCII only,
    so a user whose name or password the page accepts could not log in here). A header that
    is not Basic gives None; a malformed one a 401 that says how to send it when logins are
    required (``enforce``), and None otherwise, where nobody reads credentials."""

    def __init__(self, enforce: bool) -> None:
        super().__init__(auto_error=False)
        self.enforce = enforce

    async def __call__(self, request: Request) -> HTTPBasicCredentials | None:  # type: ignore
        scheme, _, param = (request.headers.get("Authorization") or "").partition(" ")
        if scheme.lower() != "basic":
            return None
        try:
            name, sep, password = base64.b64decode(param.strip(), validate=True
                                                   ).decode("utf-8").partition(":")
        except (ValueError, binascii.Error):
            sep = ""
        if not sep:
            if not self.enforce:
                return None
            raise _refuse(401, "the Authorization header is not valid HTTP Basic: send "
                               "'Basic ' and the base64 of name:password in UTF-8 (curl -u "
                               "name:password does)")
        return HTTPBasicCredentials(username=name, password=password)


def _refuse(status: int, detail: str) -> HTTPException:
    return HTTPException(status_code=status, detail=detail,
                         headers={"WWW-Authenticate": 'Basic realm="grasp_demo"'}
                         if status == 401 else None)


def _form_int(form, key: str, default: int, high: int) -> int:
    given = form.getlist(key)
    if len(given) > 1:
        raise HTTPException(422, f"{key} was sent {len(given)} times; send it once")
    raw = given[0] if given else None
    if raw is None or raw == "":
        return default
    if isinstance(raw, UploadFile):
        raise HTTPException(422, f"{key} must be a form field holding a whole number from 1 to "
                                 f"{high}, not a file (curl -F {key}=3)")
    try:
        value = int(str(raw))
    except ValueError:
        value = None
    if value is None or not 1 <= value <= high:
        raise HTTPException(422, f"{key} must be a whole number from 1 to {high}, got {raw!r}")
    return value


def _views(blobs: list[tuple[bytes, str]]) -> list[View]:
    try:
        return [view_of_bytes(data, name) for data, name in blobs]
    except DecodeBusy as exc:
        raise HTTPException(503, str(exc),
                            headers={"Retry-After": str(exc.retry_after_s)}) from None
    except UploadError as exc:
        raise HTTPException(400, str(exc)) from None


def build_api(ctx: AppContext) -> FastAPI:
    """The API app for one app context (mount it at PREFIX; ``mount(ctx)`` does)."""
    api = FastAPIOffline(title="GraspWorld API", version="1", docs_url="/docs", redoc_url=None,
                         openapi_url="/openapi.json",
                         description="How to grasp an object, from 1 to 12 views of it. "
                                     "With --auth, log in with HTTP Basic or a bearer token "
                                     "from POST /token.")
    api.state.batcher = batcher = Batcher()
    api.state.tokens = tokens = Tokens()
    basic_scheme, bearer_scheme = Basic(enforce=ctx.auth_on), HTTPBearer(auto_error=False)

    def _checked(blobs: list[tuple[bytes, str]]) -> tuple[list[View], Engine]:
        """The decoded views and the engine now answering (off the event loop: both block)."""
        views = _views(blobs)
        ctx.registry.refresh()
        engine = ctx.registry.engine
        if engine is None:
            raise HTTPException(503, f"no model is loaded ({ctx.registry.load_error}); an admin "
                                     "must install the weights or roll back")
        return views, engine

    def basic_login(request: Request, cred: HTTPBasicCredentials | None) -> str:
        if cred is None:
            raise _refuse(401, "log in: send HTTP Basic credentials (curl -u name:password) or "
                               f"'Authorization: Bearer <token>' from POST {PREFIX}/token")
        mark = login_client.set(request.client.host if request.client else None)
        try:
            ok = ctx.check_login(cred.username, cred.password)  # 429 while throttled
        finally:
            login_client.reset(mark)
        if not ok:
            raise _refuse(401, "wrong user name or password")
        return cred.username

    def user(request: Request, basic: HTTPBasicCredentials | None = Depends(basic_scheme),
             bearer: HTTPAuthorizationCredentials | None = Depends(bearer_scheme)
             ) -> str | None:
        """Who calls (None without --auth); refuses with 401 (or 429) otherwise."""
        if not ctx.auth_on:
            return None
        if bearer is not None:
            name = tokens.user(bearer.credentials)
            if name is None or name not in ctx.users:
                raise _refuse(401, f"the token is unknown or expired; get a new one from "
                                   f"POST {PREFIX}/token")
            return name
        return basic_login(request, basic)

    @api.post("/token", response_model=TokenOut, responses={
        401: ERRORS[401], 404: {"description": "the app runs without --auth: no tokens"},
        429: ERRORS[429]})
    def token(request: Request, basic: HTTPBasicCredentials | None = Depends(basic_scheme)):
        """A bearer token for the user of the HTTP Basic credentials (only with --auth)."""
        if not ctx.auth_on:
            raise HTTPException(404, "this app runs without --auth: call /predict directly")
        name = basic_login(request, basic)
        return TokenOut(token=tokens.issue(name), expires_in=int(tokens.ttl))

    @api.post("/predict", response_model=PredictOut, responses=ERRORS,
              openapi_extra={"requestBody": VIEWS_BODY})
    async def predict(request: Request, _user: str | None = Depends(user)):
        """The grasp sequence for 1 to 12 views of one object (multipart field `views`,
        repeated), its alternatives, and whether it needs checking. Nothing is stored."""
        t0 = time.perf_counter()
        blobs, beam, n_best = await _sized_form(request)
        try:
            batcher.check_room()  # refused before its views are decoded
            views, engine = await run_in_threadpool(_checked, blobs)
            future = batcher.submit(engine, [v.gray for v in views], beam, n_best)
        except Busy as exc:
            raise HTTPException(503, str(exc), headers={"Retry-After": "1"}) from None
        pred = await asyncio.wrap_future(future)
        return answer(Answered(pred, views=len(views), total_ms=1e3 * (time.perf_counter() - t0)))

    @api.post("/handoff", response_model=HandoffOut, responses=ERRORS,
              openapi_extra={"requestBody": VIEWS_BODY})
    async def handoff(request: Request, _user: str | None = Depends(user)):
        """Keep 1 to 12 views for the workbench (the front page's "Explain and correct it"):
        checked as for /predict, kept in memory only, for `expires_in` seconds; open
        `/app?views=<id>` to see them there with their answer, explained, and correct it."""
        blobs, _, _ = await _sized_form(request)
        views = await run_in_threadpool(_views, blobs)
        key = ctx.handoffs.put([Handed(safe_name(k, v.name, v.ext), v.data)
                                for k, v in enumerate(views)])
        return HandoffOut(id=key, expires_in=int(ctx.handoffs.ttl))

    return api


async def _sized_form(request: Request) -> tuple[list[tuple[bytes, str]], int, int]:
    """``_read_form`` of a request whose declared size is within the API's limit; 411, 413 or
    400 otherwise."""
    size = request.headers.get("content-length")
    if size is None or not size.isdigit():  # a stream of unknown length is not spooled
        raise HTTPException(411, "send the views with a Content-Length header (curl and "
                                 "httpx do), not as a chunked stream")
    if int(size) > MAX_BODY:
        raise HTTPException(413, f"the request is {int(size) / 2 ** 20:.0f} MB, more than "
                                 f"{MAX_VIEWS} views at {MAX_FILE_BYTES // 2 ** 20} MB; "
                                 "compress or downscale the views")
    try:
        return await _read_form(request)
    except ClientDisconnect:  # the client went away mid-upload: nobody to answer
        raise HTTPException(400, "the upload was cut short: the client disconnected "
                                 "before the views arrived; send them again") from None


async def _read_form(request: Request) -> tuple[list[tuple[bytes, str]], int, int]:
    """The multipart form's views (bytes, name) and its beam and n_best; HTTPException 400 or
    422 for a form the API does not take."""
    try:
        form = await request.form(max_files=4 * MAX_VIEWS, max_fields=16)
    except StarletteHTTPException as exc:  # Starlette's refusal of the multipart body
        if exc.detail != "Invalid multipart data.":
            raise HTTPException(400, f"the form was refused: {exc.detail}") from None
        raise HTTPException(400, "the multipart form cannot be read: a part is malformed, or "
                                 "its header is too long (a file name of thousands of "
                                 "characters?); send each view as a file part named 'views' "
                                 "with a short file name") from None
    try:
        files = form.getlist("views")
        others = [] if files else sorted({k for k, v in form.multi_items()
                                          if isinstance(v, UploadFile)})
        if others:  # files under other part names
            raise HTTPException(400, "no views: the files came in parts named "
                                     f"{', '.join(map(repr, others))}; name each part "
                                     "'views' (curl -F views=@v0.png -F views=@v1.png)")
        try:
            check_count(len(files))
        except UploadError as exc:
            raise HTTPException(400, str(exc)) from None
        if not all(isinstance(f, UploadFile) for f in files):
            raise HTTPException(400, "views must be files: send each view as a file part "
                                     "named 'views' with a filename parameter (curl -F "
                                     "views=@v0.png); a part without one, or with only "
                                     "filename*=, is read as text")
        beam = _form_int(form, "beam", 3, MAX_BEAM)
        n_best = _form_int(form, "n_best", 3, MAX_BEAM + 1)
        blobs = []
        for k, f in enumerate(files):
            name = f.filename or f"view {k + 1}"
            try:  # refused before it is read
                check_size(f.size if f.size is not None else 1, name)
            except UploadError as exc:
                raise HTTPException(400, str(exc)) from None
            blobs.append((await f.read(), name))
    finally:
        await form.close()
    return blobs, beam, n_best


def answer(a: Answered) -> dict:
    """An answer as the API's JSON (``PredictOut``, in its order): the keys it shares with the
    page's JSON (``Answered.to_json``), the request's time (``ms``) and the OOD score."""
    ood = a.prediction.ood
    out = {**a.to_json(), "ms": round(a.total_ms, 2),
           "ood_score": None if ood is None else float(ood.score)}
    return {k: out[k] for k in PredictOut.model_fields}


def mount(ctx: AppContext) -> Mount:
    """The API as a route of the Gradio server: ``launch(app_kwargs={"routes": [mount(ctx)]})``
    puts it ahead of Gradio's own routes."""
    return Mount(PREFIX, app=build_api(ctx))
