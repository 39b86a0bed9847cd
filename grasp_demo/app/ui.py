"""The page: ``build_demo()`` lays out the components and wires each event (with an api_name).

Handlers live in ``handlers.py`` and ``admin.py``; here they are only mapped onto components.
Per-user state (the queue item being worked on) is a ``gr.State``; nothing per-user is global.
"""

from __future__ import annotations

import os
from types import SimpleNamespace

import gradio as gr

from ..checkpoint import DEFAULT_WEIGHTS
from ..spec import PRIMITIVES, STRATEGIES
from . import admin as A
from . import corrections as C
from . import guard, records_ui
from . import handlers as H
from .context import EXAMPLES_DIR, AppContext, User
from .images import MAX_FILE_BYTES
from .texts import CSS, HOW_TO_READ, INTRO, SHORTCUTS


def _demo_panel(ctx: AppContext) -> SimpleNamespace:
    """Inputs and the model's outputs."""
    w = SimpleNamespace()
    with gr.Row(equal_height=False):
        with gr.Column(scale=1, min_width=300):
            w.annotator = gr.Textbox(label="Annotator (your name)", elem_id="annotator",
                                     placeholder="fill in before saving", max_lines=1)
            w.views = gr.File(label="Views (1 to 12 images, in ring order)", elem_id="views",
                              file_count="multiple", type="filepath")
            gr.Markdown("Or one click on an example set (one scene per strategy):")
            with gr.Row():
                w.example_btns = {name: gr.Button(name, elem_id=f"example-{name}", size="sm",
                                                  min_width=60)
                                  for name in H.examples(ctx)}
            w.example = gr.Textbox(visible=False, elem_id="example-name")  # the API's set name
            with gr.Row():
                w.beam = gr.Slider(1, 8, value=3, step=1, label="Beam width", elem_id="beam")
                w.n_best = gr.Slider(1, 5, value=3, step=1, label="Alternatives shown",
                                     elem_id="n-best")
            w.predict_btn = gr.Button("Predict", variant="primary", elem_id="predict-btn")
            w.gallery = gr.Gallery(label="Uploaded views (upload order)", elem_id="input-gallery",
                                   columns=4, height="auto", format="png", interactive=False)
        with gr.Column(scale=2, min_width=320):
            w.info = gr.Markdown("Upload views and press **Predict**.", elem_id="info", label="Answered by")
            w.steps = gr.Dataframe(headers=H.STEP_COLUMNS, label="Generated sequence",
                                   elem_id="steps", interactive=False, wrap=True,
                                   column_widths=["9%", "21%", "52%", "18%"])
            w.alternatives = gr.Dataframe(headers=H.ALT_COLUMNS, label="Top alternatives",
                                          elem_id="alternatives", interactive=False,
                                          column_widths=["9%", "16%", "57%", "18%"])
            w.markov = gr.Markdown(elem_id="markov", label="Baseline")
            with gr.Tab("Saliency"):
                w.explain_token = gr.Dropdown([H.WHOLE], value=H.WHOLE, elem_id="explain-token",
                                              label="Explain", interactive=True)
                w.saliency = gr.Image(label=f"{H.SALIENCY} (for the step chosen under Explain)",
                                      elem_id="saliency", format="png", height=300,
                                      interactive=False, buttons=["download", "fullscreen"])
                w.share = gr.Image(label="View shares", elem_id="share", format="png",
                                   interactive=False, buttons=["download"])
            with gr.Tab("Pseudo-colored views"):
                w.pseudo = gr.Image(label="Learned gray → RGB layer output", elem_id="pseudo",
                                    format="png", interactive=False, height=300,
                                    buttons=["download", "fullscreen"])
            with gr.Accordion("Raw result (JSON)", open=False):
                w.result = gr.JSON(elem_id="result", label="Result")
    return w


