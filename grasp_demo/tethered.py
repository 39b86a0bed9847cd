"""Subprocesses that end with the process that started them.

A ``spawn`` child imports its target's module, and all that module imports (torch: seconds on a
slow machine), before the target runs; a parent killed in those seconds left the child running on
for nobody. ``tethered_process`` starts the child at ``_main`` here, which needs only the
standard library: it starts watching the parent first, then unpickles the target and its
arguments (importing the rest) and calls it. The parent's own script is imported again in the
child as ``__mp_main__``, so a script that starts such children keeps its heavy imports inside
its functions (``app.py``). The child ignores the terminal's Ctrl+C and leaves on SIGTERM
through its ``finally`` blocks, quietly.
"""

from __future__ import annotations

import multiprocessing
import os
import pickle
import signal
import threading
import time
from collections.abc import Callable
from typing import Any


def exit_with_parent() -> None:
    """End this subprocess as soon as the process that started it is gone (killed, or ended
    without its exit handlers): nobody would read what it makes, and it would hold a core. A
    parent already gone when this is called ends the child at once. It leaves as ``terminate()``
    makes it (SIGTERM, through its cleanups; see ``_main``), or, if the main thread does not get
    there in 5 s, at once: then what it left half-written is a temporary file or folder that the
    next writer replaces or removes."""
    parent = multiprocessing.parent_process()
    if parent is None:
        return

    def watch() -> None:
        parent.join()  # returns when the parent's end of the sentinel pipe closes
        os.kill(os.getpid(), signal.SIGTERM)  # leave as a terminated child does (``_main``)
        time.sleep(5)  # the main thread is held in C code that does not return: go now
        os._exit(1)

    threading.Thread(target=watch, name="exit-with-parent", daemon=True).start()


def _leave(signum: int, frame) -> None:
    raise SystemExit(128 + signum)


def _main(payload: bytes, *live: Any) -> None:
    # Ctrl+C in a terminal reaches the whole process group, but the parent decides: when it
    # stops, multiprocessing terminates its daemonic children. SIGTERM (that, or a cancelled
    # job) leaves through SystemExit, so ``finally`` blocks remove half-written files and
    # multiprocessing releases its semaphores: no traceback, no "leaked semaphore" warning.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, _leave)
    exit_with_parent()
    target, args = pickle.loads(payload)
    target(*live, *args)


def tethered_process(target: Callable, args: tuple = (), live: tuple = (), **kwargs):
    """A ``spawn`` process (no fork of a threaded server) running ``target(*live, *args)`` that
    ends when this process does.

    ``args`` are pickled here and unpickled in the child once it watches its parent; ``live``
    (pipe ends and other multiprocessing objects) are handed over by multiprocessing as usual.
    ``kwargs`` go to ``Process`` (``name``, ``daemon``)."""
    return multiprocessing.get_context("spawn").Process(
        target=_main, args=(pickle.dumps((target, tuple(args))), *live), **kwargs)
