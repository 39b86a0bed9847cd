"""``python -m grasp_demo calibrate-ood``: store the out-of-distribution statistics in a checkpoint.

Fits the per-view Mahalanobis statistics of the backbone's intermediate maps (``grasp_demo.ood``:
a layout and a cross-view consistency part) on scenes drawn like the checkpoint's training
recipe and reads the threshold off held-out scenes of the same world; a model trained on a
dataset folder takes ``--data`` and ``--calib-data`` instead. Only the "ood"
entry of the checkpoint changes (atomically); the same arguments give the same statistics.
"""

from __future__ import annotations

import argparse
import sys
import time

import torch

from ..ood import DEFAULT_N_CALIB, DEFAULT_N_FIT, DEFAULT_QUANTILE

PROG = "python -m grasp_demo calibrate-ood"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    a = parser.add_argument
    a("--weights", metavar="PATH", default=None,
      help="checkpoint to calibrate, rewritten in place (default: weights/grasp_net.pt)")
    a("--out", metavar="PATH", default=None,
      help="write the calibrated checkpoint here instead of over --weights")
    a("--n-fit", type=int, default=DEFAULT_N_FIT, metavar="N",
      help=f"scenes the means and covariances are fitted on (default {DEFAULT_N_FIT})")
    a("--n-calib", type=int, default=DEFAULT_N_CALIB, metavar="N",
      help=f"held-out scenes the threshold is read from (default {DEFAULT_N_CALIB})")
    a("--quantile", type=float, default=DEFAULT_QUANTILE, metavar="Q",
      help="share of held-out in-distribution scenes below the threshold, in (0, 1) "
           f"(default {DEFAULT_QUANTILE})")
    a("--data", metavar="DIR", help="fit on this dataset folder (models trained on a folder)")
    a("--calib-data", metavar="DIR", help="with --data: the held-out dataset to calibrate on")
    a("--workers", type=int, default=2, help="generator worker processes (default 2)")
    a("--threads", type=int, default=2, help="CPU threads (default 2)")
    a("--quiet", action="store_true", help="no progress bars")


def _stats(args: argparse.Namespace, ckpt):
    """The statistics for the arguments (OODError/DatasetError on bad ones)."""
    from ..data.scenes import load_scene_set
    from ..ood import OODError, fit_from_recipe, fit_ood

    if (args.data is None) != (args.calib_data is None):
        raise OODError("give --data and --calib-data together (or neither, to draw scenes "
                       "like the training recipe)")
    if args.data is not None:
        size = ckpt.config.image_size
        fit, calib = load_scene_set(args.data, size), load_scene_set(args.calib_data, size)
        fit, calib = fit.subset(range(min(len(fit), args.n_fit))), calib.subset(
            range(min(len(calib), args.n_calib)))
        return fit_ood(ckpt.model, fit, calib, args.quantile,
                       {"fit_data": str(args.data), "calib_data": str(args.calib_data)})
    recipe = ckpt.data_recipe
    if recipe.get("source", "generate") != "generate":
        raise OODError(f"this model was trained on a dataset folder ({recipe.get('path')}), not "
                       "on generated scenes: pass --data (training-like scenes) and "
                       "--calib-data (held-out ones)")
    return fit_from_recipe(ckpt.model, recipe, n_fit=args.n_fit, n_calib=args.n_calib,
                           quantile=args.quantile, workers=args.workers,
                           progress=not args.quiet)


def main(args: argparse.Namespace) -> int:
    from ..checkpoint import DEFAULT_WEIGHTS, CheckpointError, load_checkpoint, save_ood
    from ..data.dataset_io import DatasetError
    from ..ood import OODError

    torch.set_num_threads(max(1, args.threads))
    if args.workers < 1:
        print(f"{PROG}: error: --workers must be at least 1, got {args.workers}", file=sys.stderr)
        return 2
    weights = args.weights or str(DEFAULT_WEIGHTS)
    t0 = time.time()
    try:
        ckpt = load_checkpoint(weights)
        stats = _stats(args, ckpt)
        out = save_ood(weights, stats, args.out)
    except (CheckpointError, OODError, DatasetError, OSError) as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return 2
    print(f"wrote OOD statistics to {out}: threshold {stats.threshold:.3f} (the "
          f"{100 * stats.quantile:g} % quantile of {len(stats.calib)} held-out scenes), "
          f"fitted on {stats.info['n_fit']} scenes, shrinkage " + ", ".join(
              f"{k} {v:.3f}" for k, v in stats.shrinkage.items()) + " "
          f"({time.time() - t0:.0f} s)", file=sys.stderr)
    return 0
