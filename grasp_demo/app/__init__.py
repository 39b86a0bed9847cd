"""The Gradio app: demo, saliency, corrections in SQLite, in-app retraining with model versions.

``build_demo()`` makes the page without launching it; ``launch_kwargs(demo)`` gives its launch
options (limits, allowed paths, auth, keyboard-shortcut script).
"""

from .ui import build_demo, launch_kwargs

__all__ = ["build_demo", "launch_kwargs"]
