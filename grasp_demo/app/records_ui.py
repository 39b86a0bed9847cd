"""The page's part for looking into stored data: a record's history and views, and the user's
earlier exports (handlers in ``records``)."""

from __future__ import annotations

from types import SimpleNamespace

import gradio as gr

from . import records
from .context import AppContext
from .inline import clears, says


def panel() -> SimpleNamespace:
    """Laid out under the corrections table (the record id box there picks the record)."""
    w = SimpleNamespace()
    with gr.Row():
        w.history_btn = gr.Button("History of the record", elem_id="history-btn")
        w.views_btn = gr.Button("Views of the record", elem_id="record-views-btn")
    w.history = gr.Dataframe(headers=records.HISTORY_COLUMNS, label="Record history (every save, "
                             "review, export, retraining and delete)", elem_id="history",
                             interactive=False, wrap=True)
    with gr.Row():
        w.exports = gr.Dropdown([], value=None, label="Earlier exports (yours; an admin sees "
                                "everyone's)", elem_id="exports", scale=2)
        w.exports_btn = gr.Button("Refresh exports", elem_id="exports-btn")
        w.download_btn = gr.Button("Download", elem_id="download-btn")
    return w


def wire(ctx: AppContext, w: SimpleNamespace, on) -> None:
    """Events of ``panel`` (``w`` also holds the annotator, record id, record views, export file
    boxes and the tab's message line); ``on`` is ``wiring.Page.on``, so a refusal is written in
    that line, not in a toast."""
    def history(annotator, record_id, request: gr.Request):
        return records.record_history(ctx, request, annotator, record_id)

    def views(annotator, record_id, request: gr.Request):
        return records.record_views(ctx, request, annotator, record_id)

    def exports(annotator, request: gr.Request):
        return gr.update(choices=records.export_choices(ctx, request, annotator), value=None)

    def download(annotator, export_id, request: gr.Request):
        return records.download_export(ctx, request, annotator, export_id)

    for btn, fn, inputs, out, api in (
            (w.history_btn, history, [w.annotator, w.record], w.history, "record_history"),
            (w.views_btn, views, [w.annotator, w.record], w.record_views, "record_views"),
            (w.exports_btn, exports, [w.annotator], w.exports, "list_exports"),
            (w.download_btn, download, [w.annotator, w.exports], w.export_files,
             "download_export")):
        on(btn.click, fn, inputs, out, event=api, shown_in=w.table_msg, fmt=says("Not done"),
           api_name=api).success(clears("Not done"), w.table_msg, w.table_msg, queue=False,
                                 api_visibility="private")
