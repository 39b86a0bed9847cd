"""``python -m grasp_demo evaluate``: the spec's §5 metrics of a model (or the Markov baseline)."""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import torch

from ..metrics import calibration, fill_breakdown, strategy_breakdown
from ..training.evaluate import (  # noqa: F401
    JSON_KEYS,
    EvaluationError,
    _metrics,
    evaluate_markov,
    load_markov,
    predict_scenes,
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--data", required=True, metavar="DIR", help="labelled dataset folder (§6)")
    parser.add_argument("--weights", metavar="PATH", default=None,
                        help="checkpoint (.pt), or for --model markov its .json "
                             "(default: the shipped weights/grasp_net.pt or weights/markov.json)")
    parser.add_argument("--model", choices=("lstm", "markov"), default="lstm",
                        help="the LSTM captioner or the image-blind Markov baseline (default lstm)")
    parser.add_argument("--views", type=int, default=None, metavar="K",
                        help="keep only the first K views of each scene (1..12; default all)")
    parser.add_argument("--beam", type=int, default=3, metavar="K",
                        help="beam width; 1 = greedy (default 3)")
    parser.add_argument("--mirror", action=argparse.BooleanOptionalAction, default=True,
                        help="average the image feature with that of the views mirrored "
                             "left-right, as predict and the app do (default on)")
    parser.add_argument("--batch-size", type=int, default=64, help="scenes per batch (default 64)")
    parser.add_argument("--threads", type=int, default=2, help="CPU threads (default 2)")
    parser.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    parser.add_argument("--by-strategy", action="store_true",
                        help="also give the valid rate by canonical strategy and the commonest "
                             "wrong answers (keys by_strategy, confusions)")
    parser.add_argument("--calibration", action="store_true",
                        help="also give how often answers given with each probability were valid: "
                             "ten bins of p, the expected calibration error and the valid rate of "
                             "the answers with p >= 0.5, 0.7, 0.9 (key calibration)")
    parser.add_argument("--by-fill", action="store_true",
                        help="also give the valid rate by footprint fill (projected area over the "
                             "footprint rectangle's): < 0.4, 0.4-0.6, 0.6-0.8, >= 0.8 "
                             "(key by_fill)")


def scene_fills(data: str) -> list[float]:
    """Each scene's footprint fill: the manifest's ``fill``, else computed from its shape."""
    from ..data.dataset_io import read_manifest
    from ..world.shapes import footprint_fill

    fills = []
    for r in read_manifest(data):
        scene = r.scene or {}
        if "fill" in scene:
            fills.append(float(scene["fill"]))
        elif "shape" in scene and "params" in scene:
            fills.append(footprint_fill(scene["shape"], scene["params"]))
        else:
            raise EvaluationError(f"{data}: scene {r.id} says neither its fill nor its shape; "
                                  "--by-fill needs generated scenes")
    return fills


def run(args: argparse.Namespace) -> dict:
    """Evaluate as the CLI does; returns the JSON object."""
    from ..checkpoint import DEFAULT_MARKOV, DEFAULT_WEIGHTS, load_checkpoint
    from ..data.scenes import load_scene_set

    if args.views is not None and not 1 <= args.views <= 12:
        raise EvaluationError(f"--views must be from 1 to 12, got {args.views}")
    if args.beam < 1:
        raise EvaluationError(f"--beam must be at least 1, got {args.beam}")
    for flag, wanted in (("--by-strategy", args.by_strategy),
                         ("--calibration", args.calibration),
                         ("--by-fill", args.by_fill)):
        if wanted and args.model == "markov":
            raise EvaluationError(f"{flag} needs --model lstm: the Markov baseline gives every "
                                  "scene the same answer")
    if args.model == "markov":  # image-blind: the manifest is all it needs
        from ..data.dataset_io import read_manifest
        weights = Path(args.weights or DEFAULT_MARKOV)
        records = read_manifest(args.data)
        m = evaluate_markov(load_markov(weights), [r.label for r in records],
                            [r.valid for r in records], beam=args.beam)
    else:
        weights = Path(args.weights or DEFAULT_WEIGHTS)
        ckpt = load_checkpoint(weights)
        scenes = load_scene_set(args.data, ckpt.config.image_size)
        if args.views:
            scenes = scenes.first_views(args.views)
        preds, nlls, probs = predict_scenes(ckpt.model, scenes, beam=args.beam,
                                            batch_size=args.batch_size, mirror=args.mirror)
        m = _metrics(scenes.valids, preds, nlls)
    m = {k: (None if isinstance(v, float) and math.isnan(v) else v) for k, v in m.items()}
    out = {**{k: m[k] for k in JSON_KEYS[:6]}, "model": args.model, "weights": str(weights)}
    if args.model == "lstm":
        out["mirror"] = args.mirror
    if args.by_strategy:
        out.update(strategy_breakdown(preds, scenes.valids))
    if args.calibration:
        out.update(calibration(preds, probs, scenes.valids))
    if args.by_fill:
        out.update(fill_breakdown(preds, scenes.valids, scene_fills(args.data)))
    return out


def scoring_main(command: str, run_fn, print_text, args: argparse.Namespace) -> int:
    """A scoring command (``evaluate``, ``compare``): ``run_fn(args)`` with ``--threads`` set,
    its JSON object printed with ``--json``, else ``print_text(out)``. Exit status 2, with a
    one-line message on stderr, when the model, the data or an option is bad."""
    from ..checkpoint import CheckpointError
    from ..data.dataset_io import DatasetError

    torch.set_num_threads(max(1, args.threads))
    try:
        out = run_fn(args)
    except (EvaluationError, CheckpointError, DatasetError) as exc:
        print(f"python -m grasp_demo {command}: error: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(out))
    else:
        print_text(out)
    return 0


def _print_text(out: dict) -> None:
    for k in JSON_KEYS:
        v = out[k]
        print(f"{k:>15}: {v:.4f}" if isinstance(v, float) else f"{k:>15}: {v}")
    for name, r in out.get("by_strategy", {}).items():
        print(f"{name:>15}: valid {r['valid_rate']:.3f} of {r['n']}")
    for c, q, k in out.get("confusions", []):
        print(f"{c + ' as ' + q:>15}: {k}")
    for lo, hi, n, rate in out.get("by_fill", []):
        got = "-" if rate is None else f"{rate:.3f}"
        print(f"{f'fill {lo:.1f}-{hi:.1f}':>15}: valid {got} of {n}")
    if "calibration" in out:
        cal = out["calibration"]
        for lo, hi, n, mean_p, rate in cal["bins"]:
            print(f"{f'p {lo:.1f}-{hi:.1f}':>15}: {n} answers, mean p {mean_p:.3f}, "
                  f"valid {rate:.3f}")
        print(f"{'ece':>15}: {cal['ece']:.4f}")
        for t, share, rate in cal["coverage"]:
            got = "-" if rate is None else f"{rate:.3f}"
            print(f"{f'p >= {t}':>15}: {share:.1%} of the answers, valid {got}")


def main(args: argparse.Namespace) -> int:
    return scoring_main("evaluate", run, _print_text, args)
