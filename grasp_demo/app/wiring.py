"""Events of the page: each handler mapped onto components, each event with an ``api_name``."""

from __future__ import annotations

from types import SimpleNamespace

import gradio as gr

from . import admin as A
from . import handlers as H
from .context import AppContext
from .texts import VIEWS_CHANGED, clear_answer_js


def answer_outputs(w: SimpleNamespace) -> list:
    """What a change of views clears, in ``texts.clear_answer_js``'s order."""
    return [w.predicted, w.corrected, w.prediction_id, w.version, w.info, w.result, w.steps,
            w.alternatives, w.markov, w.pseudo, w.saliency, w.share, w.accept_btn, w.save_btn]


def cleared_answer() -> tuple:
    """The server-side twin of ``clear_answer_js`` (same outputs, same values)."""
    off = gr.update(interactive=False)
    return ("", "", "", None, VIEWS_CHANGED, None,
            gr.update(value={"headers": H.STEP_COLUMNS, "data": []}),
            gr.update(value={"headers": H.ALT_COLUMNS, "data": []}), "", None, None, None,
            off, off)


def _guard(ctx: AppContext, w: SimpleNamespace):
    """Accept and Save are disabled the moment the views change (in the browser, no round
    trip) and armed again only once an answer made on the views now shown is in."""
    clear_js = clear_answer_js(H.STEP_COLUMNS, H.ALT_COLUMNS)
    cleared = answer_outputs(w)

    def clear_on(event_listener) -> None:
        event_listener(None, None, cleared, js=clear_js, queue=False)

    def arm(files, prediction_id):
        if H.bound(ctx, files, prediction_id):
            on = gr.update(interactive=True)
            return (*(gr.skip() for _ in cleared[:-2]), on, on)
        return cleared_answer()  # the views changed while the model answered

    def arm_after(event):
        return event.success(arm, [w.views, w.prediction_id], cleared, queue=False,
                             api_visibility="private")
    return clear_on, arm_after


def _wire_demo(ctx: AppContext, w: SimpleNamespace):
    clear_on, arm_after = _guard(ctx, w)

    def predict(files, beam, n_best):
        o = H.predict(ctx, files, beam, n_best)
        return (o["result"], o["info"], o["steps"], o["alternatives"], o["markov"],
                o["predicted"], o["predicted"], o["version"],
                gr.update(choices=o["choices"], value=H.WHOLE), o["prediction_id"])

    def visualize(files, predicted):
        o = H.visualize(ctx, files, predicted)
        return o["pseudo"], o["saliency"], o["share"]

    def explain(files, predicted, choice):
        o = H.explain(ctx, files, predicted, choice)
        return o["saliency"], o["share"]

    # prediction_id last: callers that read the first nine outputs keep working
    outs = [w.result, w.info, w.steps, w.alternatives, w.markov, w.predicted, w.corrected,
            w.version, w.explain_token, w.prediction_id]
    pictures = [w.pseudo, w.saliency, w.share]

    def queue_pictures(files, predicted, item):
        if item is None:  # the queue is empty: nothing new to draw
            return tuple(gr.skip() for _ in pictures)
        return visualize(files, predicted)

    def answer_then_pictures(event, queue_item=None):
        """Once an answer is in, its pictures are drawn (a second event: the answer shows first)
        and Accept and Save are armed if it is for the views shown."""
        arm_after(event)
        if queue_item is None:
            return event.success(visualize, [w.views, w.predicted], pictures,
                                 api_name="visualize", concurrency_limit=2)
        return event.success(queue_pictures, [w.views, w.predicted, queue_item], pictures,
                             api_name="prefill_pictures", api_visibility="undocumented",
                             concurrency_limit=2)

    w.views.change(H.preview, w.views, w.gallery, api_name="preview")
    clear_on(w.views.change)  # upload, example, Next, or the views removed
    clear_on(w.next_btn.click)  # at the press already, before the next item's views arrive
    def load_example(name):
        return H.example_files(ctx, name)

    w.example.change(load_example, w.example, w.views, api_name="load_example")
    for name, btn in w.example_btns.items():
        clear_on(btn.click)
        btn.click(lambda n=name: H.example_files(ctx, n), None, w.views,
                  api_name=f"example_{name}", api_visibility="undocumented")
    cleared = w.predict_btn.click(lambda: (None, None, None), None, pictures, queue=False,
                                  api_visibility="private")
    answer_then_pictures(cleared.then(predict, [w.views, w.beam, w.n_best], outs,
                                      api_name="predict", concurrency_limit=2))
    w.explain_token.input(explain, [w.views, w.predicted, w.explain_token],
                          [w.saliency, w.share], api_name="explain", concurrency_limit=2)

    def explain_row(files, predicted, evt: gr.SelectData):
        choices = H.token_choices(H.parse_tokens(predicted))
        choice = choices[min(int(evt.index[0]) + 1, len(choices) - 1)]
        return (choice, *explain(files, predicted, choice))

    w.steps.select(explain_row, [w.views, w.predicted], [w.explain_token, w.saliency, w.share],
                   api_name="explain_row", api_visibility="undocumented", concurrency_limit=2)
    return predict, outs, answer_then_pictures


