"""Fixed texts of the page: the how-to-read panel, the keyboard-shortcut script and the CSS."""

from __future__ import annotations

import json

from ..spec import MEANINGS, STRATEGIES

TITLE = "GraspWorld: which grasp would a soft hand use?"
INTRO = f"""
# {TITLE}
Views of **one object on a table** in, a grasp strategy out, with why. Annotators correct the
answers, and the corrections retrain the model here.
"""
QUICK_LINK = "[The front page](./) answers in a moment, without the workbench."

TABS = ("predict", "queue", "corrections", "retrain")  # tab ids, as ?tab= in the address
TAB_LABELS = ("Predict", "Work queue", "Corrections", "Retraining and versions")
STRATEGY_KEYS = {name: str(k) for k, name in enumerate(STRATEGIES, start=1)}  # Alt+1 .. Alt+7
# the corrections table's headers, in the words of the page (corrections.COLUMNS' keys)
TABLE_HEADERS = {"id": "id", "created": "saved", "annotator": "annotator",
                 "model_version": "model", "predicted": "predicted", "corrected": "corrected",
                 "strategy": "strategy", "accepted_prediction": "accepted as is",
                 "review": "review", "reviewer": "reviewer", "note": "note", "views": "views",
                 "predicted_prob": "p (pred.)"}
# their widths: the whole table fits 1280 px; narrower screens scroll it sideways (id pinned)
TABLE_WIDTHS = {"id": 44, "created": 128, "annotator": 90, "model_version": 56, "predicted": 140,
                "corrected": 140, "strategy": 88, "accepted_prediction": 88, "review": 80,
                "reviewer": 84, "note": 140, "views": 56, "predicted_prob": 80}


def _strategies() -> str:
    return "\n".join(f"| {name} | `{' '.join(seq)}` |" for name, seq in STRATEGIES.items())


def _tokens() -> str:
    return "\n".join(f"| `{t}` | {m} |" for t, m in MEANINGS.items())


HOW_TO_READ = f"""
**Generated sequence.** The model writes the grasp as steps (tokens). Each row gives the token,
what it means, and the model's probability for that token given the steps before it; the last row
is the probability of stopping there. The *alternatives* are the next most probable whole
sequences (beam search; widen the beam to see more). The *image-blind baseline* predicts from token
statistics alone: where the model beats it, it is using the images.

**Pseudo-colored views.** The model turns each gray view into three channels with a small learned
layer before its image network; these images show that layer's output as RGB (scaled together over
all views, so colours compare across views).

**Saliency.** Each view with a heat map (Grad-CAM through the view pooling), on one colour scale
for all views (the strip under the maps): bright regions moved the model's answer most. Choose a
single step under *Explain* (or click its row in the sequence table) to see what mattered for it.
The model also reads the mirror image of every view (a mirrored scene has the same grasp) and
averages the two readings, so the maps cover both.

**View effects.** How much the log-probability of the chosen step (or of the whole sequence)
drops when one view is left out and the model reads the others. Positive: the view supported it;
negative: it argued against it; near zero: the other views say the same, which is common, since
views are combined by taking, for every feature, the strongest view.

**Model version** says which model answered (version 1 is the shipped model) and how long it took.

| strategy | sequence |
| --- | --- |
{_strategies()}

| token | meaning |
| --- | --- |
{_tokens()}

**Keyboard:** Alt+P predict · Alt+A accept the prediction · Alt+1 to Alt+7 set a whole
strategy ({', '.join(f"{k} {n}" for n, k in zip(STRATEGIES, range(1, 8)))}) · Alt+S save ·
Alt+N next item of the work queue · Alt+K skip it · Alt+B back to the previous one.
"""

