"""Errors written on the page, where the action was, instead of a pill over the controls.

Handlers raise ``gr.Error`` (API callers get it as an exception). :func:`catching` wraps an
event's function so that the message is kept, per browser tab and event, until that event's
``.failure`` listener (:meth:`Errors.shown`) writes it inline; the page shows no toast for it,
which would cover the controls in the corner.
"""

from __future__ import annotations

import functools
import inspect
import threading
from collections import OrderedDict
from collections.abc import Callable

import gradio as gr

UNKNOWN = "the server refused the request before it ran; check the input and try again"


class Errors:
    """The last error of each (browser tab, event), read once."""

    def __init__(self, cap: int = 2000) -> None:
        self._last: OrderedDict[tuple[str, str], str] = OrderedDict()
        self._lock = threading.Lock()
        self.cap = cap

    def put(self, session_hash: str | None, event: str, message: str) -> None:
        with self._lock:
            self._last[(str(session_hash), event)] = message
            while len(self._last) > self.cap:  # tabs that never read theirs
                self._last.popitem(last=False)

    def pop(self, request, event: str) -> str:
        key = (str(getattr(request, "session_hash", None)), event)
        with self._lock:
            return self._last.pop(key, None) or UNKNOWN

    def shown(self, event: str, fmt: Callable[[str], object]) -> Callable:
        """A failure listener: the message of ``event``'s last error, formatted for its place."""
        def show(request: gr.Request):
            return fmt(self.pop(request, event))
        return show


def says(prefix: str) -> Callable[[str], str]:
    """A refusal's format for a message box shared by several actions: "<prefix>: <message>"."""
    return lambda message: f"{prefix}: {message}"


def clears(prefix: str) -> Callable[[str], object]:
    """A success listener that empties a message box holding an earlier refusal of the same
    kind (``says(prefix)``'s), and leaves any other message there."""
    return lambda message: "" if str(message or "").startswith(f"{prefix}: ") else gr.skip()


def catching(errors: Errors, event: str, fn: Callable) -> Callable:
    """``fn`` with its ``gr.Error`` messages kept in ``errors`` under ``event`` (and re-raised).

    The wrapper takes the request first (Gradio fills it in) and passes it on if ``fn`` wants it;
    every other parameter, Progress and EventData included, keeps its name and place. Its
    ``keep_refusal(session_hash, error)`` keeps a refusal of the event's inputs, which comes
    before ``fn`` runs (``guard.install`` calls it).
    """
    sig = inspect.signature(fn)
    wants = "request" in sig.parameters
    rest = [p for n, p in sig.parameters.items() if n != "request"]
    first = inspect.Parameter("request", inspect.Parameter.POSITIONAL_OR_KEYWORD,
                              annotation=gr.Request)
    names = ["request", *(p.name for p in rest)]

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        call = {**dict(zip(names, args)), **kwargs}
        request = call["request"] if wants else call.pop("request", None)
        try:
            return fn(**call)
        except gr.Error as exc:
            keep(getattr(request, "session_hash", None), exc)
            raise

    def keep(session_hash, exc: gr.Error) -> None:
        errors.put(session_hash, event, str(exc.message))
        exc.visible = False  # written inline: no toast over the page (API callers get it)

    wrapper.keep_refusal = keep
    wrapper.__signature__ = sig.replace(parameters=[first, *rest])
    wrapper.__annotations__ = {**getattr(fn, "__annotations__", {}), "request": gr.Request}
    return wrapper
