"""Events of the page: each handler mapped onto components, each event with an ``api_name``.

Every action that can fail writes its message inline (``inline.catching`` + ``.failure``): the
headline for Predict, Status for saves, Progress for the queue, the tab's own line elsewhere.
"""

from __future__ import annotations

import json
import time
from types import SimpleNamespace

import gradio as gr

from . import admin, handlers, records, sessions
from .answer import LOW_CONFIDENCE, Answered, failed, headline, sequence_hint, waiting
from .context import AppContext
from .inline import Errors, catching, clears, says
from .texts import TABS, VIEWS_CHANGED, clear_answer_js, load_gate_js

PRIVATE = dict(api_visibility="private")
UNDOC = dict(api_visibility="undocumented")
EMPTY = headline(None, LOW_CONFIDENCE)
PICTURES_AFTER_S = 0.8  # a queue item's explanations are drawn once it is this long unsaved


def answer_outputs(w: SimpleNamespace) -> list:
    """What a change of views clears, in ``texts.clear_answer_js``'s order."""
    return [w.predicted, w.corrected, w.prediction_id, w.version, w.info, w.result, w.steps,
            w.alternatives, w.markov, w.pseudo, w.saliency, w.share, w.headline, w.accept_btn,
            w.save_btn]


def cleared_answer() -> tuple:
    """The server-side twin of ``clear_answer_js`` (same outputs, same values)."""
    off = gr.update(interactive=False)
    return ("", "", "", None, VIEWS_CHANGED, None,
            gr.update(value={"headers": handlers.STEP_COLUMNS, "data": []}),
            gr.update(value={"headers": handlers.ALT_COLUMNS, "data": []}), "", None, None, None,
            waiting(), off, off)


class Page:
    """One page's wiring: the context, its components, and the inline-error store."""

    def __init__(self, ctx: AppContext, w: SimpleNamespace) -> None:
        self.ctx, self.w, self.errors = ctx, w, Errors()

    def on(self, listener, fn, inputs, outputs, *, event: str, shown_in, fmt, **kw):
        """``listener(fn, ...)`` with its errors written into ``shown_in`` (formatted by
        ``fmt``) until the next action; returns the event for chaining."""
        ev = listener(catching(self.errors, event, fn), inputs, outputs, **kw)
        ev.failure(self.errors.shown(event, fmt), None, shown_in, queue=False, **PRIVATE)
        return ev

    def listing(self, annotator, version, strategy, review):
        return handlers.list_corrections(self.ctx, annotator, version, strategy, review)

    def list_on(self, listener, **kw):
        """The corrections table listed again on ``listener``, a refused filter written in
        the tab's line."""
        return self.on(listener, self.listing, _filters(self.w), self.w.table, event="list",
                       shown_in=self.w.table_msg, fmt=says("Not listed"), **kw)


def _guard(ctx: AppContext, w: SimpleNamespace):
    """Accept and Save are disabled the moment the views change (in the browser, no round
    trip) and armed again only once an answer made on the views now shown is in."""
    clear_js = clear_answer_js(handlers.STEP_COLUMNS, handlers.ALT_COLUMNS, waiting())
    cleared = answer_outputs(w)

    def clear_on(event_listener) -> None:
        event_listener(None, None, cleared, js=clear_js, queue=False)

    def arm(files, prediction_id):
        if not prediction_id:  # no answer came (an empty queue, no deep link): nothing to arm
            return tuple(gr.skip() for _ in cleared)
        if handlers.bound(ctx, files, prediction_id):
            on = gr.update(interactive=True)
            return (*(gr.skip() for _ in cleared[:-2]), on, on)
        return cleared_answer()  # the views changed while the model answered

    def arm_after(event):
        return event.success(arm, [w.views, w.prediction_id], cleared, queue=False, **PRIVATE)
    return clear_on, arm_after


def _effects_plot(o: dict):
    """The view-effects bar plot, titled for the step it explains, views in upload order."""
    order = list(o["share"]["view"])
    return gr.BarPlot(value=o["share"], title=o["effects_label"], sort=order or None)


