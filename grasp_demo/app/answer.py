"""The answer as the app serves it (:class:`Answered`: the model's prediction and what the app
adds, turned into the page's and the API's JSON by ``to_json``) and as a person reads it: one
headline, notes on what was done to unusual views, and the warnings (low confidence, unusual
input). The headline is a pure function of that JSON (what the page's Result holds); HTML
escaped."""

from __future__ import annotations

from dataclasses import dataclass
from html import escape

from ..inference import Answer, Prediction, ood_dict
from ..spec import strategy_name
from .images import View

# Below this probability the answer is flagged for checking. Measured with the shipped weights
# (`evaluate --calibration`, beam 3, mirror averaging; docs/model.md, "Calibration"): the answers
# given with p >= 0.7 were valid at 0.979 on both test sets (88 % and 86 % of the scenes), those
# below it at 0.82 and 0.81.
LOW_CONFIDENCE = 0.7

# The seven strategies in words (spec §1), for the headline
STRATEGY_WORDS: dict[str, str] = {
    "TOP": "power grasp from above",
    "PINCH": "pinch grasp from above",
    "SIDE": "power grasp from the side",
    "EDGE": "slide it to the table's edge, then grasp the overhang",
    "WALL": "slide it against the wall, then grasp it",
    "FLIP": "press one end down so the other flips up, then pinch it",
    "FAIL": "no grasp: this hand cannot pick it up",
}


@dataclass(frozen=True)
class Answered:
    """One answer on its way from the model to the page and the API.

    ``prediction`` is the Predictor's (answers, baseline, model version, model time, OOD
    verdict); the app adds the id the answer was recorded under (None: not recorded, as by the
    API), how many views it read and the notes on them, and the whole call's time.
    """

    prediction: Prediction
    views: int
    total_ms: float                  # the whole call (upload checks, model, recording), ms
    prediction_id: str | None = None
    input_notes: tuple[str, ...] = ()

    @property
    def best(self) -> Answer:
        return self.prediction.best

    @property
    def version(self) -> int | None:
        return self.prediction.version

    @property
    def predicted(self) -> str:
        """The best sequence as the Predicted box shows it."""
        return " ".join(self.best.tokens)

    def to_json(self) -> dict:
        """Plain data: the page's Result (the Gradio /predict output); the API's answer is a
        part of it."""
        p, best = self.prediction, self.best
        return {
            "sequence": list(best.tokens), "strategy": best.strategy,
            "token_probs": best.token_probs[:-1], "eos_prob": best.token_probs[-1],
            "prob": best.prob, "low_confidence": best.prob < LOW_CONFIDENCE,
            "alternatives": [{"sequence": list(a.tokens), "strategy": a.strategy, "prob": a.prob}
                             for a in p.sequences],
            "markov": (None if p.markov is None else
                       {"sequence": list(p.markov.tokens), "prob": p.markov.prob}),
            "model_version": p.version,
            "unusual": None if p.ood is None else bool(p.ood.unusual), "ood": ood_dict(p.ood),
            "model_ms": round(p.ms, 1), "total_ms": round(self.total_ms, 1),
            "views": self.views, "prediction_id": self.prediction_id,
            "input_notes": list(self.input_notes)}


def _views(ks: list[int]) -> str:
    return f"view {ks[0]}" if len(ks) == 1 else f"views {', '.join(map(str, ks))}"


def input_notes(views: list[View], size: int) -> list[str]:
    """What preprocessing did to views that are not square or under half the model's input side
    (``size`` px): centre-cropped (how much was left out) or upscaled (by how much). Views with
    the same note are named together; ordinary views get no note."""
    groups: dict[str, list[int]] = {}
    for k, v in enumerate(views, start=1):
        w, h = v.width, v.height
        side = min(w, h)
        if w != h:
            lost = 1 - side / max(w, h)
            note = (f"({w}×{h}) is not square: only its centre {side}×{side} square was read, "
                    f"{lost:.0%} of the image was left out")
            groups.setdefault(note, []).append(k)
        if size >= 2 * side:  # tiny: most of what the model reads was made up by resizing
            note = (f"({w}×{h}) is smaller than the model's {size}×{size} input: it was "
                    f"upscaled {size / side:.1f}×, so it carries little detail")
            groups.setdefault(note, []).append(k)
    return [f"{_views(ks)} {note}" for note, ks in groups.items()]


