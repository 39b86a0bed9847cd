"""The app's handlers as plain functions of an :class:`AppContext` (unit-testable by import).

Each returns plain data (dicts keyed by output name), ``predict`` its typed
:class:`~grasp_demo.app.answer.Answered`; ``wiring.py`` maps them onto components. User
mistakes raise ``gr.Error`` with a message saying what was wrong and what to do.
"""

from __future__ import annotations

import time

import gradio as gr
import numpy as np

from ..inference import Answer, Prediction
from ..spec import MAX_PRIMITIVES, MEANINGS, PRIMITIVES, STRATEGIES
from . import corrections, predictions, render
from .answer import LOW_CONFIDENCE, Answered, input_notes, not_a_strategy
from .checks import whole_number
from .context import AppContext
from .engine import Engine
from .images import UploadError, View, read_views
from .store import StoreError

WHOLE = "whole sequence"
SALIENCY = "View-pooled saliency"
EDIT_OPS = ("replace", "insert before", "append", "remove", "move up", "move down")
STEP_COLUMNS = ["step", "token", "meaning", "probability"]
ALT_COLUMNS = ["rank", "strategy", "sequence", "probability"]


def fail(exc: Exception | str) -> gr.Error:
    """A gr.Error carrying a plain message (never a traceback)."""
    return gr.Error(str(exc), print_exception=False)


def parse_tokens(text: str | list | None, what: str = "the corrected sequence") -> list[str]:
    """A sequence given as "tok tok" (or a list) -> checked tokens; raises gr.Error."""
    toks = text if isinstance(text, list) else str(text or "").split()
    try:
        return corrections.check_tokens([str(t) for t in toks], what)
    except ValueError as exc:
        raise fail(exc) from exc


def load_views(files) -> list[View]:
    try:
        return read_views(files)
    except UploadError as exc:
        raise fail(exc) from exc


def engine_of(ctx: AppContext) -> Engine:
    ctx.registry.refresh()
    engine = ctx.registry.engine
    if engine is None:
        raise fail(f"no model is loaded ({ctx.registry.load_error}); an admin must install the "
                   "weights or roll back to a version that loads")
    return engine


def model_missing(ctx: AppContext) -> str | None:
    """The page's note when no model is loaded (what to do), else None."""
    if ctx.registry.load_error is None:
        return None
    return (f"**No model is loaded**: {ctx.registry.load_error}. Install the weights (see the "
            "README) or ask an admin to roll back.")


def identify(ctx: AppContext, request, typed: str | None, admin: bool = False) -> str:
    try:
        name, is_admin = ctx.identify(request, typed)
    except ValueError as exc:
        raise fail(exc) from exc
    if admin and not is_admin:
        raise fail(f"{name} is not an admin; ask an admin to do this")
    return name


# --------------------------------------------------------------------------- demo


def preview(files) -> list[tuple[np.ndarray, str]]:
    """The uploaded views as a gallery, in upload order, captioned with what they are: gray, at
    their own size (the page scales them up without smoothing), so a queue item's six views cost
    the server and the browser a sixth of what upscaled RGB copies did."""
    if not files:
        return []
    views = load_views(files)
    return [(render.fit(v.gray), f"view {k + 1} · {v.width}×{v.height}")
            for k, v in enumerate(views)]


def step_rows(best: Answer) -> list[list]:
    """The Generated sequence table: one row per step, then the stop decision."""
    rows = [[k + 1, t, MEANINGS[t], f"{p:.1%}"]
            for k, (t, p) in enumerate(zip(best.tokens, best.token_probs))]
    rows.append([len(best.tokens) + 1, "<eos>", "stop: the strategy is complete",
                 f"{best.token_probs[-1]:.1%}"])
    return rows


def alternative_rows(pred: Prediction) -> list[list]:
    """The Top alternatives table, best first."""
    return [[k + 1, a.strategy or "other", " ".join(a.tokens), f"{a.prob:.1%}"]
            for k, a in enumerate(pred.sequences)]


def baseline_line(base: Answer | None) -> str:
    """The line under the alternatives: the image-blind baseline's answer."""
    base_txt = ("no baseline is stored with this model" if base is None else
                f"**{' '.join(base.tokens)}** ({base.strategy or 'other'}, "
                f"p = {base.prob:.1%}); it never looks at the images, so a model that beats it "
                "is using them")
    return f"Image-blind baseline: {base_txt}"