def shown(a: Answered) -> tuple:
    """One answer as the predict event's outputs (``outs`` of ``_wire_demo``, in order)."""
    return (a.to_json(), handlers.info_line(a), handlers.step_rows(a.best),
            handlers.alternative_rows(a.prediction), handlers.baseline_line(a.prediction.markov),
            a.predicted, a.predicted, a.version,
            gr.update(choices=handlers.token_choices(a.best.tokens), value=handlers.WHOLE),
            a.prediction_id, gr.update(visible=True))


def _wire_demo(page: Page):
    ctx, w = page.ctx, page.w
    clear_on, arm_after = _guard(ctx, w)

    def predict(files, beam, n_best):
        return shown(handlers.predict(ctx, files, beam, n_best))

    def visualize(files, predicted):
        o = handlers.visualize(ctx, files, predicted)
        return o["pseudo"], o["saliency"], _effects_plot(o)

    def explain(files, predicted, choice):
        o = handlers.explain(ctx, files, predicted, choice)
        return o["saliency"], _effects_plot(o)

    # prediction_id tenth: callers that read the first nine outputs keep working; the details
    # column, shown with the first answer, is a layout, which the API's outputs leave out
    outs = [w.result, w.info, w.steps, w.alternatives, w.markov, w.predicted, w.corrected,
            w.version, w.explain_token, w.prediction_id, w.details]
    pictures = [w.pseudo, w.saliency, w.share]
    to_headline = lambda message: failed("Predict", message)

    def queue_pictures(files, predicted, item):
        if item in (None, "") or not predicted:  # the queue is empty: nothing new to draw
            return tuple(gr.skip() for _ in pictures)
        return visualize(files, predicted)

    def item_pictures(files, predicted, item):
        """A queue item's pictures, drawn once it has been on screen for PICTURES_AFTER_S
        unsaved: a keyboard annotator who saves at once pays nothing for them (in the browser,
        drawing them cost about as much as the rest of an item), and pictures of an item that
        was saved, skipped or left meanwhile never arrive beside the next one."""
        skip = tuple(gr.skip() for _ in pictures)
        if item in (None, "") or not predicted:
            return skip
        time.sleep(PICTURES_AFTER_S)
        if not sessions.still_open(ctx.store, item):
            return skip
        out = visualize(files, predicted)
        return out if sessions.still_open(ctx.store, item) else skip

    def answer_then_pictures(event, queue_item=None, name: str = "prefill_pictures",
                             arm: bool = True, later: bool = False):
        """Once an answer is in: its headline, Accept and Save armed if it is for the views
        shown (``arm``: unless the event did both), and its pictures (a second event: the answer
        shows first; ``later``: a queue item's, see ``item_pictures``)."""
        if arm:
            event.success(lambda result: headline(result, LOW_CONFIDENCE), w.result,
                          w.headline, queue=False, **PRIVATE)
            arm_after(event)
        if queue_item is None:
            return page.on(event.success, visualize, [w.views, w.predicted], pictures,
                           event="visualize", shown_in=w.info,
                           fmt=says("Drawing the explanations failed"), api_name="visualize",
                           concurrency_limit=2)
        return event.success(item_pictures if later else queue_pictures,
                             [w.views, w.predicted, queue_item], pictures,
                             api_name=name, concurrency_limit=4, **UNDOC)

    # the gallery is on the page while there are views (in the browser, no round trip)
    w.views.change(None, w.views, w.gallery, queue=False,
                   js="(files) => ({__type__: 'update', visible: !!(files && files.length)})")
    # a refused upload (not an image, too many views) says so in the answer's place at once
    page.on(w.views.change, handlers.preview, w.views, w.gallery, event="preview",
            shown_in=w.headline, fmt=lambda message: failed("Reading the views", message),
            api_name="preview")
    # what the user does to the views; views the server sets (an example, a queue item) come
    # after a press that cleared already, or with their own answer
    for listener in (w.views.upload, w.views.clear, w.views.delete):
        clear_on(listener)
    for btn in (w.next_btn, w.skip_btn, w.back_btn):
        clear_on(btn.click)  # at the press already, before the next item's views arrive

    page.on(w.example.change, lambda name: handlers.example_files(ctx, name), w.example, w.views,
            event="example", shown_in=w.headline, fmt=to_headline, api_name="load_example")
    for name, btn in w.example_btns.items():
        clear_on(btn.click)
        btn.click(lambda n=name: handlers.example_files(ctx, n), None, w.views,
                  api_name=f"example_{name}", **UNDOC)
    cleared = w.predict_btn.click(lambda: (None, None, None), None, pictures, queue=False,
                                  **PRIVATE)
    answer_then_pictures(page.on(cleared.then, predict, [w.views, w.beam, w.n_best], outs,
                                 event="predict", shown_in=w.headline, fmt=to_headline,
                                 api_name="predict", concurrency_limit=2))
    page.on(w.explain_token.input, explain, [w.views, w.predicted, w.explain_token],
            [w.saliency, w.share], event="explain", shown_in=w.info,
            fmt=says("Explaining failed"), api_name="explain", concurrency_limit=2)

    def explain_row(files, predicted, evt: gr.SelectData):
        choices = handlers.token_choices(handlers.parse_tokens(predicted))
        choice = choices[min(int(evt.index[0]) + 1, len(choices) - 1)]
        return (choice, *explain(files, predicted, choice))

    page.on(w.steps.select, explain_row, [w.views, w.predicted],
            [w.explain_token, w.saliency, w.share], event="explain", shown_in=w.info,
            fmt=says("Explaining failed"), api_name="explain_row", concurrency_limit=2,
            **UNDOC)
    return predict, outs, answer_then_pictures


