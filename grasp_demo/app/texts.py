"""Fixed texts of the page: the how-to-read panel, the keyboard-shortcut script and the CSS."""

from __future__ import annotations

import json

from ..spec import MEANINGS, STRATEGIES

INTRO = """
# GraspWorld: which grasp would a soft hand use?
Upload 1 to 12 views of **one object on a table** (or load an example), press **Predict**, and read
what the model proposes and why. Annotators correct the answer and save it; the corrections can
retrain the model from inside the app.
"""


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

**Saliency.** Each view with a heat map (Grad-CAM through the view pooling): bright regions moved
the model's answer most. Choose a single step under *Explain* (or click its row in the sequence table) to see what
mattered for that token.
Views are combined by taking, for every feature, the strongest view; the bar plot shows each
view's share of the pooled features. A view with no heat and a small share barely counted.
The model also reads the mirror image of every view (a mirrored scene has the same grasp) and
averages the two readings, so the maps and shares cover both.

**Model version** says which model answered (version 1 is the shipped model) and how long it took.

| strategy | sequence |
| --- | --- |
{_strategies()}

| token | meaning |
| --- | --- |
{_tokens()}

**Keyboard:** Alt+A accept the prediction · Alt+S save · Alt+N next item of the work queue ·
Alt+P predict.
"""

SHORTCUTS = """
<script>
(() => {
  const keys = {"a": "accept-btn", "s": "save-btn", "n": "next-btn", "p": "predict-btn"};
  document.addEventListener("keydown", (ev) => {
    if (!ev.altKey || ev.ctrlKey || ev.metaKey) return;
    const id = keys[ev.key.toLowerCase()];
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
})();
</script>
"""

CSS = """
#steps, #alternatives { font-size: 0.95em; }
.gradio-container { max-width: 1400px !important; }
#saliency img, #pseudo img, #input-gallery img { image-rendering: pixelated; }
"""

VIEWS_CHANGED = ("The views changed: press **Predict** for their answer (Accept and Save wait "
                 "for it).")


def clear_answer_js(step_headers: list[str], alt_headers: list[str]) -> str:
    """A browser-only event (no server round trip, so it runs the moment the views change):
    clears the answer and disables Accept and Save. Its outputs, in order: predicted, corrected,
    prediction id, model version, info, raw result, steps, alternatives, baseline, pseudo-colour,
    saliency, share, Accept, Save (``wiring.answer_outputs``)."""
    table = "h => ({__type__: 'update', value: {headers: h, data: []}})"
    return ("() => { const off = {__type__: 'update', interactive: false}; "
            f"const table = {table}; "
            f"return ['', '', '', null, {json.dumps(VIEWS_CHANGED)}, null, "
            f"table({json.dumps(step_headers)}), table({json.dumps(alt_headers)}), '', "
            "null, null, null, off, off]; }")
