"""``python -m grasp_demo compare``: two models on the same scenes, scene by scene.

The valid rates of two checkpoints differ by a few scenes in a thousand, which is within what a
second training seed moves; what tells them apart is the scenes only one of them gets right
(``metrics.paired_counts``, the exact sign test on that split). This is how candidates for the
shipped weights are chosen (docs/model.md, "The shipped weights").
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import NamedTuple

from ..metrics import answered_right, canonical_key, paired_counts


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("a", metavar="A.pt", help="first checkpoint (e.g. the shipped weights)")
    parser.add_argument("b", metavar="B.pt", help="second checkpoint (e.g. a candidate)")
    parser.add_argument("--data", required=True, action="append", metavar="DIR",
                        help="labelled dataset folder (§6); repeat it for several sets, which "
                             "are then also pooled")
    parser.add_argument("--beam", type=int, default=3, metavar="K",
                        help="beam width; 1 = greedy (default 3)")
    parser.add_argument("--mirror", action=argparse.BooleanOptionalAction, default=True,
                        help="average the image feature with the mirrored views' (default on)")
    parser.add_argument("--threads", type=int, default=2, help="CPU threads (default 2)")
    parser.add_argument("--changed", action="store_true",
                        help="also list the scenes only one model answers right: their id, "
                             "shape, canonical answer, and each model's answer and probability")
    parser.add_argument("--json", action="store_true", help="print one JSON object on stdout")


class _Answers(NamedTuple):
    right: list[bool]       # a valid sequence
    canonical: list[bool]   # the canonical one
    preds: list[list[str]]
    probs: list[float]


def _answers(ckpt, scenes, beam: int, mirror: bool) -> _Answers:
    """Each scene's answer as the model gives it, and whether it is valid and canonical."""
    from ..training.evaluate import predict_scenes

    out = predict_scenes(ckpt.model, scenes, beam=beam, mirror=mirror)
    canon = [" ".join(p) == canonical_key(v) for p, v in zip(out.preds, scenes.valids)]
    return _Answers(answered_right(out.preds, scenes.valids), canon, out.preds, out.probs)


def _load(data: str):
    """A dataset folder's records and views, every scene with its valid set."""
    from ..data.dataset_io import load_dataset
    from ..training.evaluate import EvaluationError

    records, views = load_dataset(data)
    if any(r.valid is None for r in records):
        raise EvaluationError(f"{data}: comparing needs each scene's valid set; some lack it")
    return records, views


def _changed(records: list, a: _Answers, b: _Answers) -> list[dict]:
    """The scenes right by one model only, with both answers."""
    return [{"id": r.id, "shape": (r.scene or {}).get("shape"), "right_by": "a" if ra else "b",
             "canonical": canonical_key(r.valid), "a": " ".join(a.preds[i]),
             "p_a": round(a.probs[i], 4), "b": " ".join(b.preds[i]), "p_b": round(b.probs[i], 4)}
            for i, (r, ra, rb) in enumerate(zip(records, a.right, b.right)) if ra != rb]


def _row(right_a: list[bool], right_b: list[bool], canon_a: list[bool],
         canon_b: list[bool]) -> dict:
    n = len(right_a)
    return {"n": n, "valid_a": sum(right_a) / n, "valid_b": sum(right_b) / n,
            "canonical_a": sum(canon_a) / n, "canonical_b": sum(canon_b) / n,
            **paired_counts(right_a, right_b)}


def run(args: argparse.Namespace) -> dict:
    """Compare as the CLI does; returns the JSON object: {"a", "b", "sets": {DIR: row}, and
    "pooled": row when there are several sets}; a row holds n, both valid and canonical rates,
    only_a, only_b and sign_p."""
    from ..checkpoint import load_checkpoint
    from ..data.scenes import scene_set_of
    from ..training.evaluate import EvaluationError

    if args.beam < 1:
        raise EvaluationError(f"--beam must be at least 1, got {args.beam}")
    models = [load_checkpoint(Path(w)) for w in (args.a, args.b)]
    sets, pooled = {}, [[], [], [], []]
    for data in args.data:
        records, views = _load(data)  # read once; each model sees it at its own size
        scenes = {size: scene_set_of(zip(records, views), size)
                  for size in {m.config.image_size for m in models}}
        a, b = (_answers(m, scenes[m.config.image_size], args.beam, args.mirror)
                for m in models)
        sets[data] = _row(a.right, b.right, a.canonical, b.canonical)
        if args.changed:
            sets[data]["changed"] = _changed(records, a, b)
        for acc, part in zip(pooled, (a.right, b.right, a.canonical, b.canonical)):
            acc += part
    out = {"a": args.a, "b": args.b, "beam": args.beam, "mirror": args.mirror, "sets": sets}
    if len(sets) > 1:
        out["pooled"] = _row(*pooled)
    return out


def _line(name: str, r: dict) -> str:
    return (f"{name}: n {r['n']}  valid {r['valid_a']:.4f} / {r['valid_b']:.4f}  canonical "
            f"{r['canonical_a']:.4f} / {r['canonical_b']:.4f}  right only by A {r['only_a']}, "
            f"only by B {r['only_b']} (sign test p = {r['sign_p']:.4f})")


def _print_text(out: dict) -> None:
    print(f"A = {out['a']}\nB = {out['b']}")
    for data, r in out["sets"].items():
        print(_line(data, r))
        for c in r.get("changed", []):
            print(f"  right only by {c['right_by'].upper()}  {c['id']}  {c['shape'] or '?'}  "
                  f"canonical: {c['canonical']}  A: {c['a']} ({c['p_a']:.2f})  "
                  f"B: {c['b']} ({c['p_b']:.2f})")
    if "pooled" in out:
        print(_line("pooled", out["pooled"]))


def main(args: argparse.Namespace) -> int:
    from .evaluate import scoring_main

    return scoring_main("compare", run, _print_text, args)
