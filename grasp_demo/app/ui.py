"""The page: ``build_demo()`` lays out the components and wires each event (with an api_name).

Handlers live in ``handlers.py`` and ``admin.py``; here they are only mapped onto components.
Per-user state (the queue item being worked on) is a ``gr.State``; nothing per-user is global.

Layout: who is working (top right), then tabs for the ways in (Predict: upload or an example;
Work queue; Corrections; Retraining), then the workspace that Predict and the queue share: the
views on the left, on the right the answer's headline, the editor with Accept / Save, the steps
and the explanations, so that item, answer and editor fit one laptop screen.
"""

from __future__ import annotations

import logging
import os
from types import SimpleNamespace

import gradio as gr

from ..checkpoint import DEFAULT_WEIGHTS
from ..spec import PRIMITIVES, STRATEGIES
from . import admin, corrections, front, guard, handlers, records_ui, texts
from .answer import LOW_CONFIDENCE, headline
from .context import EXAMPLES_DIR, AppContext, User
from .images import MAX_FILE_BYTES
from .texts import CSS, HOW_TO_READ, INTRO, SHORTCUTS, STRATEGY_KEYS, TABLE_HEADERS, TABS

log = logging.getLogger("grasp_demo.app")

# Gradio's queue looks for work every 1 ms while it has none, and for progress every 10 ms:
# about 14 % of a core for an idle app on this 2-core machine, taken from predictions, the
# browser and retraining. Every 10 ms and 50 ms instead: about 3 %, and an event waits at most
# 10 ms more before it starts (docs/app.md, "An idle app").
QUEUE_POLL_S = 0.01
PROGRESS_POLL_S = 0.05
CONCURRENCY_LIMIT = 4  # events of one kind served at once


def _header(w: SimpleNamespace, quick_link: bool = True) -> None:
    """``quick_link``: link to the front page (with logins it sends everyone here)."""
    with gr.Row(equal_height=False, elem_id="header"):
        with gr.Column(scale=4, min_width=300):
            gr.Markdown(INTRO + (texts.QUICK_LINK if quick_link else ""), elem_id="intro")
            with gr.Accordion("How to read this", open=False, elem_id="how-to-read"):
                gr.Markdown(HOW_TO_READ)
        with gr.Column(scale=1, min_width=220, elem_id="who-col"):
            w.annotator = gr.Textbox(label="Annotator (your name)", elem_id="annotator",
                                     placeholder="fill in before saving", max_lines=1)
            w.who = gr.Markdown(elem_id="who", visible=False)
            w.logout = gr.Button("Log out", link="/logout", size="sm", elem_id="logout-btn",
                                 visible=False)


def _inputs_panel(ctx: AppContext, w: SimpleNamespace) -> None:
    """The Predict tab: views from a file or an example, decoding options, Predict."""
    with gr.Row(equal_height=False):
        with gr.Column(scale=3, min_width=260):
            w.views = gr.File(label="Views (1 to 12 images, in ring order)", elem_id="views",
                              file_count="multiple", type="filepath", height=150)
        with gr.Column(scale=2, min_width=260):
            gr.Markdown("Or load an example set (one scene per strategy), then press "
                        "**Predict**:",
                        elem_classes=["small-note"])
            with gr.Row(elem_id="examples"):
                w.example_btns = {name: gr.Button(name, elem_id=f"example-{name}", size="sm",
                                                  min_width=60)
                                  for name in handlers.examples(ctx)}
            w.example = gr.Textbox(visible=False, elem_id="example-name")  # the API's set name
            w.deep_link = gr.State(None)  # the example a ?example= link opened: predicted on
            with gr.Accordion("Decoding options", open=False, elem_id="decoding"):
                with gr.Row():
                    w.beam = gr.Slider(1, 8, value=3, step=1, label="Beam width",
                                       elem_id="beam")
                    w.n_best = gr.Slider(1, 5, value=3, step=1, label="Alternatives shown",
                                         elem_id="n-best")
            w.predict_btn = gr.Button("Predict (Alt+P)", variant="primary",
                                      elem_id="predict-btn")