def _filters(w: SimpleNamespace) -> list:
    return [w.f_annotator, w.f_version, w.f_strategy, w.f_review]


def _queue_line(ctx: AppContext, session_id, trail):
    """Progress and the session list once a save is in (both unchanged for a non-queue save)."""
    o = admin.after_save(ctx, session_id, trail)
    if o is None:
        return gr.skip(), gr.skip()
    return o["progress"], gr.update(choices=o["choices"], value=session_id)


def _wire_correct(page: Page) -> None:
    ctx, w = page.ctx, page.w

    def save(files, predicted, corrected, annotator, note, model_version, item,
             prediction_id=None, request: gr.Request = None):
        o = handlers.save_correction(ctx, request, files, predicted, corrected, annotator, note,
                              model_version, item, prediction_id)
        return o["message"], o["id"], None

    to_status = says("Not done")
    for ev in (page.on(w.edit_btn.click, handlers.edit_sequence,
                       [w.corrected, w.op, w.step, w.token], w.corrected, event="edit",
                       shown_in=w.status, fmt=to_status, api_name="edit_step"),
               page.on(w.strategy.input, handlers.set_strategy, w.strategy, w.corrected,
                       event="strategy", shown_in=w.status, fmt=to_status,
                       api_name="use_strategy")):
        ev.success(clears("Not done"), w.status, w.status, queue=False, **PRIVATE)
    for name, btn in w.strategy_btns.items():  # in the browser: no round trip for a key press
        btn.click(None, None, w.corrected, js=f"() => {json.dumps(handlers.set_strategy(name))}",
                  queue=False)
    w.corrected.change(sequence_hint, w.corrected, w.hint, queue=False, **PRIVATE)

    def accept(predicted):
        return " ".join(handlers.parse_tokens(predicted))

    page.on(w.accept_btn.click, accept, w.predicted, w.corrected, event="accept",
            shown_in=w.status, fmt=to_status, api_name="accept")
    def page_save(files, predicted, corrected, annotator, note, model_version, item,
                  prediction_id, session_id, trail, request: gr.Request):
        """The page's Save: the record and the queue's progress line in one server call; the
        note went with the record, so the box is emptied for the next one (a refused save
        keeps it)."""
        out = save(files, predicted, corrected, annotator, note, model_version, item,
                   prediction_id, request)
        return (*out, *_queue_line(ctx, session_id, trail), "")

    fields = [w.views, w.predicted, w.corrected, w.annotator, w.note, w.version, w.item,
              w.prediction_id]
    page.on(w.save_btn.click, page_save, [*fields, w.session, w.trail],
                    [w.status, w.last_id, w.item, w.progress, w.session, w.note], event="save",
                    shown_in=w.status, fmt=says("Not saved"), concurrency_limit=8, **PRIVATE)
    # the table is refreshed when its tab is opened, not after every save: re-sending every
    # row to a hidden table at each save slowed the queue as the records grew
    page.list_on(w.tab_table.select, api_name="refresh_on_open", **UNDOC)
    page.on(w.save_api.click, save, fields, [w.status, w.last_id, w.item], event="save_api",
            shown_in=w.status, fmt=says("Not saved"), api_name="save_correction",
            concurrency_limit=8)

    def undo(annotator, request: gr.Request):
        return handlers.undo(ctx, request, annotator)

    def page_undo(annotator, prediction_id, session_id, trail, request: gr.Request):
        """The page's Undo: when the record undone is the one of the answer shown (a queue
        item just saved), the item is bound again, so the next Save does it anew."""
        message, cid, reopened = handlers.undo_reopening(ctx, request, annotator)
        if reopened is None:  # a save outside the queue: the item and the progress stay
            return message, gr.skip(), gr.skip(), gr.skip()
        shown = bool(prediction_id) and reopened.prediction_id == prediction_id
        o = admin.after_undo(ctx, session_id, trail, cid, shown)
        return (message, reopened.item if shown else gr.skip(),
                *((o["progress"], gr.update(choices=o["choices"], value=session_id)) if o
                  else (gr.skip(), gr.skip())))

    page.list_on(page.on(w.undo_btn.click, page_undo,
                         [w.annotator, w.prediction_id, w.session, w.trail],
                         [w.status, w.item, w.progress, w.session], event="undo",
                         shown_in=w.status, fmt=says("Nothing undone"), **PRIVATE).success,
                 **PRIVATE)
    page.list_on(page.on(w.undo_api.click, undo, w.annotator, w.status, event="undo_api",
                         shown_in=w.status, fmt=says("Nothing undone"), api_name="undo").success,
                 api_name="refresh_after_undo", **UNDOC)
    page.list_on(w.list_btn.click, api_name="list_corrections").success(
        clears("Not listed"), w.table_msg, w.table_msg, queue=False, **PRIVATE)


