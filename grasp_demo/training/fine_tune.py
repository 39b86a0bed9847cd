"""Fine-tuning a checkpoint on a few labelled scenes: what the app's retraining calls.

The recipe (``FineTuneOptions``' defaults) and the experiments that chose it are in
docs/fine_tuning.md.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

import torch

from ..model import AugmentConfig
from ..model.batch import SceneSet
from .evaluate import evaluate, predict_scenes
from .loop import KEEPS, FitOptions, fit, fit_markov

REPLAYS = ("parent", "plain")  # replay drawn like the parent's training data, or any family plain
TRAINS = ("all", "top")  # every weight, or only the last convolution stage and the head
def _augment() -> AugmentConfig:
    """The corrections' and replay's augmentation: the shipped training's (mirror, faint noise,
    a small zoom and shift, mild photometric changes), within what keeps a correction's label
    exact (spec §3): noise up to sigma 0.03, blur up to 1 px, a zoom within what the camera
    distance jitter (R 0.60 +- 0.05) gives; mirroring is exact (``augment.geometric``)."""
    return AugmentConfig(brightness=0.25, contrast=0.1, gamma=0.1, noise=0.01, blur=0.0,
                         shift=0.03, scale=0.02, hflip=0.5)


@dataclass
class FineTuneOptions:
    """Every knob of a fine-tune, its default the recipe docs/fine_tuning.md measured."""

    epochs: int = 3                # passes over corrections x repeat + replay scenes
    batch_size: int = 16
    lr: float = 3e-4               # peak (after warm-up) of the cosine schedule
    weight_decay: float = 0.0      # AdamW's decay towards zero (``pull`` is towards the parent)
    repeat: int = 4                # copies of the corrections in each pass
    focus: int = 0                 # extra copies of those the parent answers otherwise
    n_replay: int = 320            # generated scenes mixed in, so the model keeps what it knew
    replay: str = "parent"         # how they are drawn: REPLAYS
    n_val: int = 48                # generated scenes (margins applied) scored before and after
    freeze_bn: bool = True         # BatchNorm running statistics stay the parent's
    train: str = "all"             # the weights trained: TRAINS
    pull: float = 0.0              # decoupled L2-SP towards the parent, per unit of lr
    ema: float = 0.0               # decay of a moving average of the weights (0: off)
    distill: float = 10.0          # weight of the KL to the parent's answers on the replay
    #                                (learning without forgetting; 0: off)
    keep: str = "last"             # the weights kept: "last", or "best" on the n_val scenes
    blend: float = 1.0             # share of the fine-tuned weights in the result, the rest the
    #                                parent's (weight-space ensembling, as WiSE-FT; 1: off)
    augment: AugmentConfig | None = field(default_factory=_augment)
    seed: int = 0
    budget_s: float | None = None   # a wall-clock budget (None: bounded by steps, so the same
    #                                job gives the same weights; a budget steers the schedule)
    workers: int = 1               # processes generating the replay scenes

    def check(self) -> "FineTuneOptions":
        """Raise ValueError, with a message a user can act on, for a knob out of bounds."""
        if not 1 <= self.epochs <= 100 or self.batch_size < 1 or not 0 < self.lr < 1:
            raise ValueError("fine-tuning needs 1..100 epochs, batch size >= 1 and 0 < lr < 1")
        if min(self.repeat, self.n_val, self.workers) < 1 or min(self.focus, self.n_replay) < 0:
            raise ValueError("fine-tuning needs repeat >= 1, focus >= 0, n_replay >= 0, "
                             "n_val >= 1 and workers >= 1")
        if self.replay not in REPLAYS or self.keep not in KEEPS or self.train not in TRAINS:
            raise ValueError(f"replay must be one of {REPLAYS}, keep one of {KEEPS} and train "
                             f"one of {TRAINS}")
        if min(self.pull, self.weight_decay, self.distill) < 0 or not 0 <= self.ema < 1:
            raise ValueError("pull, weight_decay and distill must be >= 0, and ema from 0 to "
                             "below 1")
        if not 0 < self.blend <= 1:
            raise ValueError("blend (the fine-tuned weights' share) must be in (0, 1]")
        return self

    def to_dict(self) -> dict:
        d = asdict(self)
        d["augment"] = self.augment.to_dict() if self.augment is not None else None
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "FineTuneOptions":
        """The options of ``to_dict`` (unknown keys refused, missing ones at their defaults)."""
        known = {f.name for f in fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"unknown fine-tuning option(s) {', '.join(sorted(unknown))}; "
                             f"known: {', '.join(sorted(known))}")
        d = dict(d)
        if isinstance(d.get("augment"), dict):
            d["augment"] = AugmentConfig(**d["augment"])
        return cls(**d)


# The recipe's keys that ``generated_scene_set`` draws with (a train command's data recipe).
_DRAW_KEYS = ("families", "jitter", "balanced", "margins", "near", "near_band", "near_strategies")


def replay_recipe(parent_recipe: dict, replay: str) -> dict:
    """How the replay scenes are drawn: like the generated data the parent was trained on (a
    fine-tuned parent passes on its own parent's), or any family with no balance ("plain", or a
    parent trained on a dataset folder, whose recipe is unknown)."""
    if replay == "parent":
        source = parent_recipe.get("replay", parent_recipe)
        if source.get("source") == "generate":
            return {"source": "generate", **{k: source[k] for k in _DRAW_KEYS if k in source},
                    "hard_share": source.get("hard_appearance_share",
                                             source.get("hard_share", 0.0))}
    return {"source": "generate"}


def _draw(recipe: dict, n: int, seed: int, size: int, workers: int, **over) -> SceneSet:
    from ..data.scenes import generated_scene_set
    kw = {k: v for k, v in recipe.items() if k != "source"}
    kw.update(over)
    return generated_scene_set(n, seed, size=size, workers=workers, progress=False, **kw)


def fine_tune(checkpoint: str | os.PathLike, examples: list[tuple[object, list[str]]], *,
              out: str | os.PathLike, options: FineTuneOptions = FineTuneOptions(),
              progress: Callable[[dict], None] | None = None) -> tuple[Path, dict]:
    """Fine-tune a checkpoint on (views (V, H, W) uint8, label tokens) pairs plus replay scenes.

    The corrections (``options.repeat`` copies) are mixed with ``options.n_replay`` generated
    scenes drawn as ``options.replay`` says, and trained on with ``fit`` (the project's one
    optimizer-step path). ``options.n_val`` generated scenes (margins applied) score the model
    before and after. ``progress`` gets {"step", "total", "progress", "loss", "val"} after every
    step. Returns the new checkpoint's path and {"before", "after", "examples_exact", "steps",
    "elapsed_s", "options"}.
    """
    from ..checkpoint import load_checkpoint, save_checkpoint

    o = options.check()
    if not examples:
        raise ValueError("fine-tuning needs at least one labelled example")
    base, new = load_checkpoint(checkpoint), load_checkpoint(checkpoint)
    size = base.config.image_size
    exact = SceneSet.from_items([(v, list(lab), None) for v, lab in examples], size)
    parts = [SceneSet.from_items([(v, list(lab), None) for v, lab in examples] * o.repeat, size)]
    missed = []
    if o.focus > 0:  # the examples that teach something new: the parent answers them otherwise
        before = predict_scenes(base.model, exact, mirror=True).preds
        missed = [e for e, p in zip(examples, before) if p != list(e[1])]
        if missed:
            parts.append(SceneSet.from_items(
                [(v, list(lab), None) for v, lab in missed] * o.focus, size))
    recipe = replay_recipe(base.data_recipe, o.replay)
    n_taught = sum(len(p) for p in parts)  # the replay, drawn last, is what distillation keeps
    if o.n_replay > 0:
        parts.append(_draw(recipe, o.n_replay, o.seed, size, o.workers))
    train = _concat(parts)
    val = _draw(recipe, o.n_val, o.seed + 1, size, o.workers, margins=True, near=0.0)
    fit_opts = FitOptions(epochs=o.epochs, batch_size=o.batch_size, lr=o.lr,
                          weight_decay=o.weight_decay, seed=o.seed, eval_every=0,
                          patience=10_000, keep=o.keep, budget_s=o.budget_s, augment=o.augment,
                          ema=o.ema, freeze_bn=o.freeze_bn, pull=o.pull, distill=o.distill,
                          distill_from=n_taught, progress_bar=False, callback=progress)
    if o.train == "top":
        freeze_lower(new.model)
    result = fit(new.model, train, val, fit_opts)
    if o.blend < 1:
        blend_into(new.model, base.model, o.blend)
    new.model.eval()
    preds = predict_scenes(new.model, exact, mirror=True).preds  # as the app will answer them
    metrics = {"before": evaluate(base.model, val), "after": result["kept"],
               "examples_exact": sum(p == lab for p, lab in zip(preds, exact.labels)) / len(preds),
               "missed_before": len(missed) if o.focus > 0 else None,
               "steps": result["steps"], "elapsed_s": result["elapsed_s"],
               "options": o.to_dict()}
    data_recipe = {"source": "fine_tune", "parent": str(checkpoint), "examples": len(examples),
                   "replay": recipe, "options": o.to_dict()}
    markov = base.raw.get("markov") or fit_markov(train).to_dict()
    extra = {"markov": markov, "parent": str(checkpoint)}
    if o.augment is not None:
        extra["augment"] = o.augment.to_dict()
    path = save_checkpoint(out, new.model, metrics=metrics, data_recipe=data_recipe, extra=extra)
    return path, metrics


def freeze_lower(model: torch.nn.Module) -> None:
    """Train only the top: the pseudo-colouring and every convolution stage below the last one
    (of the backbone and the fovea) keep the parent's weights."""
    model.color.requires_grad_(False)
    for stack in (model.backbone, getattr(model, "fovea", None)):
        if stack is None:
            continue
        convs = [i for i, m in enumerate(stack) if isinstance(m, torch.nn.Conv2d)]
        for m in list(stack)[:convs[-1]]:
            m.requires_grad_(False)


@torch.no_grad()
def blend_into(model: torch.nn.Module, parent: torch.nn.Module, share: float) -> None:
    """model <- share x model + (1 - share) x parent, parameters and float buffers (BatchNorm's
    running statistics) alike; integer buffers (batch counters) stay the model's."""
    theirs = parent.state_dict()
    for name, t in model.state_dict().items():
        if t.is_floating_point():
            t.mul_(share).add_(theirs[name], alpha=1 - share)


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