SHORTCUTS = """
<script>
(() => {
  const keys = {"a": "accept-btn", "s": "save-btn", "n": "next-btn", "p": "predict-btn",
                "k": "skip-btn", "b": "back-btn"};
  const strategies = %s;
  strategies.forEach((name, k) => { keys[String(k + 1)] = "strategy-" + name; });
  document.addEventListener("keydown", (ev) => {
    if (!ev.altKey || ev.ctrlKey || ev.metaKey) return;
    // ev.code, not ev.key: Alt+digit types other characters on some keyboard layouts
    const key = ev.code.startsWith("Digit") ? ev.code.slice(5) :
                ev.code.startsWith("Key") ? ev.code.slice(3).toLowerCase() : ev.key.toLowerCase();
    const id = keys[key];
    if (!id) return;
    const root = document.querySelector("gradio-app")?.shadowRoot || document;
    const btn = root.getElementById(id) || document.getElementById(id);
    if (!btn) return;
    ev.preventDefault();
    // the same guard as the mouse: Accept and Save stay disabled until the answer for the
    // views shown is in (a disabled button ignores click(); checked here to say so)
    if (btn.disabled) return;
    btn.click();
  });
  // the open tab is kept in the address (?tab=queue), so a link or a reload opens it again
  document.addEventListener("click", (ev) => {
    const tab = ev.target.closest?.("#tabs [role=tab]");
    if (!tab) return;
    const ids = %s, labels = %s;
    const i = labels.indexOf(tab.textContent.trim());
    if (i < 0) return;
    const url = new URL(window.location.href);
    url.searchParams.set("tab", ids[i]);
    window.history.replaceState(null, "", url);
  });
})();
</script>
""" % (json.dumps(list(STRATEGIES)), json.dumps(list(TABS)), json.dumps(list(TAB_LABELS)))


def load_gate_js(always: bool) -> str:
    """The page load's first step, in the browser: it stops the load there (its error ends
    the chain, and shows nowhere) unless the server has something to set: the user's name
    and role when there are logins (``always``), a tab other than Predict, an example, or
    views handed over from the front page."""
    return """() => {
  const q = new URLSearchParams(window.location.search), tab = q.get("tab");
  if (%s || q.has("example") || q.has("views") || (tab && tab !== %s)) return [];
  throw new Error("a plain load: nothing for the server to set");
}""" % ("true" if always else "false", json.dumps(TABS[0]))