def _wire_table(page: Page) -> None:
    ctx, w = page.ctx, page.w

    def review(decision):
        def fn(annotator, record_id, request: gr.Request):
            return handlers.review(ctx, request, annotator, record_id, decision)
        return fn

    def export(annotator, name, filter_annotator, filter_version, filter_strategy,
               filter_review, request: gr.Request):
        flt = handlers.filters(filter_annotator, filter_version, filter_strategy, filter_review)
        o = handlers.export(ctx, request, annotator, name, flt)
        return o["files"], o["message"]

    def delete(annotator, record_id, request: gr.Request):
        return handlers.delete(ctx, request, annotator, record_id)

    def pick(evt: gr.SelectData):
        """A click on a row picks its record (its id in Record id, its views beside)."""
        row = evt.row_value or []
        if not row:
            return gr.skip(), gr.skip()
        files = records.record_views(ctx, None, "", int(row[0]), check=False)
        return int(row[0]), [(f, f"view {k + 1}") for k, f in enumerate(files)]

    w.table.select(pick, None, [w.record, w.record_views], queue=False, **PRIVATE)
    to_msg = says("Not done")
    actions = [(w.delete_btn, delete, "delete_correction", "refresh_after_delete"),
               (w.accept_rec, review("accepted"), "review_accept", "refresh_after_accept"),
               (w.reject_rec, review("rejected"), "review_reject", "refresh_after_reject")]
    for btn, fn, api, refresh in actions:
        page.list_on(page.on(btn.click, fn, [w.annotator, w.record], w.table_msg, event=api,
                             shown_in=w.table_msg, fmt=to_msg, api_name=api).success,
                     api_name=refresh, **UNDOC)
    page.on(w.export_btn.click, export, [w.annotator, w.export_name, *_filters(w)],
            [w.export_files, w.table_msg], event="export", shown_in=w.table_msg,
            fmt=says("Not exported"), api_name="export")


