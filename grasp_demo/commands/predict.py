"""``python -m grasp_demo predict VIEW.png ...``: the top grasp strategies for one object.

The views are checked and reduced to gray as the app and the API do (``app/images.py``): the
same files give the same answer everywhere, and a bad file gets the same message.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch

from ..app.images import SUFFIXES, read_views


def view_files(paths: list[str]) -> list[str]:
    """The views named on the command line: a file as it is, a folder as the images directly in
    it, in name order (a scene folder of the dataset or of ``examples/``)."""
    out: list[str] = []
    for p in map(Path, paths):
        if p.is_dir():
            found = sorted(f for f in p.iterdir()
                           if f.is_file() and f.suffix.lower() in SUFFIXES)
            if not found:
                raise ValueError(f"{p} is a folder with no images in it "
                                 f"({', '.join(SUFFIXES)}); name the view files, or the "
                                 "folder that holds them")
            out.extend(map(str, found))
        elif not p.exists():
            raise ValueError(f"{p}: no such file or folder")
        else:
            out.append(str(p))
    return out


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("views", nargs="+", metavar="VIEW",
                        help="1 to 12 images of one object (any size or colour mode), or a "
                             "folder holding them")
    parser.add_argument("--weights", metavar="PATH", default=None,
                        help="checkpoint (default: the shipped weights/grasp_net.pt)")
    parser.add_argument("--beam", type=int, default=3, metavar="K",
                        help="beam width; 1 = greedy (default 3)")
    parser.add_argument("--n-best", type=int, default=3, metavar="N",
                        help="how many sequences to list (default 3)")
    parser.add_argument("--mirror", action=argparse.BooleanOptionalAction, default=True,
                        help="average the image feature with that of the views mirrored "
                             "left-right (default on; --no-mirror: one pass)")
    parser.add_argument("--threads", type=int, default=2, help="CPU threads (default 2)")
    parser.add_argument("--json", action="store_true", help="print one JSON object on stdout")


def main(args: argparse.Namespace) -> int:
    from ..checkpoint import DEFAULT_WEIGHTS, CheckpointError
    from ..inference import Predictor

    torch.set_num_threads(max(1, args.threads))
    if args.beam < 1 or args.n_best < 1:
        print("python -m grasp_demo predict: error: --beam and --n-best must be at least 1",
              file=sys.stderr)
        return 2
    weights = args.weights or str(DEFAULT_WEIGHTS)
    try:
        views = read_views(view_files(args.views))
        predictor = Predictor(weights, mirror=args.mirror)
        result = predictor.predict([v.gray for v in views], beam=args.beam, n_best=args.n_best)
    except (CheckpointError, ValueError, OSError) as exc:  # UploadError, InputError: ValueErrors
        print(f"python -m grasp_demo predict: error: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps({**result.to_dict(), "weights": weights, "n_views": len(views),
                          "mirror": args.mirror}))
        return 0
    for rank, s in enumerate(result.sequences, 1):
        name = s.strategy or "(not a known strategy)"
        print(f"{rank}. p={s.prob:.3f}  {name:<6} {' '.join(s.tokens)}")
    if result.markov is not None:
        m = result.markov
        print(f"Markov baseline (image-blind): p={m.prob:.3f}  {m.strategy} {' '.join(m.tokens)}")
    if result.ood is not None:
        o = result.ood
        verdict = ("UNUSUAL: these views are unlike the training world; do not trust the answer"
                   if o.unusual else "like the training world")
        print(f"OOD score {o.score:.2f} (threshold {o.threshold:.2f}, above "
              f"{o.percentile:.1f} % of held-out scenes): {verdict}")
    print(f"({result.timing_ms['total']:.1f} ms)")
    return 0
