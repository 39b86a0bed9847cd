"""``python -m grasp_demo train``: train GraspNet (and fit the Markov baseline) on CPU or GPU.

One function per phase, as in torchvision's reference scripts: ``train_one_epoch``, ``evaluate``
(in ``grasp_demo.evaluate``), ``main`` and ``get_args_parser``. Runs unchanged under
``torchrun --nproc_per_node=N`` (DistributedDataParallel; gloo on CPU, NCCL on GPU).
The retraining job of the app calls ``fine_tune`` in ``grasp_demo.finetune``-style through
:func:`fine_tune` here, which reuses ``train_one_epoch``.
"""

from __future__ import annotations

import argparse
import copy
import json
import math
import os
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import torch
import torch.distributed as dist

from .evaluate import evaluate
from .model import AugmentConfig, GraspNet, GraspNetConfig, MarkovModel, augment_batch
from .model.batch import SceneSet


class TrainError(ValueError):
    """A training option or dataset that cannot be used; the message says what to change."""


# --------------------------------------------------------------------------- data


def load_scene_set(data_dir: str | os.PathLike, size: int) -> SceneSet:
    """A spec-format dataset folder as an in-memory SceneSet (views resized to ``size``)."""
    from .data.dataset_io import load_dataset

    records, views = load_dataset(data_dir)
    return SceneSet.from_items(((v, r.label, r.valid) for r, v in zip(records, views)), size)


def generated_scene_set(n: int, seed: int, *, size: int, n_views: int = 6, families=None,
                        jitter: bool = False, margins: bool = False, balanced: bool = False,
                        workers: int = 2, progress: bool = True) -> SceneSet:
    """``n`` freshly generated scenes (deterministic in the arguments) as a SceneSet."""
    from .data.generate import generate
    from .world.sampler import SamplerOptions

    options = SamplerOptions(balanced=balanced, margins=margins,
                             families=tuple(families) if families else None, jitter=jitter)
    items = generate(n, seed, n_views=n_views, size=size, options=options, workers=workers,
                     progress=progress)
    return SceneSet.from_items(((v, r.label, r.valid) for r, v in items), size)


def load_data(args: argparse.Namespace, size: int, progress: bool
              ) -> tuple[SceneSet, SceneSet, dict]:
    """Training and validation sets per the arguments, and the data recipe saved with the model."""
    fam = args.families.split(",") if args.families else None
    gen = dict(size=size, n_views=args.n_views, families=fam, jitter=args.jitter,
               workers=args.workers, progress=progress)
    if args.data:
        train = load_scene_set(args.data, size)
        recipe = {"source": "data", "path": str(args.data), "n": len(train)}
    else:
        train = generated_scene_set(args.generate, args.seed, balanced=args.balanced, **gen)
        recipe = {"source": "generate", "n": args.generate, "seed": args.seed,
                  "n_views": args.n_views, "size": size, "families": fam, "jitter": args.jitter,
                  "balanced": args.balanced, "margins": False}
    if args.val_data:
        val = load_scene_set(args.val_data, size)
        recipe["val"] = {"source": "data", "path": str(args.val_data), "n": len(val)}
    elif args.data:
        n_val = max(1, int(round(len(train) * args.val_fraction)))
        if n_val >= len(train):
            raise TrainError(f"{len(train)} scenes are too few to hold out {n_val} for validation")
        val, train = train.subset(range(len(train) - n_val, len(train))), train.subset(
            range(len(train) - n_val))
        recipe["val"] = {"source": "split", "n": n_val}
    else:
        val_seed = args.seed + 1 if args.val_seed is None else args.val_seed
        val = generated_scene_set(args.val_n, val_seed, margins=True, **gen)
        recipe["val"] = {"source": "generate", "n": args.val_n, "seed": val_seed, "margins": True}
    if not train.labelled or not val.labelled:
        raise TrainError("every training and validation scene needs a label or a valid set")
    return train, val, recipe


# --------------------------------------------------------------------------- distributed