def info_line(a: Answered) -> str:
    """The info line: which model version answered, how fast, and a low-confidence warning."""
    return (f"Answered by **model version {a.version}** in {a.prediction.ms:.0f} ms of model "
            f"time ({a.total_ms:.0f} ms in all) for {a.views} view(s)."
            + confidence_note(a.best.prob))


def _saliency(grays: list[np.ndarray], heat: list[np.ndarray]) -> np.ndarray:
    """Every view with its heat map, side by side in upload order, as one picture."""
    return render.grid([render.overlay(g, h) for g, h in zip(grays, heat)],
                       [f"view {k + 1}" for k in range(len(grays))],
                       scale="Grad-CAM, on one scale for all views")


def token_choices(tokens: list[str]) -> list[str]:
    """What the 'explain' selector offers: the whole sequence or one of its steps."""
    return [WHOLE] + [f"{k + 1}. {t}" for k, t in enumerate(tokens)] + \
        [f"{len(tokens) + 1}. <eos> (stop)"]


def confidence_note(prob: float) -> str:
    """A warning for the info line when the answer's probability is below LOW_CONFIDENCE."""
    if prob >= LOW_CONFIDENCE:
        return ""
    return (f" **Low confidence** (p = {prob:.1%}, below {LOW_CONFIDENCE:.0%}): the model is "
            "unsure, or several strategies may suit this object and share the probability; check "
            "this answer and its alternatives against the views before accepting it.")


def predict(ctx: AppContext, files, beam: int = 3, n_best: int = 3) -> Answered:
    """Run the model on 1..12 views: the sequence, its alternatives and the baseline's answer,
    recorded server-side under the answer's ``prediction_id``.

    The pictures (pseudo-colour, saliency, view shares) come from :func:`visualize`, which the
    page runs right after: an API caller who wants the answer does not pay for drawing them.
    """
    t0 = time.perf_counter()
    views = load_views(files)
    engine = engine_of(ctx)
    pred = engine.predict([v.gray for v in views], beam=int(beam or 3), n_best=int(n_best or 3))
    best = pred.best
    try:  # remembered server-side, so a save can be bound to exactly these views
        pid = predictions.record(ctx.store, views, best.tokens, best.prob, pred.version)
    except StoreError as exc:
        raise fail(exc) from exc
    return Answered(pred, views=len(views), total_ms=(time.perf_counter() - t0) * 1000,
                    prediction_id=pid, input_notes=tuple(input_notes(views, engine.size)))


def bound(ctx: AppContext, files, prediction_id: str | None) -> bool:
    """Whether the answer ``prediction_id`` was predicted on exactly these views (the page arms
    Accept and Save only then)."""
    try:
        views = read_views(files)
    except UploadError:
        return False
    return predictions.matches(ctx.store, prediction_id, views)


def _explained(ctx: AppContext, files, sequence: str, choice: str | None,
               pseudo: bool = False) -> dict:
    if not (sequence if isinstance(sequence, list) else (sequence or "").split()):
        raise fail("there is no sequence to explain yet; press Predict first")
    tokens = parse_tokens(sequence)
    views = load_views(files)
    choices = token_choices(tokens)
    choice = choice or WHOLE
    if choice not in choices:
        raise fail(f"{choice!r} is not a step of {' '.join(tokens)}; pick one from the list")
    index = None if choice == WHOLE else choices.index(choice) - 1
    engine = engine_of(ctx)
    inputs = engine.inputs([v.gray for v in views])  # cropped and resized once for the event
    heat, share = engine.explain(inputs, tokens, index)
    label = WHOLE if index is None else f"token {choice}"
    effects = engine.view_effects(inputs, tokens, index)
    what = "the whole sequence" if index is None else choice.split(". ", 1)[1].split(" ")[0]
    out = {"saliency": _saliency(inputs, heat), "saliency_label": f"{SALIENCY}: {label}",
           "share": render.effects_frame(effects),
           "effects": None if effects is None else [float(e) for e in effects],
           "effects_label": (f"Drop in log p({what}) when each view is left out" if effects
                             is not None else "One view: there is no other view to leave out"),
           "shares": [float(s) for s in share]}
    if pseudo:
        colored = engine.colorize(inputs)
        out["pseudo"] = render.grid([render.upscale(p) for p in colored],
                                    [f"view {k + 1}" for k in range(len(colored))])
    return out