def _unusual(result: dict) -> str:
    if not result.get("unusual"):
        return ""
    ood = result.get("ood") or {}
    parts = []
    if isinstance(ood.get("percentile"), (int, float)):
        parts.append(f"more unusual than {round(float(ood['percentile']), 1):g} % of the "
                     "scenes the model was checked on")
    if isinstance(ood.get("score"), (int, float)) and isinstance(ood.get("threshold"),
                                                                 (int, float)):
        parts.append(f"score {float(ood['score']):.2f} above the threshold "
                     f"{float(ood['threshold']):.2f}")
    detail = f" ({'; '.join(parts)})" if parts else ""
    return ('<div class="answer-warn" role="alert"><b>Unusual input</b>: these views look unlike '
            f"the scenes the model learned from{detail}. The answer may be wrong whatever its "
            "probability; check it against the views.</div>")


def headline(result: dict | None, low_confidence: float) -> str:
    """The answer in one line (strategy in words, probability, low-confidence badge), then the
    warnings and the notes on unusual views, as HTML for the page."""
    if not result or not result.get("sequence"):
        return ('<div class="answer answer-empty">Upload views or pick an example, then press '
                "<b>Predict</b>: the answer shows here.</div>")
    seq = list(result["sequence"])
    name = result.get("strategy") or strategy_name(seq)
    prob = float(result.get("prob") or 0.0)
    if name:
        title = (f'<span class="answer-name">{escape(name)}</span> '
                 f'<span class="answer-words">{escape(STRATEGY_WORDS[name])}</span>')
    else:
        title = ('<span class="answer-name">No known strategy</span> <span class="answer-words">'
                 "the steps below are none of the seven strategies</span>")
    low = prob < low_confidence
    badge = (f' <span class="badge badge-low" title="below {low_confidence:.0%}: check the '
             'alternatives">low confidence</span>' if low else "")
    version = result.get("model_version")
    meta = " · ".join(x for x in (
        f"<code>{escape(' '.join(seq))}</code>",
        f"model version {version}" if version is not None else "",
        f"{result.get('views')} view(s)" if result.get("views") else "") if x)
    notes = "".join(f"<li>{escape(n)}</li>" for n in result.get("input_notes") or [])
    notes = (f'<div class="answer-notes"><b>What was done to the views</b><ul>{notes}</ul></div>'
             if notes else "")
    return (f'<div class="answer has-answer"><div class="answer-line">{title} '
            f'<span class="answer-prob">{prob:.1%}</span>{badge}</div>'
            f'<div class="answer-meta">{meta}</div>{_unusual(result)}{notes}</div>')


def waiting() -> str:
    """The headline while new views wait for their answer."""
    return ('<div class="answer answer-empty">New views: their answer shows here once the model '
            "has answered. A queue item's comes with it; for an example set or views you "
            "uploaded, press <b>Predict</b> (Alt+P). Accept and Save wait for it.</div>")


def failed(action: str, message: str) -> str:
    """An error written where the answer goes, kept until the next action."""
    return (f'<div class="answer answer-error" role="alert"><b>{escape(action)} failed</b>: '
            f"{escape(message)}</div>")


def not_a_strategy(tokens: list[str]) -> str:
    """The warning for a sequence that is none of the seven strategies ('' when it is one)."""
    if not tokens or strategy_name(tokens):
        return ""
    return (f"'{' '.join(tokens)}' is none of the seven strategies: it is stored as strategy "
            "'other'. Check it is what you meant (Alt+1 to Alt+7 set a whole strategy).")


def sequence_hint(text: str | None) -> str:
    """Under the corrected sequence, as it is edited: which strategy it is, or a warning."""
    tokens = (text or "").split()
    if not tokens:
        return ""
    warn = not_a_strategy(tokens)
    if warn:
        return f'<div class="hint hint-warn" role="status">⚠ {escape(warn)}</div>'
    name = strategy_name(tokens)
    return (f'<div class="hint" role="status">= <b>{escape(name)}</b>: '
            f"{escape(STRATEGY_WORDS[name])}</div>")