@dataclass
class Dist:
    rank: int = 0
    world: int = 1
    device: torch.device = field(default_factory=lambda: torch.device("cpu"))

    @property
    def main(self) -> bool:
        return self.rank == 0

    def any(self, flag: bool) -> bool:
        """True on every rank when ``flag`` is True on any (keeps ranks in step)."""
        if self.world == 1:
            return flag
        t = torch.tensor([float(flag)], device=self.device)
        dist.all_reduce(t, op=dist.ReduceOp.MAX)
        return bool(t.item() > 0)


def init_distributed(device: str) -> Dist:
    """Join the process group torchrun describes (WORLD_SIZE > 1), else a single process."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    cuda = device == "cuda" or (device == "auto" and torch.cuda.is_available())
    if world > 1:
        local = int(os.environ.get("LOCAL_RANK", "0"))
        if cuda:
            torch.cuda.set_device(local)
        dist.init_process_group("nccl" if cuda else "gloo")
        dev = torch.device(f"cuda:{local}" if cuda else "cpu")
        return Dist(dist.get_rank(), world, dev)
    return Dist(device=torch.device("cuda" if cuda else "cpu"))


# --------------------------------------------------------------------------- training


@dataclass
class TrainState:
    """What a hook sees and what resuming restores."""

    epoch: int = 0
    step: int = 0
    total_steps: int = 1
    started: float = field(default_factory=time.time)
    elapsed_before: float = 0.0    # seconds trained before a resume
    budget_s: float | None = None
    scenes_seen: int = 0

    @property
    def elapsed(self) -> float:
        return self.elapsed_before + time.time() - self.started

    @property
    def progress(self) -> float:
        """Fraction of training done: by steps, or by time when the time budget binds first."""
        p = self.step / max(1, self.total_steps)
        if self.budget_s:
            p = max(p, self.elapsed / self.budget_s)
        return min(1.0, p)


def lr_at(progress: float, base: float, warmup: float = 0.03, floor: float = 0.02) -> float:
    """Linear warm-up, then cosine decay to ``floor * base``."""
    if progress < warmup:
        return base * (0.1 + 0.9 * progress / warmup)
    q = (progress - warmup) / (1 - warmup)
    return base * (floor + (1 - floor) * 0.5 * (1 + math.cos(math.pi * q)))


def epoch_order(n: int, epoch: int, seed: int, d: Dist, batch_size: int) -> list[torch.Tensor]:
    """This rank's batches of scene indices for an epoch; every rank gets as many batches."""
    g = torch.Generator().manual_seed(seed * 100_003 + epoch)
    perm = torch.randperm(n, generator=g)
    per_rank = n // d.world
    mine = perm[d.rank * per_rank:(d.rank + 1) * per_rank] if d.world > 1 else perm
    return [b for b in mine.split(batch_size) if len(b) > 0]


def train_one_epoch(model: torch.nn.Module, optimizer: torch.optim.Optimizer, scenes: SceneSet,
                    state: TrainState, *, batch_size: int, lr: float, seed: int = 0,
                    augment: AugmentConfig | None = None, d: Dist = Dist(),
                    on_step: Callable[[TrainState, float], bool] | None = None,
                    clip: float = 5.0) -> dict:
    """One pass over ``scenes`` (this rank's share). The one optimizer-step path of the project.

    ``on_step(state, loss)`` runs after every step (progress, evaluation, checkpoints, time
    budget); returning True ends the epoch early. Returns {"loss", "steps", "scenes", "stopped"}.
    """
    model.train()
    g = torch.Generator().manual_seed(seed * 7919 + state.epoch * 31 + d.rank)
    total, steps, seen, stopped = 0.0, 0, 0, False
    for idx in epoch_order(len(scenes), state.epoch, seed, d, batch_size):
        b = scenes.batch(idx)
        views, mask = b.views, b.mask
        if augment is not None:
            views, mask = augment_batch(views, mask, augment, g)
        for group in optimizer.param_groups:
            group["lr"] = lr_at(state.progress, lr)
        _, loss = model(views.to(d.device), mask.to(d.device), b.tokens.to(d.device),
                        b.scene_index.to(d.device), b.weights.to(d.device))
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), clip)
        optimizer.step()
        state.step += 1
        state.scenes_seen += len(idx) * d.world
        total, steps, seen = total + float(loss), steps + 1, seen + len(idx)
        if on_step is not None and on_step(state, float(loss)):
            stopped = True
            break
    return {"loss": total / max(1, steps), "steps": steps, "scenes": seen, "stopped": stopped}


