"""The training loop: one optimizer-step path (``train_one_epoch``), hooks, early stopping,
resuming and DistributedDataParallel. The train command and the app's retraining both use it.
"""

from __future__ import annotations

import copy
import math
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import torch
import torch.distributed as dist

from ..model import AugmentConfig, GraspNet, MarkovModel, augment_batch
from ..model.augment import augment_streams, streams_supported
from ..model.batch import SceneSet
from ..model.vocab import PAD_ID
from .evaluate import evaluate


class TrainError(ValueError):
    """A training option or dataset that cannot be used; the message says what to change."""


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
    epoch_step: int = 0            # batches of the current epoch already trained on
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


LR_SCHEDULES = ("cosine", "linear")
KEEPS = ("best", "last")  # which weights a fit ends with
LR_FLOOR = 0.02  # the learning rate at the end of a schedule, as a share of its peak


def lr_at(progress: float, base: float, warmup: float = 0.03, floor: float = LR_FLOOR,
          schedule: str = "cosine") -> float:
    """Linear warm-up, then cosine (or linear) decay to ``floor * base``."""
    if progress < warmup:
        return base * (0.1 + 0.9 * progress / warmup)
    q = (progress - warmup) / (1 - warmup)
    fall = 1 - q if schedule == "linear" else 0.5 * (1 + math.cos(math.pi * q))
    return base * (floor + (1 - floor) * fall)


def epoch_order(n: int, epoch: int, seed: int, d: Dist, batch_size: int) -> list[torch.Tensor]:
    """This rank's batches of scene indices for an epoch; every rank gets as many batches."""
    g = torch.Generator().manual_seed(seed * 100_003 + epoch)
    perm = torch.randperm(n, generator=g)
    per_rank = n // d.world
    mine = perm[d.rank * per_rank:(d.rank + 1) * per_rank] if d.world > 1 else perm
    return [b for b in mine.split(batch_size) if len(b) > 0]


PRECISIONS = ("fp32", "bf16")


def autocast(device: torch.device, precision: str):
    """The forward pass's autocast context: bf16 matmuls and convs (AMX / tensor cores), or none.

    Weights, optimizer state and the loss reduction stay fp32; only the activations of convs,
    linears and the LSTM run in bf16 (the LSTM stays fp32 on CPUs where oneDNN has no bf16 LSTM,
    those without AVX-512 or AMX: ``Decoder._lstm``).
    """
    if precision not in PRECISIONS:
        raise TrainError(f"precision {precision!r}; choose one of {PRECISIONS}")
    return torch.autocast(device.type, dtype=torch.bfloat16, enabled=precision == "bf16")


