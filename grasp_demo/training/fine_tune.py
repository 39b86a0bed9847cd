"""Fine-tuning a checkpoint on a few labelled scenes: what the app's retraining calls."""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path

import torch

from ..model.batch import SceneSet
from .evaluate import evaluate
from .loop import FitOptions, fit, fit_markov


def fine_tune(checkpoint: str | os.PathLike, examples: list[tuple[object, list[str]]], *,
              out: str | os.PathLike, n_generated: int = 200, n_val: int = 100, seed: int = 0,
              epochs: int = 3, lr: float = 3e-4, batch_size: int = 16, repeat: int = 1,
              budget_s: float | None = None, progress: Callable[[dict], None] | None = None,
              workers: int = 1) -> tuple[Path, dict]:
    """Fine-tune a checkpoint on (views (V, H, W) uint8, label tokens) pairs plus generated scenes.

    What the app's retraining can call: the corrections are repeated ``repeat`` times and mixed
    with ``n_generated`` fresh scenes (so the model keeps what it knew); ``n_val`` generated scenes
    (margins applied) measure the model before and after. ``progress`` gets {"step", "total",
    "progress", "loss", "val"} after every step. Returns the new checkpoint's path and
    {"before", "after", "examples_exact", "steps", "elapsed_s"}.
    """
    from ..checkpoint import load_checkpoint, save_checkpoint
    from ..data.scenes import generated_scene_set

    base, new = load_checkpoint(checkpoint), load_checkpoint(checkpoint)
    size = base.config.image_size
    own = SceneSet.from_items([(v, list(lab), None) for v, lab in examples] * max(1, repeat), size)
    parts = [own]
    if n_generated > 0:
        parts.append(generated_scene_set(n_generated, seed, size=size, workers=workers,
                                         progress=False))
    train = _concat(parts)
    val = generated_scene_set(n_val, seed + 1, size=size, margins=True, workers=workers,
                              progress=False)
    opts = FitOptions(epochs=epochs, batch_size=batch_size, lr=lr, seed=seed, eval_every=0,
                      patience=10_000, budget_s=budget_s, progress_bar=False, callback=progress)
    result = fit(new.model, train, val, opts)
    new.model.eval()
    exact = SceneSet.from_items([(v, list(lab), None) for v, lab in examples], size)
    from .evaluate import predict_scenes
    preds = predict_scenes(new.model, exact, mirror=True).preds  # as the app will answer them
    metrics = {"before": evaluate(base.model, val), "after": result["best"],
               "examples_exact": sum(p == lab for p, lab in zip(preds, exact.labels)) / len(preds),
               "steps": result["steps"], "elapsed_s": result["elapsed_s"]}
    recipe = {"source": "fine_tune", "parent": str(checkpoint), "examples": len(examples),
              "repeat": repeat, "generated": n_generated, "seed": seed}
    markov = base.raw.get("markov") or fit_markov(train).to_dict()
    path = save_checkpoint(out, new.model, metrics=metrics, data_recipe=recipe,
                           extra={"markov": markov, "parent": str(checkpoint)})
    return path, metrics


def _concat(parts: list[SceneSet]) -> SceneSet:
    """One SceneSet from several of the same image size (views padded to the widest)."""
    V = max(p.views.shape[1] for p in parts)
    views, masks = [], []
    for p in parts:
        pad = V - p.views.shape[1]
        views.append(torch.nn.functional.pad(p.views, (0, 0, 0, 0, 0, pad)))
        masks.append(torch.nn.functional.pad(p.mask, (0, pad)))
    return SceneSet(torch.cat(views), torch.cat(masks), sum((p.labels for p in parts), []),
                    sum((p.valids for p in parts), []), parts[0].vocab,
                    torch.cat([p.dims for p in parts]), torch.cat([p.dims_known for p in parts]))
