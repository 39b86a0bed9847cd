"""``python -m grasp_demo train``: train GraspNet (and fit the Markov baseline) on CPU or GPU.

One function per phase, as in torchvision's reference scripts: ``train_one_epoch``, ``evaluate``
(in ``grasp_demo.training.evaluate``), ``main`` and ``get_args_parser``; the loop itself is in
``grasp_demo.training.loop``. Runs unchanged under ``torchrun --nproc_per_node=N``
(DistributedDataParallel; gloo on CPU, NCCL on GPU).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import torch
import torch.distributed as dist

from ..data.scenes import generated_scene_set, load_scene_set  # noqa: F401
from ..model import AugmentConfig, GraspNet, GraspNetConfig
from ..model.batch import SceneSet
from ..model.config import BACKBONES, CONTEXT_STEMS
from ..spec import MAX_VIEWS, MIN_VIEWS, STRATEGY_ORDER
from ..training.loop import (  # noqa: F401
    KEEPS,
    LR_FLOOR,
    LR_SCHEDULES,
    PRECISIONS,
    Dist,
    FitOptions,
    TrainError,
    TrainState,
    fit,
    fit_markov,
    init_distributed,
    train_one_epoch,
)
from ..world.sampler import parse_strategies

# --------------------------------------------------------------------------- data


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
        train = generated_scene_set(args.generate, args.seed, balanced=args.balanced,
                                    margins=args.margins, near=args.near,
                                    near_band=args.near_band,
                                    near_strategies=args.near_strategies,
                                    hard_share=args.hard_appearance_share, **gen)
        recipe = {"source": "generate", "n": args.generate, "seed": args.seed,
                  "n_views": args.n_views, "size": size, "families": fam, "jitter": args.jitter,
                  "balanced": args.balanced, "margins": args.margins, "near": args.near,
                  "near_band": args.near_band,
                  "near_strategies": args.near_strategies,
                  "hard_appearance_share": args.hard_appearance_share}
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
    recipe["n_train"] = len(train)
    if not train.labelled or not val.labelled:
        raise TrainError("every training and validation scene needs a label or a valid set")
    return train, val, recipe


# --------------------------------------------------------------------------- the command


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The train command's flags (kebab-case, with defaults)."""
    a = parser.add_argument
    src = parser.add_mutually_exclusive_group(required=True)
    src.add_argument("--data", metavar="DIR", help="train on this spec-format dataset folder")
    src.add_argument("--generate", type=int, metavar="N",
                     help="train on N freshly generated scenes")
    a("--val-data", metavar="DIR", help="validation dataset (default: generated, or a split)")
    a("--val-fraction", type=float, default=0.05, help="held-out share of --data (default 0.05)")
    a("--val-n", type=int, default=600, help="generated validation scenes (default 600)")
    a("--val-seed", type=int, default=None, help="seed of generated validation (default seed+1)")
    a("--seed", type=int, default=0, help="seed of data generation, init and order (default 0)")
    a("--families", metavar="a,b,...",
      help="shape families to generate (default: the default families, which leave out the "
           "opt-in ones)")
    a("--jitter", action="store_true", help="jitter the cameras of generated scenes (§3)")
    a("--balanced", action="store_true", help="balance the canonical strategies when generating")
    a("--margins", action="store_true",
      help="leave scenes within the spec's margins (§4) out of the generated training data")
    a("--near", type=float, default=0.0, metavar="P",
      help="draw this share (0..1) of the generated training scenes again until they lie within "
           "--near-band of a threshold that decides their label; validation stays as drawn "
           "(default 0)")
    a("--near-band", type=float, default=0.3, metavar="B",
      help="relative distance to a threshold counted as near (default 0.3)")
    a("--near-strategies", type=parse_strategies, metavar="A,B,...",
      help="apply --near only to scenes of these canonical strategies, comma-separated "
           "(default all): " + ", ".join(STRATEGY_ORDER))
    a("--hard-appearance-share", type=float, default=0.0, metavar="P",
      help="draw the noise, blur, ambient light and object contrast of this share of the "
           "generated training scenes from the hard quarter of their ranges (default 0; "
           "validation is drawn as always)")
    a("--n-views", type=int, default=6, help="views per generated scene (default 6)")
    a("--workers", type=int, default=2, help="generator worker processes (default 2)")
    a("--backbone", default="compact", help=" | ".join(BACKBONES) + " (default compact)")
    a("--backbone-weights", metavar="PATH", help="local torchvision VGG state dict (no downloads)")
    a("--freeze-backbone", action="store_true", help="train everything but the backbone")
    a("--color", default="learned", help="learned | replicate | gray1 (default learned)")
    a("--pool", default="max", help="view pooling: max | mean (default max)")
    a("--seed-mode", default="input", help="LSTM seeding: input | state (default input)")
    a("--no-merge", action="store_true",
      help="seed the LSTM only (pure Show and Tell): no image term at its outputs")
    a("--image-size", type=int, default=128, help="model input size in pixels (default 128)")
    a("--embed-dim", type=int, default=128, help="image feature / token embedding size")
    a("--hidden-dim", type=int, default=256, help="LSTM hidden size (default 256)")
    a("--head-grid", type=int, default=2, help="pooled map is averaged to GxG (default 2)")
    a("--coords", action="store_true",
      help="append x, y coordinate planes to the backbone's input (CoordConv; default off)")
    a("--fovea", type=int, default=0, metavar="PX",
      help="also read the centred PX x PX crop of each view at full resolution with a second "
           "backbone (a compact cfg without its stem's stride; default 0: off)")
    a("--context-size", type=int, default=0, metavar="PX",
      help="resize the whole view to PX for the main backbone (default 0: --image-size)")
    a("--middle", type=int, default=0, metavar="PX",
      help="also read the centred PX x PX crop of each view, resized to --context-size, with a "
           "third backbone (the whole view's cfg; default 0: off)")
    a("--context-stem", default="resize", choices=CONTEXT_STEMS,
      help="with --context-size: how the whole view gets there: 'resize' it (bilinear, "
           "antialiased), or 'patch': a patchify stem (a stride-P conv, P = 2 x image size / "
           "context size) reads it at full resolution, to the same map size (default resize)")
    a("--resize-first", action="store_true",
      help="with --context-size: resize the gray view, then pseudo-colour it (cheaper: the "
           "full-resolution view is never coloured; default off: colour, then resize)")
    a("--head-max", action="store_true",
      help="also feed the spatial max of each pooled channel to the head (default off)")
    a("--aux-weight", type=float, default=0.5,
      help="weight of the auxiliary w/l/h/e/g regression loss; 0 switches it off (default 0.5)")
    a("--predicate-weight", type=float, default=0.0,
      help="weight of the auxiliary loss on the comparisons of the spec's rules (h >= H, "
           "w > A, ...) on every scene; 0 switches it off (default 0)")
    a("--view-aux-weight", type=float, default=0.0,
      help="also train the auxiliary heads on every view read alone, as a 1-view scene, with "
           "this weight (a dense signal to every view's features, not only to the views that "
           "win the view pool's max; default 0: off)")
    a("--epochs", type=int, default=30, help="passes over the training set (default 30)")
    a("--steps", type=int, default=None, metavar="N",
      help="train for N optimizer steps instead of --epochs (the schedule spans them; it may "
           "end mid-epoch): a run bounded by steps, not minutes, makes the same weights on any "
           "machine of the same kind")
    a("--batch-size", type=int, default=32, help="scenes per step and process (default 32)")
    a("--lr", type=float, default=2e-3, help="peak learning rate, AdamW (default 2e-3)")
    a("--weight-decay", type=float, default=1e-4, help="AdamW weight decay (default 1e-4)")
    a("--lr-schedule", default="cosine", choices=LR_SCHEDULES,
      help="decay of the learning rate after its warm-up over 3 %% of training (default cosine)")
    a("--lr-floor", type=float, default=LR_FLOOR, metavar="F",
      help=f"the learning rate at the end of training, as a share of --lr (default {LR_FLOOR})")
    a("--dropout", type=float, default=0.1, metavar="P",
      help="dropout after the image head's projection and before the decoder's output layer "
           "(default 0.1)")
    a("--eval-every", type=int, default=300, help="steps between validations (default 300)")
    a("--patience", type=int, default=8, help="validations without gain before stopping")
    a("--keep", default="best", choices=KEEPS,
      help="the weights written: the best validated (default) or the last, at the end of the "
           "schedule (the weight average's with --ema)")
    a("--no-augment", action="store_true", help="switch the data augmentation off")
    a("--aug-scale", type=float, default=AugmentConfig.scale,
      help=f"zoom augmentation, U(1-s, 1+s) (default {AugmentConfig.scale})")
    a("--aug", action="append", default=[], metavar="KEY=VALUE",
      help="set one augmentation range, e.g. --aug blur=0 --aug noise=0.01; keys: "
           + ", ".join(f"{k} ({v})" for k, v in AugmentConfig().to_dict().items()))
    a("--precision", default="fp32", choices=PRECISIONS,
      help="bf16: forward pass under bf16 autocast, about 2x faster on CPUs with AMX "
           "(default fp32)")
    a("--ema", type=float, default=0.0, metavar="DECAY",
      help="validate and keep an exponential moving average of the weights, e.g. 0.998 "
           "(default off)")
    a("--ema-log-raw", action="store_true", help="with --ema, also validate the raw weights")
    a("--local-sgd", type=int, default=0, metavar="K",
      help="under torchrun: each process takes K optimizer steps on its own gradients between "
           "averages of the parameters (local SGD; default 0: DistributedDataParallel's gradient "
           "all-reduce at every step)")
    a("--time-budget-min", type=float, default=None, help="stop after this many minutes in all")
    a("--out", default="weights/grasp_net.pt",
      help="final checkpoint (default weights/grasp_net.pt)")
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
    from ..model.config import ConfigError
    try:
        return GraspNetConfig(backbone=args.backbone, color=args.color, pool=args.pool,
                              seed_mode=args.seed_mode, image_size=args.image_size,
                              embed_dim=args.embed_dim, hidden_dim=args.hidden_dim,
                              head_grid=args.head_grid, head_max=args.head_max,
                              coords=args.coords, fovea=args.fovea,
                              context_size=args.context_size, resize_first=args.resize_first,
                              middle=args.middle, context_stem=args.context_stem,
                              freeze_backbone=args.freeze_backbone,
                              aux_weight=args.aux_weight, predicate_weight=args.predicate_weight,
                              view_aux_weight=args.view_aux_weight,
                              merge=not args.no_merge, dropout=args.dropout)
    except ConfigError as exc:
        raise TrainError(str(exc)) from None