def _wire_queue(page: Page, predict, outs: list, answer_then_pictures) -> None:
    """Next / Skip / Back. On the page one event serves the item and its answer together, with
    Accept and Save armed, so views and answer come from one server call (one round trip, and
    bound by construction); the API's next_item / skip_item / back_item return the item only."""
    ctx, w = page.ctx, page.w
    moves = {
        "next_item": lambda ann, sid, item, trail, req: admin.next_item(ctx, req, ann, sid,
                                                                        trail),
        "skip_item": lambda ann, sid, item, trail, req: admin.skip_item(ctx, req, ann, sid,
                                                                        item, trail),
        "back_item": lambda ann, sid, item, trail, req: admin.back_item(ctx, req, ann, sid,
                                                                        item, trail)}

    def served(o: dict, session_id) -> tuple:
        return (o["files"], o["item"], o["progress"], o["trail"],
                gr.update(choices=o["choices"], value=session_id))

    def api(kind: str):
        def fn(annotator, session_id, item, trail, request: gr.Request):
            o = moves[kind](annotator, session_id, item, trail, request)
            return served(o, session_id)
        return fn

    def page_move(kind: str):
        def fn(annotator, session_id, item, trail, beam, n_best, request: gr.Request):
            o = moves[kind](annotator, session_id, item, trail, request)
            if o["item"] is None:  # the queue is empty: the page stays cleared
                off = gr.update(interactive=False)
                return (*served(o, session_id), *(gr.skip() for _ in outs), EMPTY, off, off,
                        gr.skip())
            answer = predict(o["files"], beam, n_best)
            on = gr.update(interactive=True)
            return (*served(o, session_id), *answer, headline(answer[0], LOW_CONFIDENCE),
                    on, on, "")  # a new item starts without the last one's note
        return fn

    def import_session(annotator, folder, name, request: gr.Request,
                       progress=gr.Progress()):
        o = admin.import_session(ctx, request, annotator, folder, name, progress)
        return gr.update(choices=o["choices"], value=o["id"]), o["message"]

    # the sessions as they are when the tab is opened (imported, or worked on, since the page)
    w.tab_queue.select(lambda: gr.update(choices=admin.session_choices(ctx)), None, w.session,
                       show_progress="hidden", **PRIVATE)
    # views uploaded by hand are not the queue item any more: saving must not mark it done
    w.views.upload(lambda: None, None, w.item, api_name="leave_item", **UNDOC)
    moved = [w.views, w.item, w.progress, w.trail, w.session]
    inputs = [w.annotator, w.session, w.item, w.trail]
    for btn, kind in ((w.next_btn, "next_item"), (w.skip_btn, "skip_item"),
                      (w.back_btn, "back_item")):
        ev = page.on(btn.click, page_move(kind), [*inputs, w.beam, w.n_best],
                     [*moved, *outs, w.headline, w.accept_btn, w.save_btn, w.note], event=kind,
                     shown_in=w.progress, fmt=says("Not moved"), concurrency_limit=4,
                     **PRIVATE)
        answer_then_pictures(ev, w.item, name=f"pictures_{kind}", arm=False, later=True)
        page.on(w.queue_api.click, api(kind), inputs, moved, event=f"api_{kind}",
                shown_in=w.progress, fmt=says("Not moved"), api_name=kind)
    page.on(w.import_btn.click, import_session, [w.annotator, w.folder, w.session_name],
            [w.session, w.progress], event="import", shown_in=w.progress,
            fmt=says("Not imported"), api_name="import_session", show_progress="minimal")