def _filters(w: SimpleNamespace) -> list:
    return [w.f_annotator, w.f_version, w.f_strategy, w.f_review]


def _wire_correct(ctx: AppContext, w: SimpleNamespace) -> None:
    def save(files, predicted, corrected, annotator, note, model_version, item,
             prediction_id=None, request: gr.Request = None):
        o = H.save_correction(ctx, request, files, predicted, corrected, annotator, note,
                              model_version, item, prediction_id)
        return o["message"], o["id"], None

    def listing(annotator, version, strategy, review):
        return H.list_corrections(ctx, annotator, version, strategy, review)

    w.edit_btn.click(H.edit_sequence, [w.corrected, w.op, w.step, w.token], w.corrected,
                     api_name="edit_step")
    w.strategy_btn.click(H.set_strategy, w.strategy, w.corrected, api_name="use_strategy")
    def accept(predicted):
        return " ".join(H.parse_tokens(predicted))

    w.accept_btn.click(accept, w.predicted, w.corrected, api_name="accept")
    w.save_btn.click(save, [w.views, w.predicted, w.corrected, w.annotator, w.note, w.version,
                            w.item, w.prediction_id], [w.status, w.last_id, w.item],
                     api_name="save_correction",
                     concurrency_limit=8).success(listing, _filters(w), w.table,
                                                  api_name="refresh_after_save", api_visibility="undocumented")
    def undo(annotator, request: gr.Request):
        return H.undo(ctx, request, annotator)

    w.undo_btn.click(undo, w.annotator, w.status,
                     api_name="undo").success(listing, _filters(w), w.table,
                                              api_name="refresh_after_undo", api_visibility="undocumented")
    w.list_btn.click(listing, _filters(w), w.table, api_name="list_corrections")


def _wire_table(ctx: AppContext, w: SimpleNamespace) -> None:
    def listing(annotator, version, strategy, review):
        return H.list_corrections(ctx, annotator, version, strategy, review)

    def review(decision):
        def fn(annotator, record_id, request: gr.Request):
            return H.review(ctx, request, annotator, record_id, decision)
        return fn

    def export(annotator, name, filter_annotator, filter_version, filter_strategy,
               filter_review, request: gr.Request):
        flt = H.filters(filter_annotator, filter_version, filter_strategy, filter_review)
        o = H.export(ctx, request, annotator, name, flt)
        return o["files"], o["message"]

    def delete(annotator, record_id, request: gr.Request):
        return H.delete(ctx, request, annotator, record_id)

    w.delete_btn.click(delete, [w.annotator, w.record], w.status, api_name="delete_correction"
                       ).success(listing, _filters(w), w.table, api_name="refresh_after_delete", api_visibility="undocumented")
    w.accept_rec.click(review("accepted"), [w.annotator, w.record], w.status,
                       api_name="review_accept").success(listing, _filters(w), w.table,
                                                         api_name="refresh_after_accept", api_visibility="undocumented")
    w.reject_rec.click(review("rejected"), [w.annotator, w.record], w.status,
                       api_name="review_reject").success(listing, _filters(w), w.table,
                                                         api_name="refresh_after_reject", api_visibility="undocumented")
    w.export_btn.click(export, [w.annotator, w.export_name, *_filters(w)],
                       [w.export_files, w.status], api_name="export")