# Bounds of the --aug values that are not ranges in [0, 10]: a probability, and a view count.
AUG_BOUNDS = {"p_all_views": (0, 1), "max_views": (MIN_VIEWS, MAX_VIEWS)}


def augment_config(args: argparse.Namespace) -> AugmentConfig:
    """``--aug-scale`` and every ``--aug KEY=VALUE`` applied to the default ranges."""
    cfg = AugmentConfig(scale=args.aug_scale).to_dict()
    for item in args.aug:
        key, sep, value = item.partition("=")
        if not sep or key not in cfg:
            raise TrainError(f"--aug {item!r}: write KEY=VALUE with KEY one of {sorted(cfg)}")
        kind = type(cfg[key])
        try:
            if kind is bool:
                if value.lower() not in ("true", "false", "1", "0"):
                    raise ValueError(value)
                cfg[key] = value.lower() in ("true", "1")
            else:
                cfg[key] = kind(value)
        except ValueError:
            raise TrainError(f"--aug {item!r}: {key} takes a {kind.__name__}") from None
        lo, hi = AUG_BOUNDS.get(key, (0, 10))
        if kind in (int, float) and not lo <= cfg[key] <= hi:
            raise TrainError(f"--aug {item!r}: {key} must be between {lo} and {hi}")
    return AugmentConfig(**cfg)