def fit_markov(scenes: SceneSet, order: int = 3, alpha: float = 0.1) -> MarkovModel:
    """The image-blind baseline fitted on the same targets as the LSTM."""
    return MarkovModel(order, alpha, scenes.vocab).fit(scenes.all_targets())


# --------------------------------------------------------------------------- the loop


@dataclass
class FitOptions:
    """How ``fit`` trains; the CLI fills it from its flags, ``fine_tune`` from its arguments."""

    epochs: int = 30
    batch_size: int = 32
    lr: float = 2e-3
    weight_decay: float = 1e-4
    seed: int = 0
    eval_every: int = 300          # steps between validations (and at each epoch's end)
    patience: int = 8              # validations without improvement before stopping
    beam: int = 1                  # decoding used for validation
    budget_s: float | None = None  # wall-clock budget of the loop
    augment: AugmentConfig | None = field(default_factory=AugmentConfig)
    progress_bar: bool = True
    callback: Callable[[dict], None] | None = None  # gets {"step", "total", "loss", ...}


def _better(a: dict, b: dict | None) -> bool:
    """Validation order: valid rate, then canonical rate, then lower NLL."""
    if b is None:
        return True
    key = lambda m: (m["valid_rate"], m["canonical_rate"], -m["nll"])  # noqa: E731
    return key(a) > key(b)


def _sync_buffers(net: torch.nn.Module, d: Dist) -> None:
    """Give every rank rank 0's BatchNorm statistics, so validation agrees everywhere."""
    if d.world > 1:
        for b in net.buffers():
            dist.broadcast(b, 0)


class _Loop:
    """Hooks of one fit: progress, periodic validation, early stopping, resume checkpoints."""

    def __init__(self, net: GraspNet, val: SceneSet, opts: FitOptions, d: Dist,
                 resume_path: Path | None, total_steps: int, save_resume: Callable[[], None]):
        from tqdm import tqdm
        self.net, self.val, self.opts, self.d = net, val, opts, d
        self.best: dict | None = None
        self.best_state = copy.deepcopy(net.state_dict())
        self.bad, self.history, self.last_loss = 0, [], float("nan")
        self.save_resume = save_resume
        self.bar = tqdm(total=total_steps, disable=not (d.main and opts.progress_bar),
                        desc="train", unit="step", dynamic_ncols=True)

    def validate(self, state: TrainState) -> bool:
        """Score the model; returns True when early stopping says stop."""
        _sync_buffers(self.net, self.d)
        m = evaluate(self.net, self.val, beam=self.opts.beam, device=self.d.device)
        m.update(step=state.step, epoch=state.epoch, elapsed_s=round(state.elapsed, 1),
                 train_loss=self.last_loss)
        self.history.append(m)
        if _better(m, self.best):
            self.best, self.bad = m, 0
            self.best_state = copy.deepcopy(self.net.state_dict())
        else:
            self.bad += 1
        self.bar.set_postfix(loss=f"{self.last_loss:.3f}", val=f"{m['valid_rate']:.3f}",
                             canon=f"{m['canonical_rate']:.3f}", nll=f"{m['nll']:.3f}")
        if self.d.main:
            self.save_resume()
        return self.d.any(self.bad >= self.opts.patience)

    def on_step(self, state: TrainState, loss: float) -> bool:
        self.last_loss = loss if math.isnan(self.last_loss) else 0.9 * self.last_loss + 0.1 * loss
        self.bar.update(1)
        if state.step % 10 == 0:
            self.bar.set_postfix(loss=f"{self.last_loss:.3f}", refresh=False)
        if self.opts.callback is not None and self.d.main:
            self.opts.callback({"step": state.step, "total": state.total_steps,
                                "progress": state.progress, "loss": self.last_loss,
                                "val": self.best})
        over = self.d.any(state.budget_s is not None and state.elapsed >= state.budget_s)
        if over or (self.opts.eval_every and state.step % self.opts.eval_every == 0):
            return self.validate(state) or over
        return False