def train_one_epoch(model: torch.nn.Module, optimizer: torch.optim.Optimizer, scenes: SceneSet,
                    state: TrainState, *, batch_size: int, lr: float, seed: int = 0,
                    augment: AugmentConfig | None = None, d: Dist = Dist(),
                    on_step: Callable[[TrainState, float], bool] | None = None,
                    clip: float = 5.0, precision: str = "fp32", by_stream: bool = True,
                    average_every: int = 0, schedule: str = "cosine",
                    lr_floor: float = LR_FLOOR, freeze_bn: bool = False,
                    anchor: list[torch.Tensor] | None = None, pull: float = 0.0,
                    teacher: torch.nn.Module | None = None, distill: float = 0.0,
                    distill_from: int = 0) -> dict:
    """One pass over ``scenes`` (this rank's share). The one optimizer-step path of the project.

    ``on_step(state, loss)`` runs after every step (progress, evaluation, checkpoints, time
    budget); returning True ends the epoch early. ``precision`` "bf16" runs the forward pass
    under bf16 autocast. The augmentation is made on what the model's streams read where it
    can be (``augment.streams_supported``); ``by_stream=False`` makes it on the whole views
    always (the benchmark compares the two). ``average_every`` K > 0 (local SGD, under torchrun
    with ``model`` not wrapped in DistributedDataParallel): every process steps on its own
    gradients, and the parameters are averaged over the processes after every K-th step.
    ``freeze_bn`` keeps the BatchNorm layers in eval mode (their running statistics stay as
    they were). ``anchor`` (one tensor per trainable parameter, in ``parameters()`` order) with
    ``pull`` > 0 moves every parameter after each step towards its anchor by lr x ``pull`` of
    the difference: L2-SP decoupled from the adaptive step, as AdamW decouples weight decay.
    ``teacher`` (a frozen model) with ``distill`` > 0 adds ``distill`` x the KL divergence of the
    model's next-token distributions from the teacher's, teacher-forced on the labels, for the
    scenes at index ``distill_from`` and on (learning without forgetting: what the model answered
    before is kept where it should be, not only its argmax).
    Returns {"loss", "steps", "scenes", "stopped"}.
    """
    model.train()
    if freeze_bn:
        for m in model.modules():
            if isinstance(m, torch.nn.modules.batchnorm._BatchNorm):
                m.eval()
    trained = [p for p in model.parameters() if p.requires_grad] if anchor is not None else []
    g = torch.Generator().manual_seed(seed * 7919 + state.epoch * 31 + d.rank)
    net = getattr(model, "module", model)  # the GraspNet inside DistributedDataParallel
    by_stream = by_stream and augment is not None and streams_supported(
        augment, net.config.resize_first, net.config.patch)
    total, steps, seen, stopped = 0.0, 0, 0, False
    for i, idx in enumerate(epoch_order(len(scenes), state.epoch, seed, d, batch_size)):
        replay = i < state.epoch_step  # resumed mid-epoch: trained on before the interruption
        if replay and augment is None:
            continue
        b = scenes.batch(idx)
        views, mask, streams = b.views, b.mask, None
        if by_stream:  # the same augmentation, on what the streams read (a tenth of the pixels)
            streams, mask = augment_streams(views, mask, augment, g, net)
            views = None
        elif augment is not None:
            views, mask = augment_batch(views, mask, augment, g)
        if replay:  # its augmentation was drawn again only to bring ``g`` to where it was
            continue
        if streams is not None:
            streams = tuple(t.to(d.device) for t in streams)
        step_lr = lr_at(state.progress, lr, floor=lr_floor, schedule=schedule)
        for group in optimizer.param_groups:
            group["lr"] = step_lr
        inputs = (None if views is None else views.to(d.device), mask.to(d.device),
                  b.targets.to(d.device))
        with autocast(d.device, precision):
            logits, loss = model(*inputs, streams=streams)
            if teacher is not None and distill > 0:
                loss = loss + distill * distill_loss(teacher, inputs, streams, logits,
                                                     idx >= distill_from)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), clip)
        optimizer.step()
        if pull > 0 and trained:
            with torch.no_grad():
                for p, p0 in zip(trained, anchor):
                    p.add_(p0 - p, alpha=min(1.0, step_lr * pull))
        state.step += 1
        state.epoch_step += 1
        if average_every and state.step % average_every == 0:
            average_across_ranks(net, d)
        state.scenes_seen += len(idx) * d.world
        value = float(loss.detach())
        total, steps, seen = total + value, steps + 1, seen + len(idx)
        if on_step is not None and on_step(state, value):
            stopped = True
            break
    return {"loss": total / max(1, steps), "steps": steps, "scenes": seen, "stopped": stopped}


def fit_markov(scenes: SceneSet, order: int = 3, alpha: float = 0.1) -> MarkovModel:
    """The image-blind baseline fitted on the same targets as the LSTM."""
    return MarkovModel(order, alpha, scenes.vocab).fit(scenes.all_targets())


# --------------------------------------------------------------------------- the loop


def distill_loss(teacher: torch.nn.Module, inputs: tuple, streams, logits: torch.Tensor,
                 scenes: torch.Tensor) -> torch.Tensor:
    """KL(teacher || model) of the next-token distributions, summed over the real tokens of the
    rows whose scene is marked in ``scenes`` (B,), divided by B as the loss is."""
    _, mask, targets = inputs
    rows = scenes.to(logits.device)
    if targets.scene_index is not None:
        rows = rows[targets.scene_index]
    if not bool(rows.any()):
        return logits.new_zeros(())
    with torch.no_grad():
        t_logits, _ = teacher(*inputs, streams=streams)
    real = (targets.tokens[:, 1:] != PAD_ID) & rows[:, None]  # (R, T-1)
    t_logp = torch.log_softmax(t_logits.float(), -1)
    ruled_out = torch.isinf(t_logp)  # tokens the grammar forbids (-inf logits) add nothing
    s_logp = torch.log_softmax(logits.float(), -1).masked_fill(ruled_out, 0.0)
    kl = (t_logp.exp() * (t_logp.masked_fill(ruled_out, 0.0) - s_logp)).sum(-1)
    return (kl * real).sum() / mask.shape[0]


