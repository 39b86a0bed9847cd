"""One retraining from corrections, start to evidence: what the app's job runs, in a subprocess.

``run`` fine-tunes the parent on the training corrections (``fine_tune``), then scores parent and
child scene by scene on the regression set and on the held-out corrections
(``training.regression``). It reads and writes only files, never the app's database, so the app
can run it in a process of its own (``child_main``) with one thread: predictions keep the other
core, and a cancelled job is simply terminated.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from ..spec import seq_key
from .fine_tune import FineTuneOptions, fine_tune
from .regression import REGRESSION_N, Paired, RegressionRecipe, cached_right, right_answers

Example = tuple[np.ndarray, list[str]]  # views (V, H, W) uint8 and the corrected tokens


@dataclass
class RetrainSpec:
    """Everything one retraining needs, picklable for a subprocess."""

    source: str                  # the parent version's weights
    parent: int                  # its version id (names its cached regression scores)
    shipped: str                 # the shipped weights, whose recipe draws the regression set
    out: str                     # where the new weights go
    cache_dir: str               # cached regression scores, one file a version, and the set
    train: list[Example]
    held: list[Example]
    options: FineTuneOptions = field(default_factory=FineTuneOptions)
    regression_n: int = REGRESSION_N
    threads: int = 1


def _held_set(held: list[Example], size: int):
    from ..model.batch import SceneSet
    return SceneSet.from_items([(v, toks, {seq_key(toks): 1.0}) for v, toks in held], size)


def run(spec: RetrainSpec, progress: Callable[[dict], None] | None = None) -> dict:
    """Fine-tune, then pair old and new answers; returns the weights' path, the fine-tune's
    steps and time, the paired counts per set and the new model's regression answers."""
    from ..checkpoint import load_checkpoint

    torch.set_num_threads(max(1, spec.threads))
    path, ft = fine_tune(spec.source, spec.train, out=spec.out, options=spec.options,
                         progress=progress)
    if progress is not None:
        progress({"phase": "evaluating"})
    old, new = load_checkpoint(spec.source), load_checkpoint(path)
    recipe = RegressionRecipe.of_shipped(spec.shipped)
    recipe = RegressionRecipe(recipe.families, n=spec.regression_n, n_views=recipe.n_views)
    size = int(old.config.image_size)
    scenes = recipe.scenes(size, cache=Path(spec.cache_dir) / "sets")
    old_right = cached_right(Path(spec.cache_dir), spec.parent, recipe.key,
                             lambda: right_answers(old.model, scenes))
    new_right = right_answers(new.model, scenes)
    pairs = {"regression": Paired.of(old_right, new_right)}
    if spec.held:
        held = _held_set(spec.held, size)
        pairs["corrections"] = Paired.of(right_answers(old.model, held),
                                         right_answers(new.model, held))
    return {"path": str(path), "steps": ft.get("steps"), "elapsed_s": ft.get("elapsed_s"),
            "pairs": {k: asdict(v) for k, v in pairs.items()}, "regression_key": recipe.key,
            "new_regression_right": [int(r) for r in new_right]}


def child_main(conn, spec: RetrainSpec) -> None:
    """The subprocess's entry point: progress, then ("done", result) or ("error", message)."""
    try:
        result = run(spec, lambda info: conn.send(("progress", info)))
        conn.send(("done", result))
    except BaseException as exc:  # noqa: BLE001 - whatever stops the job, the app must say it
        conn.send(("error", f"{type(exc).__name__}: {exc}"))
    finally:
        conn.close()