def _queue_panel(ctx: AppContext, w: SimpleNamespace) -> None:
    """The Work queue tab: a session, Next / Skip / Back, the progress line, the admin import."""
    with gr.Row(equal_height=True, elem_id="queue-bar"):
        w.session = gr.Dropdown(admin.session_choices(ctx), label="Correction session",
                                elem_id="session", value=None, scale=3, min_width=220,
                                show_label=False, container=False)
        # a row of their own: on a phone it stays at the foot of the screen (texts.CSS)
        with gr.Row(equal_height=True, elem_id="queue-btns", scale=3):
            w.next_btn = gr.Button("Next item (Alt+N)", elem_id="next-btn", variant="primary",
                                   scale=1, min_width=120, size="md")
            w.skip_btn = gr.Button("Skip (Alt+K)", elem_id="skip-btn", scale=1, min_width=100,
                                   size="md")
            w.back_btn = gr.Button("Back (Alt+B)", elem_id="back-btn", scale=1, min_width=100,
                                   size="md")
    w.progress = gr.Textbox(label="Progress", elem_id="progress", interactive=False,
                            max_lines=2, show_label=False, container=False,
                            placeholder="Choose a session, then press Next item")
    w.queue_api = gr.Button(visible=False)  # the API's next_item / skip_item / back_item
    w.item = gr.State(None)     # the claimed item whose views are shown, until it is saved
    w.trail = gr.State(None)    # this tab's queue history: items shown, skipped (admin.Trail)
    with gr.Accordion("Admin: import a dataset folder as a session", open=False,
                      elem_id="import-panel") as w.import_panel:
        with gr.Row():
            w.folder = gr.Textbox(label="Folder on the server", elem_id="import-folder")
            w.session_name = gr.Textbox(label="Session name", elem_id="import-name")
            w.import_btn = gr.Button("Import", elem_id="import-btn")


def _editor(w: SimpleNamespace) -> None:
    """Correct the answer: the sequence, whole strategies (Alt+1..7), one-step edits, Save."""
    with gr.Column(elem_id="editor", variant="panel"):
        with gr.Row(equal_height=True):
            w.predicted = gr.Textbox(label="Predicted", elem_id="predicted", interactive=False,
                                     scale=2, max_lines=1)
            w.corrected = gr.Textbox(label="Corrected sequence", elem_id="corrected",
                                     interactive=False, scale=3, max_lines=1)
        w.hint = gr.HTML(elem_id="corrected-hint")
        with gr.Row(elem_id="strategy-btns"):
            w.strategy_btns = {name: gr.Button(f"{name} (Alt+{key})", size="sm", min_width=70,
                                               elem_id=f"strategy-{name}")
                               for name, key in STRATEGY_KEYS.items()}
        with gr.Row(equal_height=True):
            # Accept and Save are armed only while the answer shown is for the views shown
            w.accept_btn = gr.Button("Accept prediction (Alt+A)", elem_id="accept-btn",
                                     interactive=False, min_width=120, size="md")
            w.save_btn = gr.Button("Save (Alt+S)", variant="primary", elem_id="save-btn",
                                   interactive=False, min_width=100, size="md")
            w.undo_btn = gr.Button("Undo my last save", elem_id="undo-btn", min_width=100,
                                   size="md")
        with gr.Row(equal_height=True):
            w.op = gr.Dropdown(list(handlers.EDIT_OPS), value="replace", label="Edit",
                               elem_id="edit-op", min_width=110)
            w.step = gr.Number(value=1, precision=0, label="Step", elem_id="edit-step",
                               minimum=1, min_width=70)
            w.token = gr.Dropdown(list(PRIMITIVES), value=PRIMITIVES[0], label="Token",
                                  elem_id="edit-token", min_width=130)
            w.edit_btn = gr.Button("Apply edit", elem_id="edit-btn", min_width=90, size="md")
        w.note = gr.Textbox(label="Note (optional)", elem_id="note", max_lines=3, lines=1)
    w.status = gr.Textbox(label="Status", elem_id="status", interactive=False, max_lines=3)
    w.save_api = gr.Button(visible=False)  # the API's save_correction (the page's Save does more)
    w.undo_api = gr.Button(visible=False)  # the API's undo (the page's Undo also reopens the item)
    # kept for the events, out of sight: the headline shows the version, the status the record
    w.version = gr.Number(label="Model version", elem_id="model-version", interactive=False,
                          precision=0, visible=False)
    w.last_id = gr.Number(label="Last saved record", elem_id="last-id", interactive=False,
                          precision=0, visible=False)
    # the server's id of the answer shown: a save names it, so it is bound to the views predicted on
    w.prediction_id = gr.Textbox(label="Prediction id", elem_id="prediction-id", visible=False)
    w.strategy = gr.Dropdown(list(STRATEGIES), value=None, label="Whole strategy",
                             elem_id="strategy", visible=False)  # the API's /use_strategy


