"""What the page writes about an answer: headline, notes on unusual views, warnings, errors."""

from __future__ import annotations

import gradio as gr
import pytest
from app_support import EXAMPLE_VIEWS, image_bytes, make_checkpoint, write

from grasp_demo.app import handlers as H
from grasp_demo.app.answer import (
    STRATEGY_WORDS,
    failed,
    headline,
    input_notes,
    not_a_strategy,
    sequence_hint,
)
from grasp_demo.app.context import AppContext
from grasp_demo.app.images import read_view
from grasp_demo.app.inline import UNKNOWN, Errors, catching
from grasp_demo.spec import STRATEGIES

EDGE = list(STRATEGIES["EDGE"])


def _result(**kw) -> dict:
    return {"sequence": EDGE, "strategy": "EDGE", "prob": 0.985, "model_version": 1,
            "views": 6, **kw}


def test_every_strategy_has_words() -> None:
    assert set(STRATEGY_WORDS) == set(STRATEGIES)


def test_headline_names_the_strategy_its_probability_and_flags_low_confidence() -> None:
    sure = headline(_result(), 0.7)
    assert "EDGE" in sure and STRATEGY_WORDS["EDGE"].replace("'", "&#x27;") in sure
    assert "98.5%" in sure and "low confidence" not in sure and "has-answer" in sure
    unsure = headline(_result(prob=0.42), 0.7)
    assert "42.0%" in unsure and "low confidence" in unsure
    other = headline(_result(sequence=["reach:top", "close:pinch", "fail"], strategy=None), 0.7)
    assert "No known strategy" in other and "reach:top close:pinch fail" in other
    assert "answer-empty" in headline(None, 0.7) and "Predict" in headline(None, 0.7)


def test_unusual_input_is_warned_about_whatever_the_ood_details() -> None:
    assert "Unusual input" not in headline(_result(), 0.7)
    assert "Unusual input" not in headline(_result(unusual=False), 0.7)
    bare = headline(_result(unusual=True), 0.7)
    assert "Unusual input" in bare and "score" not in bare
    full = headline(_result(unusual=True, ood={"score": 41.5, "percentile": 99.7,
                                               "threshold": 30.0}), 0.7)
    assert "more unusual than 99.7 %" in full and "41.50" in full and "30.00" in full


def test_headline_escapes_what_users_control() -> None:
    page = headline(_result(input_notes=["view 1 <img src=x onerror=alert(1)>"]), 0.7)
    assert "<img" not in page and "&lt;img" in page
    assert "<script>" not in failed("Predict", "<script>x</script>")


def test_notes_say_what_was_done_to_wide_and_tiny_views(tmp_path) -> None:
    wide = read_view(write(tmp_path / "wide.png", image_bytes(size=(300, 100))))
    tiny = read_view(write(tmp_path / "tiny.png", image_bytes(size=(8, 8))))
    square = read_view(EXAMPLE_VIEWS[0])  # 128 x 128, the shipped model's input
    assert input_notes([wide, tiny, square, wide], 128) == [
        "views 1, 4 (300×100) is not square: only its centre 100×100 square was read, 67% of "
        "the image was left out",
        "view 2 (8×8) is smaller than the model's 128×128 input: it was upscaled 16.0×, so it "
        "carries little detail"]
    assert input_notes([square], 128) == [] and input_notes([square], 256) != []


def test_predict_reports_the_notes_and_the_page_shows_them(tmp_path) -> None:
    ctx = AppContext.create(tmp_path / "data", make_checkpoint(tmp_path / "w.pt"))  # 32 px
    files = [write(tmp_path / "wide.png", image_bytes(size=(300, 100))),
             write(tmp_path / "tiny.png", image_bytes(size=(8, 8)))]
    result = H.predict(ctx, files).to_json()
    assert len(result["input_notes"]) == 2
    page = headline(result, H.LOW_CONFIDENCE)
    assert "What was done to the views" in page and "not square" in page and "8×8" in page
    assert H.predict(ctx, EXAMPLE_VIEWS[:2]).to_json()["input_notes"] == []


def test_the_corrected_sequence_says_which_strategy_it_is() -> None:
    assert sequence_hint("") == ""
    assert "EDGE" in sequence_hint(" ".join(EDGE)) and "hint-warn" not in sequence_hint(
        " ".join(EDGE))
    warn = sequence_hint("reach:top close:pinch fail")
    assert "hint-warn" in warn and "none of the seven strategies" in warn and "other" in warn
    assert not_a_strategy(EDGE) == "" and "other" in not_a_strategy(["flip"])


def test_a_saved_non_strategy_says_so(tmp_path) -> None:
    ctx = AppContext.create(tmp_path / "data", make_checkpoint(tmp_path / "w.pt"))
    seq = "reach:top close:pinch fail"
    out = H.save_correction(ctx, None, EXAMPLE_VIEWS[:2], seq, seq, "ann")
    assert out["message"].startswith("ann accepted the prediction as record 1.")
    assert "none of the seven strategies" in out["message"]
    out = H.save_correction(ctx, None, EXAMPLE_VIEWS[:2], seq, " ".join(EDGE), "ann")
    assert out["message"] == "ann saved a correction as record 2."


class _Req:
    def __init__(self, session_hash: str) -> None:
        self.session_hash = session_hash


def test_catching_keeps_each_tabs_message_for_its_failure_listener() -> None:
    errors = Errors()

    def save(text, request: gr.Request = None):
        raise H.fail(f"bad {text}")

    def plain(a, b=2):
        if a < 0:
            raise H.fail("negative")
        return a + b

    wrapped = catching(errors, "save", save)
    with pytest.raises(gr.Error):
        wrapped(_Req("tab-1"), "x")
    with pytest.raises(gr.Error):
        wrapped(_Req("tab-2"), "y")
    assert errors.pop(_Req("tab-2"), "save") == "bad y"
    assert errors.pop(_Req("tab-1"), "save") == "bad x"
    assert errors.pop(_Req("tab-1"), "save") == UNKNOWN  # read once
    refusal = gr.Error("Step: 0 is out of range")  # of the inputs, before the function ran
    wrapped.keep_refusal("tab-1", refusal)
    assert errors.pop(_Req("tab-1"), "save") == "Step: 0 is out of range"
    assert refusal.visible is False  # no toast
    p = catching(errors, "plain", plain)
    assert p(_Req("t"), 1) == 3 and p(_Req("t"), 1, 5) == 6
    with pytest.raises(gr.Error):
        p(_Req("t"), -1)
    assert errors.shown("plain", lambda m: f"Not done: {m}")(_Req("t")) == "Not done: negative"
    # gradio sees the request first, then the handler's own parameters
    import inspect
    assert list(inspect.signature(p).parameters) == ["request", "a", "b"]
    assert list(inspect.signature(wrapped).parameters) == ["request", "text"]