def _status_outputs(w: SimpleNamespace) -> list:
    """What ``_status`` fills, in its order."""
    return [w.retrain_line, w.comparison, w.versions, w.job, w.timer]


def _status(ctx: AppContext):
    o = admin.retrain_status(ctx)
    return (o["line"], o["comparison"], admin.versions_table(ctx), o["job"],
            gr.Timer(active=o["running"]))


def _progress(ctx: AppContext):
    """The progress bar (with the time left) and the loss plot of the latest job."""
    import pandas as pd

    o = admin.retrain_status(ctx)
    bar = o["bar"]
    if bar is None:
        html = ""
    else:
        eta = bar["eta_s"]
        left = "" if eta is None else f" · about {eta:.0f} s left" if eta < 120 else \
            f" · about {eta / 60:.0f} min left"
        if o["running"] and bar["fraction"] >= 1:  # the steps are done, the verdict is not
            left = " · now scoring the new model against the old one"
        pct = 100 * bar["fraction"]
        html = (f'<div class="bar" role="progressbar" aria-valuenow="{pct:.0f}" '
                f'aria-valuemin="0" aria-valuemax="100"><div style="width:{pct:.1f}%"></div>'
                f"</div><div>{pct:.0f} % of the training steps{left}</div>")
    losses = o["losses"]
    plot = gr.update(visible=bool(losses), value=pd.DataFrame(losses, columns=["step", "loss"])
                     if losses else None)
    return html, plot


def _wire_retrain(page: Page) -> None:
    ctx, w = page.ctx, page.w

    def retrain(annotator, epochs, n_generated, accepted_only, lr, again=False,
                request: gr.Request = None):
        admin.retrain(ctx, request, annotator, epochs, n_generated, accepted_only, lr, again)
        return _status(ctx)

    def promote(annotator, version, confirm=False, request: gr.Request = None):
        return admin.promote(ctx, request, annotator, version, confirm), admin.versions_table(ctx)

    def rollback(annotator, version, request: gr.Request):
        return admin.rollback(ctx, request, annotator, version), admin.versions_table(ctx)

    def cancel(annotator, request: gr.Request):
        return admin.cancel_retrain(ctx, request, annotator)

    status_outs = _status_outputs(w)
    bars = [w.retrain_bar, w.loss_plot]

    def refresh_on(listener, **kw):
        """The status, then the progress bar and the loss plot, on ``listener``."""
        listener(lambda: _status(ctx), None, status_outs, show_progress="hidden", **kw).then(
            lambda: _progress(ctx), None, bars, show_progress="hidden", **PRIVATE)

    # in the order of ``retrain``'s parameters (and of the API's /retrain)
    form = [w.annotator, w.epochs, w.n_generated, w.accepted_only, w.lr, w.again]
    started = page.on(w.retrain_btn.click, retrain, form, status_outs, event="retrain",
                      shown_in=w.retrain_msg, fmt=says("Not started"), api_name="retrain")
    started.success(lambda: _progress(ctx), None, bars, **PRIVATE)
    started.success(lambda: "", None, w.retrain_msg, queue=False, **PRIVATE)
    refresh_on(w.timer.tick, api_name="retrain_status")
    refresh_on(w.tab_retrain.select, **PRIVATE)  # a page left open shows the status as it is
    page.on(w.cancel_btn.click, cancel, w.annotator, w.retrain_msg, event="cancel",
            shown_in=w.retrain_msg, fmt=says("Not cancelled"), api_name="cancel_retrain")
    for btn, fn, inputs, api in ((w.promote_btn, promote, [w.annotator, w.version_no,
                                                           w.promote_anyway], "promote"),
                                 (w.rollback_btn, rollback, [w.annotator, w.version_no],
                                  "rollback")):
        page.on(btn.click, fn, inputs, [w.version_msg, w.versions], event=api,
                shown_in=w.version_msg, fmt=says("Not done"), api_name=api).success(
            lambda: _status(ctx), None, status_outs, **PRIVATE)
    w.versions_btn.click(lambda: admin.versions_table(ctx), None, w.versions,
                         api_name="list_versions")