def _explanations(w: SimpleNamespace) -> None:
    w.explain_token = gr.Dropdown([handlers.WHOLE], value=handlers.WHOLE, elem_id="explain-token",
                                  label="Explain (or click a step)", interactive=True)
    with gr.Tabs(elem_id="explain-tabs"):
        with gr.Tab("Saliency", id="saliency"):
            w.saliency = gr.Image(label=f"{handlers.SALIENCY} (for the step chosen under Explain)",
                                  elem_id="saliency", format="png", interactive=False,
                                  buttons=["download", "fullscreen"],
                                  alt_text="Each view with a heat map of what moved the answer")
        with gr.Tab("View effects", id="effects"):
            w.share = gr.BarPlot(x="view", y="drop in log p", color="effect",
                                 color_map={"supported it": "#4c72b0",
                                            "argued against it": "#dd8452"},
                                 title="Drop in log p when each view is left out",
                                 y_title="drop in log p (nats)", x_title="view left out",
                                 elem_id="share", label="View effects", height=260,
                                 caption="Positive: the view supported the step; near zero: "
                                         "the other views say the same.")
        with gr.Tab("Pseudo-colored views", id="pseudo"):
            w.pseudo = gr.Image(label="Learned gray → RGB layer output", elem_id="pseudo",
                                format="png", interactive=False,
                                buttons=["download", "fullscreen"],
                                alt_text="Each view as the model's learned colouring sees it")


def _details(w: SimpleNamespace) -> None:
    """The answer's steps, alternatives, baseline, explanations and raw JSON."""
    w.steps = gr.Dataframe(headers=handlers.STEP_COLUMNS, label="Generated sequence",
                           elem_id="steps", interactive=False, wrap=True, max_height=900,
                           column_widths=["9%", "21%", "52%", "18%"])
    w.alternatives = gr.Dataframe(headers=handlers.ALT_COLUMNS, label="Top alternatives",
                                  elem_id="alternatives", interactive=False, wrap=True,
                                  max_height=900, column_widths=["9%", "16%", "57%", "18%"])
    w.markov = gr.Markdown(elem_id="markov", label="Baseline")
    _explanations(w)
    with gr.Accordion("Raw result (JSON)", open=False):
        w.result = gr.JSON(elem_id="result", label="Result")


def _workspace(ctx: AppContext, w: SimpleNamespace) -> None:
    """What Predict and the queue share: the views, the answer, the editor, the explanations."""
    with gr.Row(equal_height=False, elem_id="workspace-row"):
        with gr.Column(scale=2, min_width=260, elem_id="item-col"):
            # on the page while there are views (``wiring``: a step in the browser shows it)
            w.gallery = gr.Gallery(label="Views (upload order)", elem_id="input-gallery",
                                   columns=3, height="auto", format="png", interactive=False,
                                   object_fit="contain", visible=False)
        with gr.Column(scale=3, min_width=320, elem_id="answer-col"):
            w.headline = gr.HTML(headline(None, LOW_CONFIDENCE), elem_id="headline")
            _editor(w)
            w.info = gr.Markdown(handlers.model_missing(ctx) or
                                 "Upload views and press **Predict**.", elem_id="info",
                                 elem_classes=["small-note"])
            # what only an answer fills joins the page with the first one: a page that does
            # not draw them empty loads sooner (docs/app.md, "Where the page load goes")
            with gr.Column(visible=False, elem_id="details") as w.details:
                _details(w)