def _check(args: argparse.Namespace) -> None:
    bad = [(f, v) for f, v in (("--epochs", args.epochs), ("--steps", args.steps),
                                ("--batch-size", args.batch_size),
                                ("--val-n", args.val_n), ("--n-views", args.n_views),
                                ("--image-size", args.image_size), ("--workers", args.workers),
                                ("--embed-dim", args.embed_dim), ("--hidden-dim", args.hidden_dim),
                                ("--head-grid", args.head_grid))
           if v is not None and v < 1]
    if args.generate is not None and args.generate < 2:
        bad.append(("--generate", args.generate))
    if bad:
        raise TrainError(", ".join(f"{f} must be at least 1 (2 for --generate), got {v}"
                                   for f, v in bad))
    if args.local_sgd < 0:
        raise TrainError(f"--local-sgd must be 0 (off) or a number of steps, got {args.local_sgd}")
    if not 0 <= args.lr_floor <= 1:
        raise TrainError(f"--lr-floor is a share of --lr, from 0 to 1; got {args.lr_floor}")
    if not 0 < args.val_fraction < 1:
        raise TrainError(f"--val-fraction must be in (0, 1), got {args.val_fraction}")
    from ..world.sampler import SamplerOptions
    try:
        SamplerOptions(near=args.near, near_band=args.near_band,
                       near_strategies=args.near_strategies).check()
    except ValueError as exc:
        given = (f" --near-strategies {','.join(args.near_strategies)}"
                 if args.near_strategies is not None else "")
        raise TrainError(f"--near {args.near} --near-band {args.near_band}{given}: {exc}"
                         ) from None
    try:  # the sampler's own bound, so generate and train check the same
        SamplerOptions(hard_share=args.hard_appearance_share).check()
    except ValueError as exc:
        raise TrainError(f"--hard-appearance-share {args.hard_appearance_share}: {exc}") from None
    augment_config(args)  # a bad --aug fails before the data is made
    if args.backbone_weights and not Path(args.backbone_weights).is_file():
        raise TrainError(f"--backbone-weights {args.backbone_weights}: no such file")