@dataclass
class FitOptions:
    """How ``fit`` trains; the CLI fills it from its flags, ``fine_tune`` from its arguments."""

    epochs: int = 30
    batch_size: int = 32
    lr: float = 2e-3
    weight_decay: float = 1e-4
    lr_schedule: str = "cosine"    # decay after the warm-up: "cosine" or "linear"
    lr_floor: float = LR_FLOOR     # the learning rate at the end, as a share of ``lr``
    seed: int = 0
    eval_every: int = 300          # steps between validations (and at each epoch's end)
    patience: int = 8              # validations without improvement before stopping
    keep: str = "best"             # weights the fit ends with: "best" validated, or "last"
    steps: int | None = None       # optimizer steps in all: the schedule's length (None: epochs)
    budget_s: float | None = None  # wall-clock budget of the loop
    augment: AugmentConfig | None = field(default_factory=AugmentConfig)
    precision: str = "fp32"        # "bf16": forward under bf16 autocast (see ``autocast``)
    ema: float = 0.0               # decay of an exponential moving average of the weights (0: off)
    log_raw: bool = False          # with ema, also validate the raw weights (logged as "raw")
    progress_bar: bool = True
    callback: Callable[[dict], None] | None = None  # gets {"step", "total", "loss", ...}
    local_sgd: int = 0             # under torchrun: steps between parameter averages (0: DDP)
    freeze_bn: bool = False        # BatchNorm running statistics stay those the fit started with
    pull: float = 0.0              # decoupled L2-SP towards the starting weights, per unit of lr
    distill: float = 0.0           # weight of the KL to the starting model's answers (0: off)
    distill_from: int = 0          # ... on the training scenes from this index on


def make_ema(net: torch.nn.Module, decay: float) -> torch.optim.swa_utils.AveragedModel:
    """An exponential moving average of ``net``'s weights and BatchNorm statistics.

    The decay ramps up as min(decay, (1 + n) / (10 + n)) over the first updates n, so the average
    does not drag the random initialisation along (as in TensorFlow's ExponentialMovingAverage).
    """
    from torch.optim.swa_utils import AveragedModel

    def avg(averaged: torch.Tensor, current: torch.Tensor, n: torch.Tensor | int) -> torch.Tensor:
        k = min(decay, (1.0 + float(n)) / (10.0 + float(n)))
        return averaged + (current - averaged) * (1.0 - k) if averaged.is_floating_point() \
            else current

    ema = AveragedModel(net, avg_fn=avg, use_buffers=True)
    ema.module.requires_grad_(False)
    return ema


def _better(a: dict, b: dict | None) -> bool:
    """Validation order: valid rate, then canonical rate, then lower NLL."""
    if b is None:
        return True
    key = lambda m: (m["valid_rate"], m["canonical_rate"], -m["nll"])  # noqa: E731
    return key(a) > key(b)