def _wire_tabs(w: SimpleNamespace) -> None:
    """The workspace (views, answer, editor) belongs to Predict and the queue; it steps aside
    for the corrections table and retraining. (Each tab lists what it shows when it is opened,
    with its other events.)"""
    for tab, show in ((w.tab_predict, True), (w.tab_queue, True), (w.tab_table, False),
                      (w.tab_retrain, False)):
        js = f"() => ({{__type__: 'update', visible: {'true' if show else 'false'}}})"
        tab.select(None, None, w.workspace, js=js, queue=False)


def _admin_only(w: SimpleNamespace) -> list:
    """Controls only an admin can use: hidden from everyone else when there are logins."""
    return [w.import_panel, w.retrain_form, w.delete_btn, w.promote_btn, w.promote_anyway,
            w.rollback_btn]


def _wire_load(page: Page, demo: gr.Blocks, predict, outs, answer_then_pictures) -> None:
    ctx, w = page.ctx, page.w

    def on_load(request: gr.Request):
        user = getattr(request, "username", None) if ctx.auth_on else None
        account = (ctx.users or {}).get(user) if user else None
        if account is not None:
            role = "admin" if account.admin else "annotator"
            who = (gr.update(value=user, visible=False),
                   gr.update(value=f"Logged in as **{user}** ({role})", visible=True),
                   gr.update(visible=True))
        else:
            who = (gr.update(), gr.update(), gr.update())
        show_admin = not ctx.auth_on or (account is not None and account.admin)
        ctx.registry.refresh()
        query = dict(getattr(request, "query_params", {}) or {})
        tab = query.get("tab") if query.get("tab") in TABS else None
        example = query.get("example")
        handed, gone = handlers.handed_views(ctx, query.get("views"))
        info = handlers.model_missing(ctx) or gone or gr.update()
        if handed:  # views from the front page, answered as an example's are
            opened = (handed, f"views:{query['views']}")
        elif example in handlers.examples(ctx):
            opened = (handlers.example_files(ctx, example), example)
        else:
            opened = (gr.skip(), gr.skip())
        return (*who, info, handlers.list_corrections(ctx),
                gr.update(choices=admin.session_choices(ctx)),
                *_status(ctx), *(gr.update(visible=show_admin) for _ in _admin_only(w)),
                gr.Tabs(selected=tab) if tab else gr.skip(),
                gr.update(visible=tab in (None, *TABS[:2])), *opened)

    # a plain load (no logins, no ?tab=, ?example= or ?views=) has nothing for the server to
    # do: the browser's step stops it there, so the page makes no queue call while it is
    # drawn. Each tab lists what it shows when it is opened (``_wire_tabs``)
    demo.load(None, None, None, js=load_gate_js(ctx.auth_on), queue=False).success(
        on_load, None, [w.annotator, w.who, w.logout, w.info, w.table, w.session,
                        *_status_outputs(w), *_admin_only(w), w.tabs, w.workspace, w.views,
                        w.deep_link],
        api_name="page_load", **UNDOC)

    # a deep link to an example (?example=edge) opens with its answer: only such a load sets
    # deep_link (a step after every load kept the page busy for 0.3-0.8 s more)
    answer_then_pictures(page.on(w.deep_link.change, predict, [w.views, w.beam, w.n_best], outs,
                                 event="linked", shown_in=w.headline,
                                 fmt=lambda m: failed("Predict", m), **PRIVATE),
                         w.prediction_id, name="pictures_linked")


def wire(ctx: AppContext, demo: gr.Blocks, w: SimpleNamespace) -> Page:
    """Connect every event of the page; returns the page, for the parts wired elsewhere
    (``records_ui.wire``)."""
    page = Page(ctx, w)
    predict, outs, answer_then_pictures = _wire_demo(page)
    _wire_correct(page)
    _wire_table(page)
    _wire_queue(page, predict, outs, answer_then_pictures)
    _wire_retrain(page)
    _wire_tabs(w)
    _wire_load(page, demo, predict, outs, answer_then_pictures)
    return page