def _wire_queue(ctx: AppContext, w: SimpleNamespace, predict, outs: list,
                answer_then_pictures) -> None:
    def next_item(annotator, session_id, request: gr.Request):
        o = A.next_item(ctx, request, annotator, session_id)
        return o["files"], o["item"], o["progress"]

    def import_session(annotator, folder, name, request: gr.Request,
                       progress=gr.Progress()):
        o = A.import_session(ctx, request, annotator, folder, name, progress)
        return gr.update(choices=o["choices"], value=o["id"]), o["message"]

    def prefill(files, beam, n_best, item):
        if item is None:  # the queue is empty: leave the page as it is
            return tuple(gr.skip() for _ in outs)
        return predict(files, beam, n_best)

    # views uploaded by hand are not the queue item any more: saving must not mark it done
    w.views.upload(lambda: None, None, w.item, api_name="leave_item",
                   api_visibility="undocumented")
    answer_then_pictures(
        w.next_btn.click(next_item, [w.annotator, w.session], [w.views, w.item, w.progress],
                         api_name="next_item").success(
            prefill, [w.views, w.beam, w.n_best, w.item], outs, api_name="prefill",
            api_visibility="undocumented"), w.item)
    w.import_btn.click(import_session, [w.annotator, w.folder, w.session_name],
                       [w.session, w.progress], api_name="import_session")


def _status(ctx: AppContext):
    o = A.retrain_status(ctx)
    return (o["line"], o["comparison"], A.versions_table(ctx), o["job"],
            gr.Timer(active=o["running"]))


def _wire_retrain(ctx: AppContext, w: SimpleNamespace) -> None:
    def retrain(annotator, epochs, n_generated, accepted_only, lr, again=False,
                request: gr.Request = None):
        A.retrain(ctx, request, annotator, epochs, n_generated, accepted_only, lr, again)
        return _status(ctx)

    def promote(annotator, version, confirm=False, request: gr.Request = None):
        return A.promote(ctx, request, annotator, version, confirm), A.versions_table(ctx)

    def rollback(annotator, version, request: gr.Request):
        return A.rollback(ctx, request, annotator, version), A.versions_table(ctx)

    def cancel(annotator, request: gr.Request):
        return A.cancel_retrain(ctx, request, annotator)

    status_outs = [w.retrain_line, w.comparison, w.versions, w.job, w.timer]
    w.retrain_btn.click(retrain, [w.annotator, w.epochs, w.n_generated, w.accepted_only, w.lr,
                                  w.again], status_outs, api_name="retrain")
    w.timer.tick(lambda: _status(ctx), None, status_outs, api_name="retrain_status",
                 show_progress="hidden")
    w.cancel_btn.click(cancel, w.annotator, w.retrain_line, api_name="cancel_retrain")
    w.promote_btn.click(promote, [w.annotator, w.version_no, w.promote_anyway],
                        [w.version_msg, w.versions], api_name="promote")
    w.rollback_btn.click(rollback, [w.annotator, w.version_no],
                         [w.version_msg, w.versions], api_name="rollback")
    w.versions_btn.click(lambda: A.versions_table(ctx), None, w.versions,
                         api_name="list_versions")


def wire(ctx: AppContext, demo: gr.Blocks, w: SimpleNamespace) -> None:
    """Connect every event of the page."""
    predict, outs, answer_then_pictures = _wire_demo(ctx, w)
    _wire_correct(ctx, w)
    _wire_table(ctx, w)
    _wire_queue(ctx, w, predict, outs, answer_then_pictures)
    _wire_retrain(ctx, w)

    def on_load(request: gr.Request):
        name = getattr(request, "username", None) if ctx.auth_on else None
        annot = gr.update(value=name, interactive=False) if name else gr.update()
        ctx.registry.refresh()
        info = (f"**No model is loaded**: {ctx.registry.load_error}. Install the weights (see "
                "the README) or ask an admin to roll back." if ctx.registry.load_error else
                gr.update())
        return (annot, info, H.list_corrections(ctx), gr.update(choices=A.session_choices(ctx)),
                *_status(ctx))

    demo.load(on_load, None, [w.annotator, w.info, w.table, w.session, w.retrain_line,
                              w.comparison, w.versions, w.job, w.timer], api_name="page_load",
              api_visibility="undocumented")
