"""One retraining from corrections, start to evidence: what the app's job runs, in a subprocess.

``run`` fine-tunes the parent on the training corrections (``fine_tune``), then scores parent and
child scene by scene on the regression set and on the held-out corrections
(``training.regression``). It reads and writes only files, never the app's database, so the app
can run it in a process of its own (``child_main``) with one thread: predictions keep the other
core, and a cancelled job is simply terminated.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from ..spec import seq_key
from .fine_tune import FineTuneOptions, fine_tune
from .regression import (
    REGRESSION_N,
    Paired,
    RegressionRecipe,
    Scores,
    cached_scores,
    held_out_pairs,
    one_builder,
    read_scores,
    scores_of,
    stratified_right,
)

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


def parent_evidence(source: str, parent: int, shipped: str, cache_dir: str,
                    regression_n: int = REGRESSION_N, load: bool = True):
    """The parent's side of a comparison: the regression set (built once and kept as a dataset
    folder) and the parent's answers on it (scored once and cached). One process at a time
    builds them; another waits, then reads them. Returns (parent checkpoint, recipe, scenes,
    the parent's ``Scores``); with ``load`` False (the warm-up), None without reading the
    scenes when both are already there."""
    from ..checkpoint import load_checkpoint

    old = load_checkpoint(source)
    recipe = RegressionRecipe.of_shipped(shipped)
    recipe = RegressionRecipe(recipe.families, n=regression_n, n_views=recipe.n_views)
    size, sets = int(old.config.image_size), Path(cache_dir) / "sets"
    folder = recipe.folder(sets, size)
    with one_builder(Path(cache_dir), folder.name):
        if not load and folder.is_dir() and read_scores(cache_dir, parent, recipe.key):
            return None
        scenes = recipe.scenes(size, cache=sets)
        old_scores = cached_scores(Path(cache_dir), parent, recipe.key,
                                   lambda: scores_of(old.model, scenes))
    return old, recipe, scenes, old_scores


def _scores_at(model, scenes, index: list[int], chunk: int = 256):
    """``scores_of`` the scenes at ``index``, copied out of the set a chunk at a time (not
    half the set at once)."""
    right, prob = [], []
    for k in range(0, len(index), chunk):
        part = scores_of(model, scenes.subset(index[k:k + chunk]))
        right, prob = right + part.right, prob + part.prob
    return Scores(right, prob)


def run(spec: RetrainSpec, progress: Callable[[dict], None] | None = None) -> dict:
    """Fine-tune, then pair old and new answers; returns the weights' path, the fine-tune's
    steps and time, the paired counts per set, the held-out corrections' probabilities and the
    new model's regression scores (None where it was scored on part of the set only:
    ``stratified_right``)."""
    from ..checkpoint import load_checkpoint

    torch.set_num_threads(max(1, spec.threads))
    path, ft = fine_tune(spec.source, spec.train, out=spec.out, options=spec.options,
                         progress=progress)
    if progress is not None:
        progress({"phase": "evaluating"})
    old, recipe, scenes, old_scores = parent_evidence(spec.source, spec.parent, spec.shipped,
                                                      spec.cache_dir, spec.regression_n)
    new = load_checkpoint(path)
    new_right, new_scores, scored = stratified_right(
        old_scores, lambda index: _scores_at(new.model, scenes, index))
    pairs, likelier = {"regression": Paired.of(old_scores.right, new_right, scored)}, None
    if spec.held:
        pairs["corrections"], likelier = held_out_pairs(
            old.model, new.model, _held_set(spec.held, int(old.config.image_size)))
    return {"path": str(path), "steps": ft.get("steps"), "elapsed_s": ft.get("elapsed_s"),
            "pairs": {k: asdict(v) for k, v in pairs.items()},
            "likelier": asdict(likelier) if likelier else None, "regression_key": recipe.key,
            "new_regression": asdict(new_scores) if new_scores else None}


def warm_main(source: str, parent: int, shipped: str, cache_dir: str, regression_n: int) -> None:
    """The app's warm-up subprocess: build the parent's evidence before the first job needs it,
    on one thread at a low priority, so predictions keep the machine. Started tethered
    (``grasp_demo.tethered``): it ends when the app does."""
    os.nice(10)
    torch.set_num_threads(1)
    parent_evidence(source, parent, shipped, cache_dir, regression_n, load=False)


def child_main(conn, spec: RetrainSpec) -> None:
    """The subprocess's entry point: progress, then ("done", result) or ("error", message).
    Started tethered (``grasp_demo.tethered``): it ends when the app does."""
    try:
        result = run(spec, lambda info: conn.send(("progress", info)))
        conn.send(("done", result))
    except SystemExit:  # terminated: cancelled, or the app is stopping; nobody waits to hear
        raise
    except BaseException as exc:  # noqa: BLE001 - whatever stops the job, the app must say it
        conn.send(("error", f"{type(exc).__name__}: {exc}"))
    finally:
        conn.close()