def explain(ctx: AppContext, files, sequence: str, choice: str | None) -> dict:
    """Saliency for the whole sequence or one selected token, and the view shares."""
    return _explained(ctx, files, sequence, choice)


def visualize(ctx: AppContext, files, sequence: str) -> dict:
    """The pictures of a prediction: pseudo-coloured views, whole-sequence saliency, view shares."""
    return _explained(ctx, files, sequence, WHOLE, pseudo=True)


def examples(ctx: AppContext) -> list[str]:
    """Names of the example sets (folders of ``examples/`` holding a manifest)."""
    root = ctx.examples_dir
    return sorted(p.parent.name for p in root.glob("*/manifest.jsonl")) if root.is_dir() else []


def example_files(ctx: AppContext, name: str) -> list[str]:
    """The view files of an example set, in manifest order."""
    from ..data.dataset_io import DatasetError, read_manifest
    if name not in examples(ctx):
        raise fail(f"no example set {name!r}; choose one of {', '.join(examples(ctx))}")
    folder = ctx.examples_dir / name
    try:
        rec = read_manifest(folder)[0]
    except DatasetError as exc:
        raise fail(exc) from exc
    return [str(folder / v) for v in rec.views]


def handed_views(ctx: AppContext, key: str | None) -> tuple[list[str] | None, str | None]:
    """The files of the views the front page handed over under ``key`` (``?views=``), or the
    note saying they are gone; (None, None) without a key."""
    if not key:
        return None, None
    handed = ctx.handoffs.get(key)
    if handed is None:
        minutes = ctx.handoffs.ttl / 60
        return None, (f"**The views handed over from the front page are gone**: they are kept "
                      f"{minutes:.0f} minutes, and not after the app restarts. Add them here "
                      "again, or answer them on the front page once more.")
    return ctx.outbox.hand_bytes([(v.name, v.data) for v in handed]), None


# --------------------------------------------------------------------------- correcting


def edit_sequence(sequence: str, op: str, step: int | float | None, token: str | None) -> str:
    """Apply one edit to a sequence of vocabulary tokens; step is 1-based."""
    toks = (sequence or "").split()
    if op not in EDIT_OPS:
        raise fail(f"unknown edit {op!r}; choose one of {', '.join(EDIT_OPS)}")
    if op in ("replace", "insert before", "append") and token not in PRIMITIVES:
        raise fail(f"choose a token from the list ({', '.join(PRIMITIVES)})")
    if op == "append":
        toks.append(token)
    else:
        i = int(step or 0) - 1
        if not 0 <= i < len(toks):
            raise fail(f"step {int(step or 0)} does not exist; choose 1 to {len(toks)}"
                       if toks else "the sequence is empty; use 'append' to add a step")
        if op == "replace":
            toks[i] = token
        elif op == "insert before":
            toks.insert(i, token)
        elif op == "remove":
            toks.pop(i)
        elif op == "move up":
            if i == 0:
                raise fail("step 1 is already first; nothing moved")
            toks[i - 1], toks[i] = toks[i], toks[i - 1]
        elif op == "move down":
            if i == len(toks) - 1:
                raise fail(f"step {i + 1} is already last; nothing moved")
            toks[i + 1], toks[i] = toks[i], toks[i + 1]
    if len(toks) > MAX_PRIMITIVES:
        raise fail(f"a sequence has at most {MAX_PRIMITIVES} steps; remove one first")
    return " ".join(toks)


def set_strategy(name: str) -> str:
    """The tokens of a known strategy (a quick way to replace the whole sequence)."""
    if name not in STRATEGIES:
        raise fail(f"unknown strategy {name!r}; choose one of {', '.join(STRATEGIES)}")
    return " ".join(STRATEGIES[name])


