"""Where the page load goes: each part of the app's first screen alone, beside Gradio's floor.

    python benchmarks/bench_page_parts.py [--rounds 10] [--parts floor header inputs ...]

Serves each part of the page (built by the app's own layout functions, without its events) as
its own Gradio page, plus the whole layout, the layout without the two admin tabs, and a page of
two buttons (the floor), then loads them in Debian's Chromium round-robin, ``--rounds`` times
after one warm-up round, so that a drift of the machine hits every page alike. Each load is a new
browser context (an empty cache), timed until ``#predict-btn`` and ``#save-btn`` exist (each page
has both). Prints the median and quartiles of each page, its median less the floor's, and the
CPU its server spent per load. Every server polls its queue at the app's rate (``queued``).
Needs Playwright and /usr/bin/chromium; the weights only to size the example buttons.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

os.environ["GRADIO_ANALYTICS_ENABLED"] = "False"
os.environ["HF_HUB_OFFLINE"] = "1"

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
from bench_app import (  # noqa: E402
    CHROMIUM_FLAGS,
    GRADIO_AT_ROOT,
    VIEWPORT,
    _port,
    cpu_ticks,
    until_controls,
)

PARTS = ("floor", "header", "inputs", "editor", "tables", "explanations", "gallery", "home",
         "full")

# One part of the page, served on argv[1]; argv[2] names it (PARTS). The two buttons the load
# waits for are added where the part has not got them.
PAGE = """
import sys, tempfile
from types import SimpleNamespace
import gradio as gr
from grasp_demo.app import handlers, records_ui, ui
from grasp_demo.app.context import EXAMPLES_DIR, AppContext
from grasp_demo.app.texts import CSS, TABS
part = sys.argv[2]
ctx = AppContext.create(tempfile.mkdtemp(), sys.argv[3], None, EXAMPLES_DIR)
w = SimpleNamespace()
with gr.Blocks() as demo:
    if part in ("home", "full"):
        ui._header(w)
        with gr.Tabs(selected=TABS[0]):
            with gr.Tab("Predict", id=TABS[0], render_children=True):
                ui._inputs_panel(ctx, w)
            with gr.Tab("Work queue", id=TABS[1], render_children=True):
                ui._queue_panel(ctx, w)
            if part == "full":
                with gr.Tab("Corrections", id=TABS[2]):
                    ui._table_panel(w)
                    records_ui.panel()
                with gr.Tab("Retraining and versions", id=TABS[3]):
                    ui._retrain_panel(w)
        ui._workspace(ctx, w)
    elif part == "header":
        ui._header(w)
    elif part == "inputs":
        ui._inputs_panel(ctx, w)
    elif part == "editor":
        w.headline = gr.HTML("headline", elem_id="headline")
        ui._editor(w)
    elif part == "tables":
        for name, cols in (("steps", handlers.STEP_COLUMNS),
                           ("alternatives", handlers.ALT_COLUMNS)):
            gr.Dataframe(headers=cols, elem_id=name, interactive=False, wrap=True)
    elif part == "explanations":
        ui._explanations(w)
    elif part == "gallery":
        gr.Gallery(columns=3, height="auto", format="png", interactive=False,
                   object_fit="contain")
    if part not in ("home", "full", "inputs"):
        gr.Button("Predict", elem_id="predict-btn")
    if part not in ("home", "full", "editor"):
        gr.Button("Save", elem_id="save-btn")
ui.queued(demo).launch(server_name="127.0.0.1", server_port=int(sys.argv[1]), css=CSS,
                       quiet=True)
"""


def _wait(url: str, proc: subprocess.Popen) -> None:
    import httpx
    deadline = time.monotonic() + 180
    while time.monotonic() < deadline and proc.poll() is None:
        try:
            if httpx.get(url, timeout=5).status_code == 200:
                return
        except httpx.HTTPError:
            time.sleep(0.3)
    raise RuntimeError(f"{url} did not answer: {proc.stderr.read().decode()[-2000:]}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=10)
    ap.add_argument("--parts", nargs="+", choices=PARTS, default=list(PARTS))
    ap.add_argument("--weights", default=str(REPO / "weights" / "grasp_net.pt"))
    args = ap.parse_args()
    from playwright.sync_api import sync_playwright
    parts = ["floor", *(p for p in args.parts if p != "floor")]
    servers = {}
    try:
        for part in parts:
            port = _port()
            servers[part] = (f"http://127.0.0.1:{port}/", subprocess.Popen(
                [sys.executable, "-c", PAGE, str(port), part, args.weights], cwd=REPO,
                stdout=subprocess.DEVNULL, stderr=subprocess.PIPE))
        for url, proc in servers.values():
            _wait(url, proc)
        time.sleep(3)
        times = {part: [] for part in parts}
        ticks = dict.fromkeys(parts, 0)
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path="/usr/bin/chromium", args=CHROMIUM_FLAGS)
            for r in range(args.rounds + 1):
                for part in parts:
                    url, proc = servers[part]
                    before = cpu_ticks(proc.pid)
                    context = browser.new_context(viewport=VIEWPORT)
                    page, t0 = until_controls(context, url, GRADIO_AT_ROOT)
                    if r:  # the first round warms the servers up
                        times[part].append((time.perf_counter() - t0) * 1000)
                        ticks[part] += cpu_ticks(proc.pid) - before
                    context.close()
            browser.close()
    finally:
        for _, proc in servers.values():
            proc.terminate()
    floor = statistics.median(times["floor"])
    hz = os.sysconf("SC_CLK_TCK")
    print(f"page load until #predict-btn and #save-btn exist, {args.rounds} rounds, "
          f"cpus: {os.cpu_count()}")
    print(f"{'page':14s} {'median':>7s} {'q1':>6s} {'q3':>6s} {'- floor':>8s} "
          f"{'server CPU a load':>18s}")
    for part in parts:
        t = sorted(times[part])
        med = statistics.median(t)
        print(f"{part:14s} {med:7.0f} {t[len(t) // 4]:6.0f} {t[(3 * len(t)) // 4]:6.0f} "
              f"{med - floor:+8.0f} {1000 * ticks[part] / hz / args.rounds:15.0f} ms")


if __name__ == "__main__":
    main()
