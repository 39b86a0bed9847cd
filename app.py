"""GraspWorld demo app (placeholder).

The model and the real app are not ready yet; this page says so and predicts nothing. Run it with
``python app.py``; tests import ``build_demo()`` without launching it.
"""

from __future__ import annotations

import os

os.environ["GRADIO_ANALYTICS_ENABLED"] = "False"  # before gradio is imported: stay offline
os.environ.setdefault("HF_HUB_OFFLINE", "1")

import gradio as gr  # noqa: E402

NOTICE = """
# GraspWorld — grasp-strategy prediction for a soft hand

**Not ready yet.** The model that reads a scene's views and names a grasp strategy has not been
trained, so this page cannot predict anything, and it does not pretend to.

What works today is the dataset generator:

```
python -m grasp_demo generate --out data/train --n 1000 --balanced
```

It renders scenes of one object on a table (with its front edge and an optional wall) from a ring of
cameras and labels each with the strategies a soft hand would use: `TOP`, `PINCH`, `SIDE`, `EDGE`,
`WALL`, `FLIP` or `FAIL`. Example scenes, one per strategy, are in `examples/`.
"""


def build_demo() -> gr.Blocks:
    """The placeholder page: a notice only, no inputs, no prediction."""
    with gr.Blocks(title="GraspWorld (not ready yet)") as demo:
        gr.Markdown(NOTICE, elem_id="notice")
    return demo


if __name__ == "__main__":
    build_demo().launch()