def _table_panel(w: SimpleNamespace) -> None:
    with gr.Row(equal_height=True):
        w.f_annotator = gr.Textbox(label="Annotator", elem_id="f-annotator", max_lines=1)
        w.f_version = gr.Textbox(label="Model version", elem_id="f-version", max_lines=1)
        w.f_strategy = gr.Dropdown(["", *STRATEGIES, "other"], value="", label="Strategy",
                                   elem_id="f-strategy")
        w.f_review = gr.Dropdown(["", *corrections.REVIEWS], value="", label="Review",
                                 elem_id="f-review")
        w.list_btn = gr.Button("Refresh", elem_id="list-btn")
    w.table = gr.Dataframe(headers=[TABLE_HEADERS[c] for c in corrections.COLUMNS],
                           label="Saved corrections (click a row to pick it)",
                           elem_id="corrections", interactive=False, wrap=True,
                           max_height=420, pinned_columns=1,
                           column_widths=[texts.TABLE_WIDTHS[c] for c in corrections.COLUMNS])
    with gr.Row(equal_height=False):
        with gr.Column(scale=2, min_width=260):
            with gr.Row(equal_height=True):
                w.record = gr.Number(label="Record id", precision=0, elem_id="record-id",
                                     min_width=90)
                w.delete_btn = gr.Button("Delete record", elem_id="delete-btn", variant="stop")
                w.accept_rec = gr.Button("Review: accept", elem_id="review-accept-btn")
                w.reject_rec = gr.Button("Review: reject", elem_id="review-reject-btn")
            w.table_msg = gr.Textbox(label="Corrections", elem_id="table-status",
                                     interactive=False, max_lines=3)
        with gr.Column(scale=1, min_width=200):
            w.record_views = gr.Gallery(label="The record's views", elem_id="record-views",
                                        columns=3, height=230, format="png",
                                        interactive=False, object_fit="contain")
    with gr.Row(equal_height=True):
        w.export_name = gr.Textbox(label="Export name", value="corrections",
                                   elem_id="export-name", max_lines=1)
        w.export_btn = gr.Button("Export filtered (dataset + CSV)", elem_id="export-btn")
    w.export_files = gr.File(label="Export", elem_id="export-files", file_count="multiple",
                             interactive=False, height=120)


def _retrain_panel(w: SimpleNamespace) -> None:
    from ..training.fine_tune import FineTuneOptions
    tune = FineTuneOptions()  # the form starts at the recipe's defaults
    with gr.Group(elem_id="retrain-form") as w.retrain_form:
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
        # what Start and Cancel answered: apart from the status line, which the timer rewrites
        w.retrain_msg = gr.Textbox(label="Start / Cancel", elem_id="retrain-msg",
                                   interactive=False)
    w.retrain_bar = gr.HTML(elem_id="retrain-bar")
    w.retrain_line = gr.Textbox(label="Retraining", elem_id="retrain-status", interactive=False)
    w.loss_plot = gr.LinePlot(x="step", y="loss", title="Training loss", elem_id="loss-plot",
                              height=220, label="Training loss", visible=False)
    w.comparison = gr.Dataframe(headers=admin.COMPARISON_COLUMNS,
                                label="Old vs new model, scene by scene: valid rate, scenes right "
                                      "only by one, exact sign test; for 'p of the answer', "
                                      "the annotators' answers' mean probability, on how many "
                                      "each model makes it likelier, signed-rank test",
                                elem_id="comparison",
                                interactive=False)
    with gr.Accordion("Job details (JSON)", open=False):
        w.job = gr.JSON(elem_id="job-json", label="Job")
    w.timer = gr.Timer(1.0, active=False)  # polls retrain_status while a job runs
    w.versions = gr.Dataframe(headers=admin.VERSION_COLUMNS, label="Model versions",
                              elem_id="versions", interactive=False, wrap=True,
                              column_widths=[88, 76, 80, 76, 170, 130, 150, 140, 260])
    with gr.Row(equal_height=True) as w.version_form:
        w.version_no = gr.Number(label="Version", precision=0, elem_id="version-number")
        w.promote_btn = gr.Button("Promote (admin)", elem_id="promote-btn")
        w.promote_anyway = gr.Checkbox(label="Promote anyway (significantly worse)",
                                       elem_id="promote-anyway")
        w.rollback_btn = gr.Button("Roll back (admin)", elem_id="rollback-btn")
        w.versions_btn = gr.Button("Refresh versions", elem_id="versions-btn")
    w.version_msg = gr.Textbox(label="Versions", elem_id="version-status", interactive=False)