def _correct_panel() -> SimpleNamespace:
    w = SimpleNamespace()
    gr.Markdown("## Correct the answer")
    with gr.Row():
        w.predicted = gr.Textbox(label="Predicted", elem_id="predicted", interactive=False)
        w.version = gr.Number(label="Model version", elem_id="model-version", interactive=False,
                              precision=0)
        w.corrected = gr.Textbox(label="Corrected sequence", elem_id="corrected",
                                 interactive=False, scale=2)
    # the server's id of the answer shown: a save names it, so it is bound to the views predicted on
    w.prediction_id = gr.Textbox(label="Prediction id", elem_id="prediction-id", visible=False)
    with gr.Row():
        w.op = gr.Dropdown(list(H.EDIT_OPS), value="replace", label="Edit", elem_id="edit-op")
        w.step = gr.Number(value=1, precision=0, label="Step", elem_id="edit-step", minimum=1)
        w.token = gr.Dropdown(list(PRIMITIVES), value=PRIMITIVES[0], label="Token",
                              elem_id="edit-token")
        w.edit_btn = gr.Button("Apply edit", elem_id="edit-btn")
    with gr.Row():
        w.strategy = gr.Dropdown(list(STRATEGIES), value=None, label="Whole strategy",
                                 elem_id="strategy")
        w.strategy_btn = gr.Button("Use strategy", elem_id="strategy-btn")
        # Accept and Save are armed only while the answer shown is for the views shown
        w.accept_btn = gr.Button("Accept prediction (Alt+A)", elem_id="accept-btn",
                                 interactive=False)
    w.note = gr.Textbox(label="Note (optional)", elem_id="note", max_lines=3)
    with gr.Row():
        w.save_btn = gr.Button("Save (Alt+S)", variant="primary", elem_id="save-btn",
                               interactive=False)
        w.undo_btn = gr.Button("Undo my last save", elem_id="undo-btn")
    w.status = gr.Textbox(label="Status", elem_id="status", interactive=False)
    w.last_id = gr.Number(label="Last saved record", elem_id="last-id", interactive=False,
                          precision=0)
    return w


def _table_panel() -> SimpleNamespace:
    w = SimpleNamespace()
    with gr.Row():
        w.f_annotator = gr.Textbox(label="Annotator", elem_id="f-annotator", max_lines=1)
        w.f_version = gr.Textbox(label="Model version", elem_id="f-version", max_lines=1)
        w.f_strategy = gr.Dropdown(["", *STRATEGIES, "other"], value="", label="Strategy",
                                   elem_id="f-strategy")
        w.f_review = gr.Dropdown(["", *C.REVIEWS], value="", label="Review", elem_id="f-review")
        w.list_btn = gr.Button("Refresh", elem_id="list-btn")
    w.table = gr.Dataframe(headers=C.COLUMNS, label="Saved corrections", elem_id="corrections",
                           interactive=False, wrap=True)
    with gr.Row():
        w.record = gr.Number(label="Record id", precision=0, elem_id="record-id")
        w.delete_btn = gr.Button("Delete record", elem_id="delete-btn", variant="stop")
        w.accept_rec = gr.Button("Review: accept", elem_id="review-accept-btn")
        w.reject_rec = gr.Button("Review: reject", elem_id="review-reject-btn")
    with gr.Row():
        w.export_name = gr.Textbox(label="Export name", value="corrections",
                                   elem_id="export-name", max_lines=1)
        w.export_btn = gr.Button("Export filtered (dataset + CSV)", elem_id="export-btn")
    w.export_files = gr.File(label="Export", elem_id="export-files", file_count="multiple",
                             interactive=False)
    return w


def _queue_panel(ctx: AppContext) -> SimpleNamespace:
    w = SimpleNamespace()
    with gr.Row():
        w.session = gr.Dropdown(A.session_choices(ctx), label="Correction session",
                                elem_id="session", value=None, scale=2)
        w.next_btn = gr.Button("Next item (Alt+N)", elem_id="next-btn", variant="primary")
    w.progress = gr.Textbox(label="Progress", elem_id="progress", interactive=False)
    w.item = gr.State(None)
    with gr.Accordion("Admin: import a dataset folder as a session", open=False):
        with gr.Row():
            w.folder = gr.Textbox(label="Folder on the server", elem_id="import-folder")
            w.session_name = gr.Textbox(label="Session name", elem_id="import-name")
            w.import_btn = gr.Button("Import", elem_id="import-btn")
    return w