CSS = """
.gradio-container { max-width: 1400px !important; }
/* Gradio draws a bar of its pages even with gr.Navbar(visible=False); the workbench is the only
   one (the front page is not Gradio's), and its header links back */
.nav-holder { display: none !important; }
#steps, #alternatives { font-size: 0.95em; }
#saliency img, #pseudo img, #input-gallery img, #record-views img { image-rendering: pixelated; }
#intro h1 { margin-bottom: 0.2em; }
/* the views gallery as tall as its rows: no empty block under two views */
#input-gallery .grid-wrap { height: auto !important; min-height: 0 !important;
  max-height: none !important; }
/* the views' place before there are any (the gallery joins the page with the first views) */
#item-col:not(:has(#input-gallery))::before { content: "The views appear here."; opacity: 0.7;
  padding: 10px 4px; }
#intro p, .small-note p { margin: 0; }
.small-note { font-size: 0.92em; opacity: 0.85; }
/* an error is written inline where the action was; never a pill over the controls */
[data-testid="status-tracker"]:has(> .error) { display: none !important; }
#headline .answer { padding: 10px 14px; border-radius: 8px; border: 1px solid
  var(--border-color-primary); background: var(--block-background-fill); }
#headline .answer-line { font-size: 1.35em; line-height: 1.35; }
#headline .answer-name { font-weight: 700; }
#headline .answer-prob { font-weight: 700; margin-left: 0.4em; }
#headline .answer-meta { margin-top: 2px; opacity: 0.85; overflow-wrap: anywhere; }
#headline .badge { display: inline-block; font-size: 0.7em; padding: 1px 8px; border-radius: 99px;
  vertical-align: middle; margin-left: 0.4em; font-weight: 600; }
#headline .badge-low { background: #fde68a; color: #713f12; }
#headline .answer-warn, #headline .answer-error { margin-top: 6px; padding: 6px 10px;
  border-radius: 6px; background: #fee2e2; color: #7f1d1d; }
#headline .answer-error { border-color: #f87171; }
#headline .answer-notes { margin-top: 6px; padding: 6px 10px; border-radius: 6px;
  background: #fef3c7; color: #713f12; }
#headline .answer-notes ul { margin: 2px 0 0 1.2em; }
#corrected-hint .hint { font-size: 0.92em; padding: 2px 12px; }
#corrected-hint .hint-warn { color: #9a3412; font-weight: 600; }
#strategy-btns button { font-size: 0.85em; padding: 2px 6px; }
/* table headers wrap between words, never inside one */
#corrections th .header, #steps th .header, #alternatives th .header, #versions th .header,
#comparison th .header { word-break: normal; overflow-wrap: normal; hyphens: none; }
#corrections { font-size: 0.9em; }
#retrain-bar .bar { height: 14px; border-radius: 7px; background: var(--neutral-200);
  overflow: hidden; }
#retrain-bar .bar > div { height: 100%; background: var(--color-accent); }
/* narrow screens: once there is an answer it comes first, the inputs after it */
@media (max-width: 720px) {
  #page > #header { order: -3; }
  #page:has(#headline .has-answer) > #workspace { order: -2; }
  #workspace-row > #answer-col { order: -1; }
  #steps table, #alternatives table { font-size: 0.8em; table-layout: fixed !important; }
  #steps [role=gridcell], #alternatives [role=gridcell] { font-size: 0.8em; }
  /* the queue's Next / Skip / Back at the foot of the screen, near Save wherever it is (the
     answer comes first, so the tab's own row is thousands of pixels below it) */
  #queue-btns { position: fixed; left: 0; right: 0; bottom: 0; z-index: 60; margin: 0;
    padding: 8px 12px; gap: 8px; flex-wrap: nowrap; background: var(--background-fill-primary);
    border-top: 1px solid var(--border-color-primary); box-shadow: 0 -2px 8px rgba(0,0,0,.08); }
  #queue-btns > button { min-width: 0 !important; }
  .gradio-container { padding-bottom: 72px !important; }
/*NARROW*/  /* two views a row, so their captions are whole */
  #input-gallery .grid-container { --grid-cols: 2 !important; }
}
"""



def _narrow_columns() -> str:
    """Steps and alternatives on a phone: the short columns get what their words need, the long
    one (meaning, sequence) the rest; the page's percentages would cut 'step' to 29 px."""
    rest = "calc(100vw - 294px)"  # the table is the page width less 66 px of margins
    rules = []
    for k, width in enumerate(("44px", "96px", rest, "88px")):
        cells = ", ".join(f"#{t} th[data-heading='{k}']" for t in ("steps", "alternatives"))
        body = ", ".join(f"#{t} [role=gridcell][data-col='{k}']"
                         for t in ("steps", "alternatives"))
        rules.append(f"  {cells}\n    {{ width: {width} !important; min-width: {width} !important;"
                     f" max-width: {width} !important; }}\n  {body}\n"
                     f"    {{ width: {width} !important; flex: 0 0 {width} !important; }}\n")
    return "".join(rules)


CSS = CSS.replace("/*NARROW*/", _narrow_columns())

VIEWS_CHANGED = ("The views changed: press **Predict** for their answer (Accept and Save wait "
                 "for it).")


def clear_answer_js(step_headers: list[str], alt_headers: list[str], empty_headline: str) -> str:
    """A browser-only event (no server round trip, so it runs the moment the views change):
    clears the answer and disables Accept and Save. Its outputs, in order: predicted, corrected,
    prediction id, model version, info, raw result, steps, alternatives, baseline, pseudo-colour,
    saliency, share, headline, Accept, Save (``wiring.answer_outputs``)."""
    table = "h => ({__type__: 'update', value: {headers: h, data: []}})"
    return ("() => { const off = {__type__: 'update', interactive: false}; "
            f"const table = {table}; "
            f"return ['', '', '', null, {json.dumps(VIEWS_CHANGED)}, null, "
            f"table({json.dumps(step_headers)}), table({json.dumps(alt_headers)}), '', "
            f"null, null, null, {json.dumps(empty_headline)}, off, off]; }}")