def build_demo(data_dir: str | os.PathLike = "data", *,
               weights: str | os.PathLike = DEFAULT_WEIGHTS,
               users: dict[str, User] | None = None,
               examples_dir: str | os.PathLike = EXAMPLES_DIR) -> gr.Blocks:
    """The whole app. ``demo.grasp_ctx`` holds its context, ``launch_kwargs(demo)`` its options."""
    from .wiring import wire
    ctx = AppContext.create(data_dir, weights, users, examples_dir)
    w = SimpleNamespace()
    # the Blocks' own page "/" stays empty: the front page's route (front.py) answers there
    demo = gr.Blocks(title="GraspWorld: grasp strategies")
    with demo.route("Workbench", front.WORKBENCH, show_in_navbar=False):
        with gr.Column(elem_id="page"):
            _header(w, quick_link=not ctx.auth_on)
            with gr.Tabs(elem_id="tabs", selected=TABS[0]) as w.tabs:
                # Predict keeps its contents in the page while hidden: the views travel with
                # the work in the workspace below. The other tabs are drawn when first opened
                with gr.Tab("Predict", id=TABS[0], render_children=True) as w.tab_predict:
                    _inputs_panel(ctx, w)
                with gr.Tab("Work queue", id=TABS[1]) as w.tab_queue:
                    _queue_panel(ctx, w)
                with gr.Tab("Corrections", id=TABS[2]) as w.tab_table:
                    _table_panel(w)
                    rec = records_ui.panel()
                with gr.Tab("Retraining and versions", id=TABS[3]) as w.tab_retrain:
                    _retrain_panel(w)
            with gr.Column(elem_id="workspace") as w.workspace:
                _workspace(ctx, w)
        page = wire(ctx, demo, w)
        records_ui.wire(ctx, SimpleNamespace(**vars(w), **vars(rec)), page.on)
    guard.install(demo)  # after every event exists
    demo.grasp_ctx = ctx
    return demo


def queued(demo: gr.Blocks) -> gr.Blocks:
    """``demo`` with its queue, as the app launches it: ``queued(demo).launch(...)``."""
    demo.queue(default_concurrency_limit=CONCURRENCY_LIMIT)
    queue = demo._queue  # Gradio offers no setting for how often an idle queue looks for work
    for name, seconds in (("sleep_when_free", QUEUE_POLL_S),
                          ("progress_update_sleep_when_free", PROGRESS_POLL_S)):
        if hasattr(queue, name):
            setattr(queue, name, seconds)
        else:
            log.warning("Gradio's queue has no %s: it keeps polling at its own rate", name)
    return demo


def launch_kwargs(demo: gr.Blocks) -> dict:
    """What ``launch()`` needs for this app: limits, served and blocked paths, auth, head
    script, CSS, and the HTTP API at /api/v1 (``api.py``). Gradio's file route serves the
    examples and its own upload cache only, never the data folder or the weights (``files``:
    stored files are handed out as checked copies)."""
    from starlette.middleware import Middleware

    from .api import mount
    from .static_cache import StaticCache
    ctx: AppContext = demo.grasp_ctx
    kw = dict(max_file_size=MAX_FILE_BYTES, head=SHORTCUTS, css=CSS, footer_links=["api"],
              allowed_paths=[str(ctx.examples_dir)],
              blocked_paths=[str(ctx.store.data_dir), str(ctx.registry.shipped)],
              enable_monitoring=False,
              app_kwargs={"routes": [*front.routes(ctx), mount(ctx)],
                          "middleware": [Middleware(StaticCache)]})
    if ctx.auth_on:
        kw["auth"] = ctx.check_login
        kw["auth_message"] = "Log in with the account your admin gave you."
    return kw