def _retrain_panel() -> SimpleNamespace:
    from ..training.fine_tune import FineTuneOptions
    tune, w = FineTuneOptions(), SimpleNamespace()  # the form starts at the recipe's defaults
    with gr.Row():
        w.epochs = gr.Number(value=tune.epochs, precision=0, minimum=1, label="Epochs",
                             elem_id="rt-epochs")
        w.n_generated = gr.Number(value=tune.n_replay, precision=0, minimum=0,
                                  label="Generated scenes mixed in", elem_id="rt-generated")
        w.lr = gr.Number(value=tune.lr, label="Learning rate", elem_id="rt-lr")
        w.accepted_only = gr.Checkbox(label="Only reviewer-accepted corrections",
                                      elem_id="rt-accepted")
        w.again = gr.Checkbox(label="Run again anyway (same as a finished job)",
                              elem_id="rt-again")
    with gr.Row():
        w.retrain_btn = gr.Button("Start retraining (admin)", elem_id="retrain-btn",
                                  variant="primary")
        w.cancel_btn = gr.Button("Cancel", elem_id="cancel-btn")
    w.retrain_line = gr.Textbox(label="Retraining", elem_id="retrain-status", interactive=False)
    w.comparison = gr.Dataframe(headers=A.COMPARISON_COLUMNS, label="Old vs new model, scene by "
                                "scene (exact sign test)", elem_id="comparison",
                                interactive=False)
    with gr.Accordion("Job details (JSON)", open=False):
        w.job = gr.JSON(elem_id="job-json", label="Job")
    w.timer = gr.Timer(1.0, active=False)  # polls retrain_status while a job runs
    w.versions = gr.Dataframe(headers=A.VERSION_COLUMNS, label="Model versions",
                              elem_id="versions", interactive=False)
    with gr.Row():
        w.version_no = gr.Number(label="Version", precision=0, elem_id="version-number")
        w.promote_btn = gr.Button("Promote (admin)", elem_id="promote-btn")
        w.promote_anyway = gr.Checkbox(label="Promote anyway (significantly worse)",
                                       elem_id="promote-anyway")
        w.rollback_btn = gr.Button("Roll back (admin)", elem_id="rollback-btn")
        w.versions_btn = gr.Button("Refresh versions", elem_id="versions-btn")
    w.version_msg = gr.Textbox(label="Versions", elem_id="version-status", interactive=False)
    return w


def build_demo(data_dir: str | os.PathLike = "data", *,
               weights: str | os.PathLike = DEFAULT_WEIGHTS,
               users: dict[str, User] | None = None,
               examples_dir: str | os.PathLike = EXAMPLES_DIR) -> gr.Blocks:
    """The whole app. ``demo.grasp_ctx`` holds its context, ``launch_kwargs(demo)`` its options."""
    from .wiring import wire
    ctx = AppContext.create(data_dir, weights, users, examples_dir)
    with gr.Blocks(title="GraspWorld: grasp strategies") as demo:
        gr.Markdown(INTRO, elem_id="intro")
        with gr.Accordion("How to read this", open=False, elem_id="how-to-read"):
            gr.Markdown(HOW_TO_READ)
        d = _demo_panel(ctx)
        c = _correct_panel()
        with gr.Tab("Corrections"):
            t = _table_panel()
            rec = records_ui.panel()
        with gr.Tab("Work queue"):
            q = _queue_panel(ctx)
        with gr.Tab("Retraining and versions"):
            r = _retrain_panel()
        w = SimpleNamespace(**vars(d), **vars(c), **vars(t), **vars(q), **vars(r))
        wire(ctx, demo, w)
        records_ui.wire(ctx, SimpleNamespace(**vars(w), **vars(rec)))
    guard.install(demo)  # after every event exists
    demo.grasp_ctx = ctx
    return demo


def launch_kwargs(demo: gr.Blocks) -> dict:
    """What ``launch()`` needs for this app: limits, served and blocked paths, auth, head
    script, CSS, and the HTTP API at /api/v1 (``api.py``). Gradio's file route serves the
    examples and its own upload cache only, never the data folder or the weights (``files``:
    stored files are handed out as checked copies)."""
    from .api import mount
    ctx: AppContext = demo.grasp_ctx
    kw = dict(max_file_size=MAX_FILE_BYTES, head=SHORTCUTS, css=CSS, footer_links=["api"],
              allowed_paths=[str(ctx.examples_dir)],
              blocked_paths=[str(ctx.store.data_dir), str(ctx.registry.shipped)],
              enable_monitoring=False, app_kwargs={"routes": [mount(ctx)]})
    if ctx.auth_on:
        kw["auth"] = ctx.check_login
        kw["auth_message"] = "Log in with the account your admin gave you."
    return kw