def average_across_ranks(net: torch.nn.Module, d: Dist) -> None:
    """Replace ``net``'s parameters and float buffers by their mean over the ranks, in place.

    One all-reduce of them flattened (as ``torch.distributed.algorithms.model_averaging`` does);
    written back with ``copy_`` so that channels-last weights keep their layout (that library
    rebinds ``p.data`` to contiguous views of its buffer).
    """
    if d.world == 1:
        return
    ts = [t.detach() for t in (*net.parameters(), *net.buffers()) if t.is_floating_point()]
    flat = torch.cat([t.reshape(-1) for t in ts])
    dist.all_reduce(flat)
    flat /= d.world
    offset = 0
    for t in ts:
        t.copy_(flat[offset:offset + t.numel()].view(t.shape))
        offset += t.numel()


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
        self.ema = make_ema(net, opts.ema) if opts.ema > 0 else None
        self.best: dict | None = None
        self.best_state = copy.deepcopy(self.scored.state_dict())
        self.bad, self.history, self.last_loss = 0, [], float("nan")
        self.postfix: dict[str, str] = {}
        self.save_resume = save_resume
        self.bar = tqdm(total=total_steps, disable=not (d.main and opts.progress_bar),
                        desc="train", unit="step", dynamic_ncols=True)

    @property
    def scored(self) -> torch.nn.Module:
        """What is validated and kept: the weight average when there is one, else the weights."""
        return self.ema.module if self.ema is not None else self.net

    def _evaluate(self, model: torch.nn.Module) -> dict:
        """The validation metrics (greedy decoding); under torchrun each rank decodes its share
        of the scenes."""
        return evaluate(model, self.val, beam=1, device=self.d.device,
                        rank=self.d.rank, world=self.d.world)

    def validate(self, state: TrainState) -> bool:
        """Score the model; returns True when early stopping says stop."""
        if self.opts.local_sgd and self.d.world > 1:  # the ranks' models agree from here on
            average_across_ranks(self.net, self.d)
            if self.ema is not None:  # the mean of the averages is the average of the means
                average_across_ranks(self.ema.module, self.d)
        _sync_buffers(self.scored, self.d)
        m = self._evaluate(self.scored)
        if self.ema is not None and self.opts.log_raw:  # the raw weights too, for comparison
            _sync_buffers(self.net, self.d)
            raw = self._evaluate(self.net)
            m["raw"] = {k: raw[k] for k in ("valid_rate", "canonical_rate", "nll")}
        m.update(step=state.step, epoch=state.epoch, elapsed_s=round(state.elapsed, 1),
                 train_loss=self.last_loss)
        self.history.append(m)
        if _better(m, self.best):
            self.best, self.bad = m, 0
            self.best_state = copy.deepcopy(self.scored.state_dict())
        else:
            self.bad += 1
        self.postfix = {"val": f"{m['valid_rate']:.3f}", "canon": f"{m['canonical_rate']:.3f}",
                        "nll": f"{m['nll']:.3f}"}
        self.bar.set_postfix(loss=f"{self.last_loss:.3f}", **self.postfix)
        if self.d.main:
            self.save_resume()
        return self.d.any(self.bad >= self.opts.patience)

    def on_step(self, state: TrainState, loss: float) -> bool:
        if self.ema is not None:
            self.ema.update_parameters(self.net)
        self.last_loss = loss if math.isnan(self.last_loss) else 0.9 * self.last_loss + 0.1 * loss
        self.bar.update(1)
        if state.step % 10 == 0:
            self.bar.set_postfix(loss=f"{self.last_loss:.3f}", **self.postfix, refresh=False)
        if self.opts.callback is not None and self.d.main:
            self.opts.callback({"step": state.step, "total": state.total_steps,
                                "progress": state.progress, "loss": self.last_loss,
                                "val": self.best})
        # ``steps`` ends the schedule where it falls, mid-epoch too (every rank counts alike)
        over = self.opts.steps is not None and state.step >= self.opts.steps
        if not over and (not self.opts.local_sgd or state.step % self.opts.local_sgd == 0):
            # under local SGD the ranks meet only at the averaging steps
            over = self.d.any(state.budget_s is not None and state.elapsed >= state.budget_s)
        if over or (self.opts.eval_every and state.step % self.opts.eval_every == 0):
            return self.validate(state) or over
        return False