def save_correction(ctx: AppContext, request, files, predicted: str, corrected: str,
                    annotator: str, note: str = "", model_version=None,
                    session_item: int | None = None, prediction_id: str | None = None) -> dict:
    """Store the views and the correction in one transaction; returns its id and a message.

    With ``prediction_id`` (what ``predict`` returned) the views must be the ones predicted on,
    and the predicted sequence, its probability and the model version come from the server's
    record of that prediction; ``predicted`` and ``model_version`` are then ignored. A queue save
    (``session_item``) must carry that item's own views.
    """
    user = identify(ctx, request, annotator)
    pid = (prediction_id or "").strip() or None
    pred = parse_tokens(predicted, "the predicted sequence") if predicted and not pid else []
    if not pred and not pid:
        raise fail("there is no prediction to correct; press Predict first")
    corr = parse_tokens(corrected)
    views = load_views(files)
    note = (note or "").strip()
    if len(note) > 2000:
        raise fail("the note is longer than 2000 characters; shorten it")
    prob = None
    try:
        if pid:  # the server's record decides; the caller's version is ignored
            rec = predictions.check(ctx.store, pid, views)
            pred, prob, version = rec.sequence, rec.prob, rec.model_version
        else:
            version = (None if model_version in (None, "") else
                       ctx.registry.get(whole_number(model_version, "model version")).id)
        if session_item is not None:
            predictions.check_item(ctx.store, int(session_item), views)
        cid = corrections.save(ctx.store, views, predicted=pred, corrected=corr, annotator=user,
                     note=note, model_version=version, session_item=session_item,
                     predicted_prob=prob, prediction_id=pid)
    except (StoreError, ValueError) as exc:
        raise fail(exc) from exc
    verb = "accepted the prediction" if pred == corr else "saved a correction"
    warn = not_a_strategy(corr)
    return {"id": cid, "message": f"{user} {verb} as record {cid}." + (f" {warn}" if warn else "")}


def filters(annotator: str = "", version=None, strategy: str = "", review: str = ""
            ) -> corrections.Filters:
    try:
        v = None if version in (None, "", "any") else whole_number(version, "model version")
    except ValueError as exc:
        raise fail(f"the filter's {exc}") from exc
    if strategy and strategy not in (*STRATEGIES, "other"):
        raise fail(f"strategy {strategy!r}: choose one of {', '.join(STRATEGIES)} or other")
    if review and review not in corrections.REVIEWS:
        raise fail(f"review {review!r}: choose one of {', '.join(corrections.REVIEWS)}")
    return corrections.Filters(annotator=(annotator or "").strip(), model_version=v,
                     strategy=strategy or "", review=review or "")


def list_corrections(ctx: AppContext, annotator: str = "", version=None, strategy: str = "",
                     review: str = "") -> list[list]:
    """The corrections table (newest first) as rows of corrections.COLUMNS."""
    found = corrections.rows(ctx.store, filters(annotator, version, strategy, review))
    return [[r[k] for k in corrections.COLUMNS] for r in found]


def undo(ctx: AppContext, request, annotator: str) -> str:
    return undo_reopening(ctx, request, annotator)[0]


def undo_reopening(ctx: AppContext, request, annotator: str
                   ) -> tuple[str, int, corrections.Reopened | None]:
    """``undo``'s message, the record undone and the queue item it reopens (if any)."""
    user = identify(ctx, request, annotator)
    try:
        cid, reopened = corrections.undo_last(ctx.store, user)
    except StoreError as exc:
        raise fail(exc) from exc
    again = " Its work-queue item is open again." if reopened else ""
    return f"Undid record {cid} (the last one {user} saved).{again}", cid, reopened


def delete(ctx: AppContext, request, annotator: str, cid) -> str:
    user = identify(ctx, request, annotator)
    try:
        _, admin = ctx.identify(request, annotator)
        corrections.delete(ctx.store, whole_number(cid, "record id"), user, admin=admin)
    except (StoreError, ValueError) as exc:
        raise fail(exc) from exc
    return f"Deleted record {int(cid)}."


def review(ctx: AppContext, request, annotator: str, cid, decision: str) -> str:
    user = identify(ctx, request, annotator)
    try:
        corrections.review(ctx.store, whole_number(cid, "record id"), user, decision)
    except (StoreError, ValueError) as exc:
        raise fail(exc) from exc
    return f"Record {int(cid)} marked {decision} by {user}."


def export(ctx: AppContext, request, annotator: str, name: str, flt: corrections.Filters) -> dict:
    """Export matching corrections as a dataset folder, a CSV and a zip in the user's own
    export folder; hands the user copies of the zip and the CSV."""
    user = identify(ctx, request, annotator)
    try:
        folder, csv_path, zip_path = corrections.export(ctx.store, (name or "").strip(), flt,
                                                        user=user)
        files = ctx.outbox.hand([zip_path, csv_path])
    except (StoreError, ValueError) as exc:
        raise fail(exc) from exc
    n = sum(1 for _ in open(folder / "manifest.jsonl", encoding="utf-8"))
    return {"files": files, "folder": str(folder),
            "message": f"Exported {n} correction(s) to {folder} (and {csv_path.name}, "
                       f"{zip_path.name})."}