def fit(net: GraspNet, train: SceneSet, val: SceneSet, opts: FitOptions, *, d: Dist = Dist(),
        resume_path: str | os.PathLike | None = None) -> dict:
    """Train ``net`` in place, keep the best validated weights; returns the history and best.

    ``resume_path`` (a resume file written by an earlier fit, ``last.pt``) is read when it exists
    and rewritten after every validation.
    """
    from torch.nn.parallel import DistributedDataParallel as DDP

    net.to(d.device)
    model = DDP(net) if d.world > 1 else net
    params = [p for p in net.parameters() if p.requires_grad]
    optimizer = torch.optim.AdamW(params, lr=opts.lr, weight_decay=opts.weight_decay)
    steps_per_epoch = len(epoch_order(len(train), 0, opts.seed, d, opts.batch_size))
    state = TrainState(total_steps=opts.epochs * steps_per_epoch, budget_s=opts.budget_s)
    resume_path = Path(resume_path) if resume_path else None

    def save_resume() -> None:
        if resume_path is None:
            return
        from .checkpoint import save_checkpoint
        save_checkpoint(resume_path, net, extra={
            "optimizer": optimizer.state_dict(), "best_model": loop.best_state,
            "resume": {"epoch": state.epoch, "step": state.step, "elapsed": state.elapsed,
                       "scenes_seen": state.scenes_seen, "bad": loop.bad,
                       "best": loop.best, "history": loop.history}})

    loop = _Loop(net, val, opts, d, resume_path, state.total_steps, save_resume)
    if resume_path is not None and resume_path.is_file():
        _restore(resume_path, net, optimizer, state, loop)
    stopped = False
    while state.epoch < opts.epochs and not stopped:
        r = train_one_epoch(model, optimizer, train, state, batch_size=opts.batch_size,
                            lr=opts.lr, seed=opts.seed, augment=opts.augment, d=d,
                            on_step=loop.on_step)
        stopped = r["stopped"]
        if not stopped:
            state.epoch += 1
            if not loop.history or loop.history[-1]["step"] != state.step:
                stopped = loop.validate(state)
    loop.bar.close()
    net.load_state_dict(loop.best_state)
    return {"best": loop.best, "history": loop.history, "steps": state.step,
            "epochs": state.epoch, "elapsed_s": round(state.elapsed, 1),
            "scenes_seen": state.scenes_seen,
            "scenes_per_s": round(state.scenes_seen / max(1e-9, state.elapsed), 2)}


def _restore(path: Path, net: GraspNet, optimizer: torch.optim.Optimizer, state: TrainState,
             loop: _Loop) -> None:
    """Continue where a resume file left off (weights, optimizer, counters, best so far)."""
    from .checkpoint import read_checkpoint
    ckpt = read_checkpoint(path)
    if ckpt["config"] != net.config.to_dict():
        raise TrainError(f"{path}: was trained with another model config; use a new --run-dir")
    net.load_state_dict(ckpt["model"])
    optimizer.load_state_dict(ckpt["optimizer"])
    r = ckpt["resume"]
    state.epoch, state.step, state.scenes_seen = r["epoch"], r["step"], r["scenes_seen"]
    state.elapsed_before = r["elapsed"]
    loop.best, loop.bad, loop.history = r["best"], r["bad"], r["history"]
    loop.best_state = ckpt["best_model"]
    loop.bar.update(state.step)


