"""The Gradio app: demo, saliency, corrections in SQLite, in-app retraining with model versions.

``build_demo()`` makes the page without launching it; ``queued(demo)`` adds its queue and
``launch_kwargs(demo)`` gives its launch options (limits, allowed paths, auth, keyboard-shortcut
script): ``queued(demo).launch(**launch_kwargs(demo))``.
"""

__all__ = ["build_demo", "launch_kwargs", "queued"]


def __getattr__(name: str):
    # Gradio and torch load with the page's module, not with the package: app.py checks its
    # arguments and its data folder (``app.store``) before it pays for them.
    if name in __all__:
        from . import ui

        return getattr(ui, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