def fit(net: GraspNet, train: SceneSet, val: SceneSet, opts: FitOptions, *, d: Dist = Dist(),
        resume_path: str | os.PathLike | None = None) -> dict:
    """Train ``net`` in place and end with the best validated weights (``opts.keep="best"``) or
    the last ones; returns the history, the best validation and the kept weights' ("kept").

    ``resume_path`` (a resume file written by an earlier fit, ``last.pt``) is read when it exists
    and rewritten after every validation.
    """
    from torch.nn.parallel import DistributedDataParallel as DDP

    if opts.keep not in KEEPS:
        raise TrainError(f"keep must be one of {', '.join(KEEPS)}, not {opts.keep!r}")
    net.to(d.device, memory_format=torch.channels_last)  # NHWC convs: faster on CPU and GPU
    local = opts.local_sgd if d.world > 1 else 0
    model = DDP(net) if d.world > 1 and not local else net
    params = [p for p in net.parameters() if p.requires_grad]
    optimizer = torch.optim.AdamW(params, lr=opts.lr, weight_decay=opts.weight_decay)
    steps_per_epoch = len(epoch_order(len(train), 0, opts.seed, d, opts.batch_size))
    if opts.steps is not None and opts.steps < 1:
        raise TrainError(f"steps must be at least 1, got {opts.steps}")
    epochs = opts.epochs if opts.steps is None else -(-opts.steps // steps_per_epoch)
    state = TrainState(total_steps=opts.steps or epochs * steps_per_epoch,
                       budget_s=opts.budget_s)
    resume_path = Path(resume_path) if resume_path else None
    anchor = [p.detach().clone() for p in params] if opts.pull > 0 else None
    teacher = copy.deepcopy(net).eval().requires_grad_(False) if opts.distill > 0 else None

    def save_resume() -> None:
        if resume_path is None:
            return
        from ..checkpoint import save_checkpoint
        save_checkpoint(resume_path, net, extra={
            "optimizer": optimizer.state_dict(), "best_model": loop.best_state,
            "ema": loop.ema.state_dict() if loop.ema is not None else None,
            "rng": _rng_state(d),
            "resume": {"epoch": state.epoch, "step": state.step, "epoch_step": state.epoch_step,
                       "elapsed": state.elapsed,
                       "scenes_seen": state.scenes_seen, "bad": loop.bad,
                       "last_loss": loop.last_loss,
                       "best": loop.best, "history": loop.history}})

    loop = _Loop(net, val, opts, d, resume_path, state.total_steps, save_resume)
    if resume_path is not None and resume_path.is_file():
        _restore(resume_path, net, optimizer, state, loop, d, steps_per_epoch)
    stopped = False
    while state.epoch < epochs and not stopped:
        r = train_one_epoch(model, optimizer, train, state, batch_size=opts.batch_size,
                            lr=opts.lr, seed=opts.seed, augment=opts.augment, d=d,
                            on_step=loop.on_step, precision=opts.precision,
                            average_every=local, schedule=opts.lr_schedule,
                            lr_floor=opts.lr_floor, freeze_bn=opts.freeze_bn, anchor=anchor,
                            pull=opts.pull, teacher=teacher, distill=opts.distill,
                            distill_from=opts.distill_from)
        stopped = r["stopped"]
        if not stopped:
            state.epoch, state.epoch_step = state.epoch + 1, 0
            if not loop.history or loop.history[-1]["step"] != state.step:
                stopped = loop.validate(state)
    loop.bar.close()  # every way out of the loop above has just validated the last step
    if opts.keep == "best":
        net.load_state_dict(loop.best_state)
        kept = loop.best
    else:  # the weights (or their average) at the end of the schedule
        net.load_state_dict(loop.scored.state_dict())
        kept = loop.history[-1] if loop.history else None
    return {"best": loop.best, "kept": kept, "history": loop.history, "steps": state.step,
            "epochs": state.epoch, "elapsed_s": round(state.elapsed, 1),
            "scenes_seen": state.scenes_seen,
            "scenes_per_s": round(state.scenes_seen / max(1e-9, state.elapsed), 2)}


def _rng_state(d: Dist) -> dict:
    """The global random streams (dropout draws from them) of this process, for a resume file."""
    rng = {"cpu": torch.get_rng_state()}
    if d.device.type == "cuda":
        rng["cuda"] = torch.cuda.get_rng_state(d.device)
    return rng


def _restore(path: Path, net: GraspNet, optimizer: torch.optim.Optimizer, state: TrainState,
             loop: _Loop, d: Dist, steps_per_epoch: int) -> None:
    """Continue where a resume file left off (weights, optimizer, counters, best so far).

    The run goes on exactly as if it had not been interrupted: the interrupted epoch's batches
    already trained on are skipped (``train_one_epoch`` draws their augmentation again, which
    brings its generator to where it was), and the global random streams are restored (on one
    process; under torchrun rank 0's file holds rank 0's, so the other ranks' dropout draws
    differ from an uninterrupted run's). Files written before ``epoch_step`` was kept are read as
    having trained every epoch whole before ``epoch``.
    """
    from ..checkpoint import read_checkpoint
    ckpt = read_checkpoint(path)
    if ckpt["config"] != net.config.to_dict():
        raise TrainError(f"{path}: was trained with another model config; use a new --run-dir")
    net.load_state_dict(ckpt["model"])
    optimizer.load_state_dict(ckpt["optimizer"])
    r = ckpt["resume"]
    state.epoch, state.step, state.scenes_seen = r["epoch"], r["step"], r["scenes_seen"]
    state.epoch_step = r.get("epoch_step", state.step - state.epoch * steps_per_epoch)
    if state.epoch_step == steps_per_epoch:  # saved at the epoch's last step
        state.epoch, state.epoch_step = state.epoch + 1, 0
    elif not 0 <= state.epoch_step < steps_per_epoch:
        state.epoch_step = 0
    if d.world == 1 and ckpt.get("rng"):
        torch.set_rng_state(ckpt["rng"]["cpu"])
        if d.device.type == "cuda" and "cuda" in ckpt["rng"]:
            torch.cuda.set_rng_state(ckpt["rng"]["cuda"], d.device)
    state.elapsed_before = r["elapsed"]
    loop.best, loop.bad, loop.history = r["best"], r["bad"], r["history"]
    loop.last_loss = r.get("last_loss", float("nan"))  # the logged running mean of the loss
    loop.best_state = ckpt["best_model"]
    if loop.ema is not None:
        if not ckpt.get("ema"):
            raise TrainError(f"{path}: was trained without --ema; use a new --run-dir")
        loop.ema.load_state_dict(ckpt["ema"])
    loop.bar.update(state.step)