def build_model(args: argparse.Namespace) -> GraspNet:
    """A fresh GraspNet for the flags; ``--backbone-weights`` loads a local VGG state dict."""
    from ..model.backbone import load_backbone_weights
    torch.manual_seed(args.seed)
    net = GraspNet(model_config(args))
    if args.backbone_weights:
        state = torch.load(args.backbone_weights, map_location="cpu", weights_only=True)
        try:
            load_backbone_weights(net.backbone, state, 2 if net.config.coords else 0)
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
    from ..checkpoint import save_checkpoint
    from ..ood import DEFAULT_N_FIT, fit_ood
    from ..training.evaluate import evaluate_markov

    t0 = time.time()
    _check(args)
    run_dir = _prepare_run(args, d)
    net = build_model(args)
    train, val, recipe = load_data(args, net.config.image_size, d.main and not args.quiet)
    budget = None
    if args.time_budget_min is not None:  # the budget covers data preparation and the final save
        budget = max(1.0, args.time_budget_min * 60 - (time.time() - t0) - 15)
    opts = FitOptions(epochs=args.epochs, steps=args.steps, batch_size=args.batch_size, lr=args.lr,
                      weight_decay=args.weight_decay, lr_schedule=args.lr_schedule,
                      lr_floor=args.lr_floor, seed=args.seed, eval_every=args.eval_every,
                      patience=args.patience, keep=args.keep, budget_s=budget,
                      progress_bar=not args.quiet,
                      augment=None if args.no_augment else augment_config(args),
                      precision=args.precision, ema=args.ema, log_raw=args.ema_log_raw,
                      local_sgd=args.local_sgd)
    train_args = {k: v for k, v in vars(args).items() if k not in ("func", "parser")}
    if d.main:
        _write_json(run_dir / "config.json", {
            "model": net.config.to_dict(), "augment": opts.augment and opts.augment.to_dict(),
            "train": train_args, "world_size": d.world, "data_recipe": recipe})
    result = fit(net, train, val, opts, d=d, resume_path=run_dir / "last.pt")
    if not d.main:
        return result
    markov = fit_markov(train)
    metrics = {"val": result["kept"], "val_best": result["best"],
               "val_markov": evaluate_markov(markov, val.labels, val.valids),
               **{k: result[k] for k in ("steps", "epochs", "elapsed_s", "scenes_seen",
                                         "scenes_per_s")}, "world_size": d.world}
    # OOD statistics: fitted on training scenes, thresholded on the held-out validation set
    ood = fit_ood(net, train.subset(range(min(len(train), DEFAULT_N_FIT))), val,
                  info={"fit": "training set", "calib": "validation set"})
    out = save_checkpoint(args.out, net, metrics=metrics, data_recipe=recipe,
                          extra={"markov": markov.to_dict(), "train_args": train_args,
                                 "augment": opts.augment and opts.augment.to_dict(),
                                 "ood": ood.to_dict()})
    markov_out = Path(args.markov_out) if args.markov_out else out.with_name("markov.json")
    _write_json(markov_out, markov.to_dict())
    with open(run_dir / "log.jsonl", "w") as f:
        f.writelines(json.dumps(h, default=str) + "\n" for h in result["history"])
    return metrics


def main(args: argparse.Namespace) -> int:
    from ..checkpoint import CheckpointError
    from ..data.dataset_io import DatasetError

    d = init_distributed(args.device)
    local = int(os.environ.get("LOCAL_WORLD_SIZE", str(d.world)))
    torch.set_num_threads(args.threads or max(1, (os.cpu_count() or 1) // local))
    try:
        metrics = run(args, d)
        if d.world > 1:  # leave together: rank 0 still saves while the others are done, and a
            dist.barrier()  # gloo rank tearing down early can abort its peer (SIGABRT at exit)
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