# --------------------------------------------------------------------------- the command


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The train command's flags (kebab-case, with defaults)."""
    a = parser.add_argument
    src = parser.add_mutually_exclusive_group(required=True)
    src.add_argument("--data", metavar="DIR", help="train on this spec-format dataset folder")
    src.add_argument("--generate", type=int, metavar="N", help="train on N freshly generated scenes")
    a("--val-data", metavar="DIR", help="validation dataset (default: generated, or a split)")
    a("--val-fraction", type=float, default=0.05, help="held-out share of --data (default 0.05)")
    a("--val-n", type=int, default=600, help="generated validation scenes (default 600)")
    a("--val-seed", type=int, default=None, help="seed of generated validation (default seed+1)")
    a("--seed", type=int, default=0, help="seed of data generation, init and order (default 0)")
    a("--families", metavar="a,b,...", help="shape families to generate (default all)")
    a("--jitter", action="store_true", help="jitter the cameras of generated scenes (§3)")
    a("--balanced", action="store_true", help="balance the canonical strategies when generating")
    a("--n-views", type=int, default=6, help="views per generated scene (default 6)")
    a("--workers", type=int, default=2, help="generator worker processes (default 2)")
    a("--backbone", default="compact", help="compact | tiny | vgg11_bn | vgg16_bn")
    a("--backbone-weights", metavar="PATH", help="local torchvision VGG state dict (no downloads)")
    a("--freeze-backbone", action="store_true", help="train everything but the backbone")
    a("--color", default="learned", help="learned | replicate | gray1 (default learned)")
    a("--pool", default="max", help="view pooling: max | mean (default max)")
    a("--seed-mode", default="input", help="LSTM seeding: input | state (default input)")
    a("--image-size", type=int, default=128, help="model input size in pixels (default 128)")
    a("--epochs", type=int, default=30, help="passes over the training set (default 30)")
    a("--batch-size", type=int, default=32, help="scenes per step and process (default 32)")
    a("--lr", type=float, default=2e-3, help="peak learning rate, AdamW (default 2e-3)")
    a("--weight-decay", type=float, default=1e-4, help="AdamW weight decay (default 1e-4)")
    a("--eval-every", type=int, default=300, help="steps between validations (default 300)")
    a("--patience", type=int, default=8, help="validations without gain before stopping")
    a("--no-augment", action="store_true", help="switch the data augmentation off")
    a("--time-budget-min", type=float, default=None, help="stop after this many minutes in all")
    a("--out", default="weights/grasp_net.pt", help="final checkpoint (default weights/grasp_net.pt)")
    a("--markov-out", default=None, help="Markov baseline JSON (default: markov.json beside --out)")
    a("--run-dir", default=None, help="folder for config.json, log.jsonl, last.pt (default runs/…)")
    a("--resume", action="store_true", help="continue from --run-dir/last.pt")
    a("--threads", type=int, default=None, help="torch threads per process (default: cores/procs)")
    a("--device", default="auto", choices=("auto", "cpu", "cuda"), help="default auto")
    a("--quiet", action="store_true", help="no progress bars")


def get_args_parser(add_help: bool = True) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(description="Train GraspNet", add_help=add_help)
    add_arguments(parser)
    return parser


def model_config(args: argparse.Namespace) -> GraspNetConfig:
    from .model.config import ConfigError
    try:
        return GraspNetConfig(backbone=args.backbone, color=args.color, pool=args.pool,
                              seed_mode=args.seed_mode, image_size=args.image_size,
                              freeze_backbone=args.freeze_backbone)
    except ConfigError as exc:
        raise TrainError(str(exc)) from None


def _check(args: argparse.Namespace) -> None:
    bad = [(f, v) for f, v in (("--epochs", args.epochs), ("--batch-size", args.batch_size),
                                ("--val-n", args.val_n), ("--n-views", args.n_views),
                                ("--image-size", args.image_size), ("--workers", args.workers))
           if v is not None and v < 1]
    if args.generate is not None and args.generate < 2:
        bad.append(("--generate", args.generate))
    if bad:
        raise TrainError(", ".join(f"{f} must be at least 1 (2 for --generate), got {v}"
                                   for f, v in bad))
    if not 0 < args.val_fraction < 1:
        raise TrainError(f"--val-fraction must be in (0, 1), got {args.val_fraction}")
    if args.backbone_weights and not Path(args.backbone_weights).is_file():
        raise TrainError(f"--backbone-weights {args.backbone_weights}: no such file")


def build_model(args: argparse.Namespace) -> GraspNet:
    """A fresh GraspNet for the flags; ``--backbone-weights`` loads a local VGG state dict."""
    from .model.backbone import load_backbone_weights
    torch.manual_seed(args.seed)
    net = GraspNet(model_config(args))
    if args.backbone_weights:
        state = torch.load(args.backbone_weights, map_location="cpu", weights_only=True)
        try:
            load_backbone_weights(net.backbone, state)
        except ValueError as exc:
            raise TrainError(f"--backbone-weights {args.backbone_weights}: {exc}") from None
    return net


