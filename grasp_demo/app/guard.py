"""Every refusal that reaches a client carries a message, and only uploads are read as files.

Installed on the finished page (``install(demo)``), at four places Gradio offers no setting for:

- before an event's inputs are processed: every file reference must name a file uploaded to this
  server (Gradio's upload folder). A path such as ``/etc/passwd``, a file in the data folder or a
  URL is refused with a message instead of being read (or fetched) and copied into the cache;
- each input component's own processing: a value it cannot take (``"abc"`` for a number, a
  malformed file object) is refused naming the field; an empty number field means "not given";
- each event's function: an exception that is not already a ``gr.Error`` (which would reach the
  client as ``{"error": null}``) becomes one saying what failed; unexpected ones are logged;
- the call of an event: a refusal of its inputs is written where the event writes its own errors
  (``inline.catching``), not in a toast.
"""

from __future__ import annotations

import functools
import inspect
import logging
import types
from pathlib import Path

import gradio as gr
from gradio import utils as gr_utils
from gradio_client import utils as client_utils

from .images import UploadError
from .store import StoreError

log = logging.getLogger("grasp_demo.app")


def fail(message: str) -> gr.Error:
    return gr.Error(message, print_exception=False)


def _not_uploaded(path: str) -> gr.Error:
    name = Path(path).name[:60] or "a file"
    return fail(f"{name} is not a file uploaded to this server; send the file itself "
                "(gradio_client: handle_file(path)), not a path on the server or a URL")


def check_uploads(value, file_input: bool = False) -> None:
    """Refuse any file reference in ``value`` (an event input as sent) that is not a file in
    Gradio's upload folder; for a file input, a bare path or URL too."""
    upload = Path(gr_utils.get_upload_folder()).resolve()

    def check(d: dict) -> dict:
        path = str(d.get("path") or "")
        try:
            inside = Path(path).resolve().is_relative_to(upload) and \
                not client_utils.is_http_url_like(path)
        except (OSError, ValueError):
            inside = False
        if not inside:
            raise _not_uploaded(path)
        return d

    if file_input:
        for item in value if isinstance(value, list) else [value]:
            if isinstance(item, str):
                raise _not_uploaded(item)
    client_utils.traverse(value, check, client_utils.is_file_obj)


def _label(block) -> str:
    return getattr(block, "label", None) or getattr(block, "elem_id", None) or \
        type(block).__name__


def _num(x) -> str:
    return f"{x:g}" if isinstance(x, float) else str(x)


def _check_range(block, payload) -> None:
    """A number or slider outside its bounds is refused naming the field and what it takes
    (Gradio's own refusal names neither)."""
    if not isinstance(payload, (int, float)) or isinstance(payload, bool):
        return
    lo, hi = block.minimum, block.maximum
    if (lo is None or payload >= lo) and (hi is None or payload <= hi):
        return
    takes = (f"from {_num(lo)} to {_num(hi)}" if lo is not None and hi is not None else
             f"{_num(lo)} or more" if lo is not None else f"{_num(hi)} or less")
    raise fail(f"{_label(block)}: {_num(payload)} is out of range; give a number {takes}")


def _guarded_preprocess(block, payload):
    """A component's preprocess, refusing a value it cannot take with the field's name."""
    if isinstance(block, gr.Number) and isinstance(payload, str) and not payload.strip():
        payload = None  # an empty number field: not given
    if isinstance(block, (gr.Number, gr.Slider)):
        _check_range(block, payload)
    try:
        return type(block).preprocess(block, payload)
    except gr.Error:
        raise
    except Exception as exc:
        shown = repr(payload)[:60]
        if isinstance(block, gr.Number):
            raise fail(f"{_label(block)}: {shown} is not a number; give a number (or leave "
                       "the field empty)") from exc
        raise fail(f"{_label(block)}: {shown} cannot be used here ({type(exc).__name__}: "
                   f"{str(exc)[:200]})") from exc


def _message(exc: Exception) -> str:
    if isinstance(exc, (StoreError, UploadError)):
        return str(exc)
    if isinstance(exc, (ValueError, TypeError, OverflowError)):
        return f"a value could not be used ({type(exc).__name__}: {str(exc)[:300]}); check the " \
               "fields and try again"
    return (f"the server failed while doing this ({type(exc).__name__}: {str(exc)[:300]}); it "
            "was logged. Reload the page and try again, and tell the admin if it keeps failing")


def _guarded_fn(fn):
    @functools.wraps(fn)
    def guarded(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except gr.Error:
            raise
        except Exception as exc:
            if not isinstance(exc, (StoreError, UploadError, ValueError, TypeError,
                                    OverflowError)):
                log.exception("%s failed", getattr(fn, "__name__", "an event"))
            raise fail(_message(exc)) from exc
    return guarded


def install(demo: gr.Blocks) -> None:
    """Guard every event of ``demo`` (call once, after all events are wired)."""
    original = demo.preprocess_data

    async def preprocess_data(block_fn, inputs, state, explicit_call: bool = False):
        for block, value in zip(block_fn.inputs, inputs):
            check_uploads(value, isinstance(block, gr.File))
        try:
            return await original(block_fn, inputs, state, explicit_call)
        except gr.Error:
            raise
        except Exception as exc:
            raise fail(f"the request's inputs are malformed ({type(exc).__name__}: "
                       f"{str(exc).splitlines()[0][:200]}); send the values the API page "
                       "lists") from exc

    demo.preprocess_data = preprocess_data
    process_api = demo.process_api

    async def process_api_inline(*args, **kwargs):
        """A refusal of an event's inputs goes where the event's own errors are written
        (``inline.catching``), not into a toast."""
        try:
            return await process_api(*args, **kwargs)
        except gr.Error as exc:
            block_fn = kwargs["block_fn"] if "block_fn" in kwargs else args[0]
            if isinstance(block_fn, int):
                block_fn = demo.fns[block_fn]
            keep = getattr(block_fn.fn, "keep_refusal", None)
            if keep is not None and exc.visible:  # not yet kept: the function never ran
                keep(kwargs.get("session_hash"), exc)
            raise

    demo.process_api = process_api_inline
    seen: set[int] = set()
    for block_fn in demo.fns.values():
        for block in block_fn.inputs:
            if id(block) not in seen and hasattr(block, "preprocess"):
                seen.add(id(block))
                block.preprocess = types.MethodType(_guarded_preprocess, block)
        fn = block_fn.fn
        if fn is not None and not (inspect.isgeneratorfunction(fn) or
                                   inspect.iscoroutinefunction(fn) or
                                   inspect.isasyncgenfunction(fn)):
            block_fn.fn = _guarded_fn(fn)
