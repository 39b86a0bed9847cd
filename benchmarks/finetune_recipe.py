"""Does a fine-tune on corrections of a shifted domain gain there without forgetting?

    python benchmarks/finetune_recipe.py --families bowl,cup,prism --hard-appearance --facets 8 \
        [--runs 3] [--set lr=1e-3 --set freeze_bn=true --set aug.noise=0.02 ...]

Makes a domain shift (shape families, renderer variants), N "corrections" of it with their true
labels (drawn from each scene's valid set, seed A + run), a held-out test set of that shift
(seed B, margins applied) and an iid regression set drawn like the shipped recipe's test sets
(its training families, balanced, margins, jitter; seed 30001). Each run fine-tunes the weights
with ``grasp_demo.training.fine_tune`` (the app's defaults, changed by ``--set``), with the
fine-tune seed ``seed + run``, and scores the parent and the new model on both sets as the app
answers (beam 3, mirror averaging): valid rates, the gain on the shift, the loss on the iid set,
the scenes right only by one model and the exact sign test's p, and the fine-tune's time.
Like the app, every ``--holdout-every``-th correction is held out (not trained on).
The generated sets and the parent's scores are cached under ``--cache``.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import torch  # noqa: E402

from grasp_demo.checkpoint import load_checkpoint  # noqa: E402
from grasp_demo.data.generate import generate  # noqa: E402
from grasp_demo.metrics import answered_right, paired_counts  # noqa: E402
from grasp_demo.model import AugmentConfig  # noqa: E402
from grasp_demo.model.batch import SceneSet  # noqa: E402
from grasp_demo.training.evaluate import predict_scenes  # noqa: E402
from grasp_demo.training.fine_tune import FineTuneOptions, fine_tune  # noqa: E402
from grasp_demo.world.sampler import SamplerOptions  # noqa: E402

BEAM = 3  # as the app answers
TARGET_GAIN, TARGET_LOSS, TARGET_S = 0.05, 0.005, 90.0


# The recipe fine_tune had before FineTuneOptions (its fixed choices), as --set pairs.
PRESETS = {"default": [],
           "before": ["replay=plain", "keep=best", "aug=fit", "weight_decay=1e-4", "epochs=2",
                      "lr=3e-4", "n_replay=96", "freeze_bn=false", "pull=0", "ema=0", "distill=0",
                      "repeat=1"]}


def parse_set(pairs: list[str]) -> FineTuneOptions:
    """FineTuneOptions from key=value pairs (aug.KEY=V sets one augmentation range; aug=none
    switches it off, aug=fit uses FitOptions' default ranges)."""
    base = FineTuneOptions()
    kw, aug = {}, dict(base.augment.to_dict()) if base.augment else None
    types = {f.name: type(getattr(base, f.name)) for f in dataclasses.fields(base)}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep:
            raise SystemExit(f"--set {pair!r}: expected KEY=VALUE")
        if key == "aug":
            aug = {"none": None, "fit": AugmentConfig().to_dict()}.get(value, "bad")
            if aug == "bad":
                raise SystemExit("--set aug=none|fit (or aug.KEY=VALUE)")
        elif key.startswith("aug."):
            if aug is None or key[4:] not in aug:
                raise SystemExit(f"--set {key}: not an augmentation range (or aug=none given)")
            aug[key[4:]] = type(aug[key[4:]])(value)
        elif key in ("budget_s",):
            kw[key] = None if value == "none" else float(value)
        elif key in types:
            t = types[key]
            kw[key] = value.lower() in ("1", "true", "yes") if t is bool else t(value)
        else:
            raise SystemExit(f"--set {key}: unknown; options are {', '.join(types)}")
    kw["augment"] = AugmentConfig(**aug) if aug is not None else None
    try:
        return FineTuneOptions(**kw).check()
    except ValueError as exc:
        raise SystemExit(f"--set: {exc}") from None


def scene_set(n: int, seed: int, options: SamplerOptions, cache: Path, size: int
              ) -> tuple[SceneSet, list]:
    """Generated scenes (cached) as a SceneSet and the raw (views, label) pairs."""
    key = json.dumps([n, seed, size, dataclasses.asdict(options)], sort_keys=True)
    path = cache / f"set-{hashlib.sha1(key.encode()).hexdigest()[:16]}.pt"
    if path.is_file():
        items = torch.load(path, weights_only=False)
    else:
        items = [(v, r.label, r.valid, r.scene) for r, v in
                 generate(n, seed, size=size, options=options, workers=1, progress=False)]
        cache.mkdir(parents=True, exist_ok=True)
        torch.save(items, path)
    return SceneSet.from_items(items, size), [(v, lab) for v, lab, *_ in items]


def right(model: torch.nn.Module, scenes: SceneSet) -> list[bool]:
    return answered_right(predict_scenes(model, scenes, beam=BEAM, mirror=True).preds,
                          scenes.valids)


def parent_right(weights: Path, scenes: SceneSet, tag: str, cache: Path) -> list[bool]:
    """The parent's answers on a set, scored once (cached by weights and set)."""
    h = hashlib.sha1(weights.read_bytes()).hexdigest()[:12]
    path = cache / f"right-{h}-{tag}.json"
    if path.is_file():
        return json.loads(path.read_text())
    r = right(load_checkpoint(weights).model, scenes)
    path.write_text(json.dumps(r))
    return r


def compare(old: list[bool], new: list[bool]) -> dict:
    c = paired_counts(old, new)
    return {"old": sum(old) / len(old), "new": sum(new) / len(new), "n": len(old),
            "only_old": c["only_a"], "only_new": c["only_b"], "p": c["sign_p"]}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    a = ap.add_argument
    a("--weights", type=Path, default=REPO / "weights" / "grasp_net.pt")
    a("--families", default="bowl,cup,prism", help="the shift's shape families")
    a("--facets", type=int, default=0, help="renderer variant: curved surfaces as K-facet meshes")
    a("--hard-appearance", action="store_true", help="the hardest corner of the appearance")
    a("--object-texture", action="store_true", help="renderer variant: texture on the object")
    a("--n-corrections", type=int, default=100)
    a("--holdout-every", type=int, default=5,
      help="hold out every k-th correction as the app does (0: train on all)")
    a("--corrections-seed", type=int, default=20001, help="seed A (plus the run's index)")
    a("--n-test", type=int, default=400)
    a("--test-seed", type=int, default=20501, help="seed B of the held-out shift test set")
    a("--n-iid", type=int, default=1000)
    a("--iid-seed", type=int, default=30001)
    a("--runs", type=int, default=3, help="runs: fine-tune seed and correction draw + i")
    a("--first-run", type=int, default=0)
    a("--preset", choices=sorted(PRESETS), default="default",
      help="start from FineTuneOptions' defaults, or from the recipe before them ('before')")
    a("--set", action="append", default=[], metavar="KEY=VALUE",
      help="a FineTuneOptions field (aug.KEY=V for an augmentation range)")
    a("--pseudo", type=int, default=0,
      help="unlabelled scenes of the shift (seed 20901 + run) added with the parent's own answer "
           "as their label where its probability is at least --pseudo-min-p (self-training)")
    a("--pseudo-min-p", type=float, default=0.9)
    a("--threads", type=int, default=1)
    a("--keep", type=Path, help="write each run's fine-tuned checkpoint here as run<i>.pt")
    a("--cache", type=Path, default=Path(tempfile.gettempdir()) / "grasp_demo_finetune_cache")
    a("--label", default="", help="a name for the row")
    a("--json", type=Path, help="append each run's figures to this JSON-lines file")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    options = parse_set(PRESETS[args.preset] + args.set)
    size = int(load_checkpoint(args.weights).config.image_size)
    recipe = load_checkpoint(args.weights).data_recipe
    shift = dict(families=tuple(args.families.split(",")), facets=args.facets,
                 hard_appearance=args.hard_appearance, object_texture=args.object_texture,
                 jitter=True)
    test, _ = scene_set(args.n_test, args.test_seed, SamplerOptions(margins=True, **shift),
                        args.cache, size)
    iid, _ = scene_set(args.n_iid, args.iid_seed, SamplerOptions(
        families=tuple(recipe.get("families") or ()) or None, balanced=True, margins=True,
        jitter=True), args.cache, size)
    old_test = parent_right(args.weights, test, f"shift-{args.n_test}-{args.test_seed}-"
                            f"{hashlib.sha1(repr(shift).encode()).hexdigest()[:8]}", args.cache)
    old_iid = parent_right(args.weights, iid, f"iid-{args.n_iid}-{args.iid_seed}", args.cache)
    print(f"shift {shift}: parent valid {sum(old_test) / len(old_test):.3f} on {len(test)}; "
          f"iid {sum(old_iid) / len(old_iid):.3f} on {len(iid)}")
    print(f"options {options.to_dict()}")
    rows = []
    for run in range(args.first_run, args.first_run + args.runs):
        _, corr = scene_set(args.n_corrections, args.corrections_seed + run,
                            SamplerOptions(**shift), args.cache, size)
        k = args.holdout_every
        train = [c for i, c in enumerate(corr) if not k or i % k != 1]
        opts = dataclasses.replace(options, seed=options.seed + run)
        n_pseudo = 0
        if args.pseudo:  # corrections keep their repeats; pseudo-labelled scenes come once
            pool, raw = scene_set(args.pseudo, 20901 + run, SamplerOptions(**shift), args.cache,
                                  size)
            out = predict_scenes(load_checkpoint(args.weights).model, pool, beam=BEAM,
                                 mirror=True)
            sure = [i for i, p in enumerate(out.probs) if p >= args.pseudo_min_p]
            n_pseudo = len(sure)
            ok = answered_right([out.preds[i] for i in sure], [pool.valids[i] for i in sure])
            print(f"pseudo-labels: {n_pseudo} of {len(pool)} at p >= {args.pseudo_min_p}, "
                  f"{sum(ok) / max(1, n_pseudo):.3f} of them valid")
            train = train * opts.repeat + [(raw[i][0], out.preds[i]) for i in sure]
            opts = dataclasses.replace(opts, repeat=1)
        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.perf_counter()
            path, metrics = fine_tune(args.weights, train, out=Path(tmp) / "ft.pt", options=opts)
            seconds = time.perf_counter() - t0
            new = load_checkpoint(path).model
            if args.keep:
                args.keep.mkdir(parents=True, exist_ok=True)
                shutil.copyfile(path, args.keep / f"run{run}.pt")
        s, r = compare(old_test, right(new, test)), compare(old_iid, right(new, iid))
        row = {"label": args.label, "run": run, "shift": s, "iid": r, "gain": s["new"] - s["old"],
               "loss": r["old"] - r["new"], "seconds": round(seconds, 1),
               "steps": metrics["steps"], "trained_on": len(train), "pseudo": n_pseudo,
               "options": opts.to_dict(),
               "argv": sys.argv[1:] if argv is None else argv, "date": time.strftime("%Y-%m-%d")}
        rows.append(row)
        print(f"run {run}: shift {s['old']:.3f} -> {s['new']:.3f} (gain {row['gain']:+.3f}, "
              f"only old/new {s['only_old']}/{s['only_new']}, p {s['p']:.3g}); iid "
              f"{r['old']:.3f} -> {r['new']:.3f} (loss {row['loss']:+.4f}, only old/new "
              f"{r['only_old']}/{r['only_new']}, p {r['p']:.3g}); {row['seconds']} s, "
              f"{row['steps']} steps", flush=True)
        if args.json:
            with args.json.open("a") as f:
                f.write(json.dumps(row) + "\n")
    if not rows:
        return 0
    gain = statistics.mean(r["gain"] for r in rows)
    loss = statistics.mean(r["loss"] for r in rows)
    secs = max(r["seconds"] for r in rows)
    worst_p = min(r["iid"]["p"] for r in rows if r["loss"] > 0) if any(
        r["loss"] > 0 for r in rows) else 1.0
    met = gain >= TARGET_GAIN and loss <= TARGET_LOSS and worst_p >= 0.05 and secs <= TARGET_S
    print(f"mean of {len(rows)}: gain {gain:+.3f}, loss {loss:+.4f}, smallest p of a loss "
          f"{worst_p:.3g}, slowest {secs:.1f} s -> targets (gain >= {TARGET_GAIN}, loss <= "
          f"{TARGET_LOSS} not significant, <= {TARGET_S:.0f} s) {'met' if met else 'NOT met'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
