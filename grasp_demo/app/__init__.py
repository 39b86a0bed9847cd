"""The Gradio app: demo, saliency, corrections in SQLite, in-app retraining with model versions.

``build_demo()`` makes the page without launching it; ``queued(demo)`` adds its queue and
``launch_kwargs(demo)`` gives its launch options (limits, allowed paths, auth, keyboard-shortcut
script): ``queued(demo).launch(**launch_kwargs(demo))``.
"""

from .ui import build_demo, launch_kwargs, queued

__all__ = ["build_demo", "launch_kwargs", "queued"]