def _write_json(path: Path, obj: dict) -> None:
    """Atomic JSON write (temp file + os.replace)."""
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(obj, indent=2, default=str) + "\n")
    os.replace(tmp, path)


def _prepare_run(args: argparse.Namespace, d: Dist) -> Path:
    run_dir = Path(args.run_dir or Path("runs") / Path(args.out).stem)
    if d.main:
        if (run_dir / "last.pt").exists() and not args.resume:
            raise TrainError(f"{run_dir}/last.pt exists: pass --resume to continue it, or choose "
                             "another --run-dir")
        run_dir.mkdir(parents=True, exist_ok=True)
    return run_dir


def run(args: argparse.Namespace, d: Dist) -> dict:
    """The train command without its error handling; returns the final metrics."""
    from .checkpoint import save_checkpoint
    from .evaluate import evaluate_markov

    t0 = time.time()
    _check(args)
    run_dir = _prepare_run(args, d)
    net = build_model(args)
    train, val, recipe = load_data(args, net.config.image_size, d.main and not args.quiet)
    budget = None
    if args.time_budget_min is not None:  # the budget covers data preparation and the final save
        budget = max(1.0, args.time_budget_min * 60 - (time.time() - t0) - 15)
    opts = FitOptions(epochs=args.epochs, batch_size=args.batch_size, lr=args.lr,
                      weight_decay=args.weight_decay, seed=args.seed, eval_every=args.eval_every,
                      patience=args.patience, budget_s=budget, progress_bar=not args.quiet,
                      augment=None if args.no_augment else AugmentConfig())
    train_args = {k: v for k, v in vars(args).items() if k not in ("func", "parser")}
    if d.main:
        _write_json(run_dir / "config.json", {
            "model": net.config.to_dict(), "augment": opts.augment and opts.augment.to_dict(),
            "train": train_args, "world_size": d.world, "data_recipe": recipe})
    result = fit(net, train, val, opts, d=d, resume_path=run_dir / "last.pt")
    if not d.main:
        return result
    markov = fit_markov(train)
    metrics = {"val": result["best"], "val_markov": evaluate_markov(markov, val.labels, val.valids),
               **{k: result[k] for k in ("steps", "epochs", "elapsed_s", "scenes_seen",
                                         "scenes_per_s")}, "world_size": d.world}
    out = save_checkpoint(args.out, net, metrics=metrics, data_recipe=recipe,
                          extra={"markov": markov.to_dict(), "train_args": train_args,
                                 "augment": opts.augment and opts.augment.to_dict()})
    markov_out = Path(args.markov_out) if args.markov_out else out.with_name("markov.json")
    _write_json(markov_out, markov.to_dict())
    with open(run_dir / "log.jsonl", "w") as f:
        f.writelines(json.dumps(h, default=str) + "\n" for h in result["history"])
    return metrics


def main(args: argparse.Namespace) -> int:
    from .checkpoint import CheckpointError
    from .data.dataset_io import DatasetError

    d = init_distributed(args.device)
    local = int(os.environ.get("LOCAL_WORLD_SIZE", str(d.world)))
    torch.set_num_threads(args.threads or max(1, (os.cpu_count() or 1) // local))
    try:
        metrics = run(args, d)
    except (TrainError, DatasetError, CheckpointError, ValueError) as exc:
        print(f"python -m grasp_demo train: error: {exc}", file=sys.stderr)
        return 2
    finally:
        if d.world > 1 and dist.is_initialized():
            dist.destroy_process_group()
    if d.main:
        val = metrics["val"] or {}
        print(f"saved {args.out}: val valid_rate {val.get('valid_rate', float('nan')):.4f} "
              f"canonical_rate {val.get('canonical_rate', float('nan')):.4f} "
              f"({metrics['steps']} steps, {metrics['elapsed_s']:.0f} s, "
              f"{metrics['scenes_per_s']:.1f} scenes/s)", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main(get_args_parser().parse_args()))
