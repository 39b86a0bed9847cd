"""How well the OOD score tells in-distribution scenes from inputs that break the world's rules.

    python benchmarks/bench_ood.py [--weights weights/grasp_net.pt] [--n-iid 600] [--n 300]
                                   [--json FILE] [--compare [--n-fit-pooled 1000]]

The checkpoint must hold OOD statistics (``python -m grasp_demo calibrate-ood``). Held-out
in-distribution scenes (seed 60003, drawn like the calibration set) are scored against:
  camera      the same kind of scenes seen from outside §3's camera bounds (elevation or
              distance; the renderer takes explicit cameras, so no image-space tricks);
  clutter     in-distribution views with random shapes and textures painted on the table top
              (never over the object);
  photos      crops of the sample images matplotlib ships (a photograph, a photographed
              package, a logo, an MRI slice, two elevation maps), six crops a "scene";
  shuffled    scenes made of one view of each of six different in-distribution scenes, in
              random order;
and, as a control that is *not* a break of the world, scenes of the shape families left out of
training (the model handles them; a low AUROC there is the wanted answer).
AUROC is the probability that a shifted input scores above an in-distribution one (ties half).
Reported: the stored score ("score", its "flagged" share above the threshold) and its two parts
alone (layout, consistency). ``--compare`` also scores the first decoding step's energy and
max log-probability, and the previous score, the pooled feature's Mahalanobis distance, fitted
here on ``--n-fit-pooled`` scenes drawn like the training recipe (seed FIT_SEED).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch
from PIL import Image

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from grasp_demo.checkpoint import DEFAULT_WEIGHTS, load_checkpoint  # noqa: E402
from grasp_demo.model.batch import SceneSet  # noqa: E402
from grasp_demo.ood import (  # noqa: E402
    CALIB_SEED,
    FIT_SEED,
    PARTS,
    features,
    ledoit_wolf,
    recipe_sets,
    tapped_maps,
)
from grasp_demo.world.camera import look_at_camera, nominal_azimuths, ring  # noqa: E402
from grasp_demo.world.render import env_hit, layout, render_views  # noqa: E402
from grasp_demo.world.sampler import SamplerOptions, sample_scene  # noqa: E402
from grasp_demo.world.shapes import FAMILIES  # noqa: E402

TEST_SEED = 60003          # held-out in-distribution scenes (the shifted sets reuse their draws)
SHIFT_SEED = 60004         # the random choices of the shifts themselves
CAMERAS = {"elevation 20°": (20.0, 0.60), "elevation 75°": (75.0, 0.60),
           "distance 0.40": (45.0, 0.40), "distance 0.90": (45.0, 0.90)}
PHOTOS = ("grace_hopper.jpg", "Minduka_Present_Blue_Pack.png", "logo2.png", "s1045.ima.gz",
          "jacksboro_fault_dem.npz", "topobathy.npz")


def auroc(neg: np.ndarray, pos: np.ndarray) -> float:
    """P(pos > neg) + P(pos == neg) / 2, by ranks (Mann-Whitney U)."""
    both = np.concatenate([neg, pos])
    order = both.argsort(kind="mergesort")
    ranks = np.empty(len(both))
    ranks[order] = np.arange(1, len(both) + 1)
    for v in np.unique(both[np.r_[False, np.diff(both[order]) == 0]] if len(both) else []):
        tie = both == v  # average ranks of ties
        ranks[tie] = ranks[tie].mean()
    u = ranks[len(neg):].sum() - len(pos) * (len(pos) + 1) / 2
    return float(u / (len(neg) * len(pos)))


# --------------------------------------------------------------------------- shifted inputs


def scene_options(recipe: dict) -> tuple[SamplerOptions, int]:
    """The calibration world's sampler options and view count, from a data recipe."""
    _, kw = recipe_sets(recipe)
    fams = kw["families"]
    return SamplerOptions(families=tuple(fams) if fams else None, jitter=kw["jitter"],
                          margins=kw["margins"]), kw["n_views"]


def render_set(n: int, seed: int, options: SamplerOptions, n_views: int, size: int,
               cameras=None) -> np.ndarray:
    """(n, V, S, S) uint8 views of scenes 0..n-1 of ``seed``; ``cameras(size)`` overrides §3's."""
    out = []
    for i in range(n):
        scene = sample_scene(seed, i, options)
        cams = cameras(size) if cameras else None
        out.append(render_views(scene, n_views, size, jitter=options.jitter and not cams,
                                cameras=cams))
    return np.stack(out)


def camera_ring(elevation: float, radius: float, n_views: int):
    return lambda size: [look_at_camera(az, size, elevation, radius)
                         for az in nominal_azimuths(n_views)]


def table_masks(scene, n_views: int, size: int, jitter: bool) -> np.ndarray:
    """(V, S, S) bool: pixels that show the table top and not the object, per view."""
    rng = np.random.default_rng([scene.seed, 2])  # the renderer's own camera draw
    cams = ring(n_views, size, rng if jitter else None)
    lay = layout(scene)
    views = render_views(scene, n_views, size, jitter=jitter)
    other = dataclasses.replace(scene, appearance=dataclasses.replace(
        scene.appearance, albedo_object=1.0 - scene.appearance.albedo_object))
    obj = render_views(other, n_views, size, jitter=jitter) != views  # blur widens it: safe
    masks = []
    for k, cam in enumerate(cams):
        _, face = env_hit(cam.centre, cam.rays(), lay, want_floor=False)
        masks.append((face.reshape(size, size) == 0) & ~obj[k])
    return np.stack(masks)


def paint_clutter(view: np.ndarray, mask: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Random ellipses, bars and striped patches of random grey, inside ``mask`` only."""
    S = view.shape[0]
    yy, xx = np.mgrid[0:S, 0:S].astype(np.float32)
    out = view.astype(np.float32)
    for _ in range(int(rng.integers(6, 15))):
        cy, cx = rng.uniform(0, S, 2)
        ry, rx = rng.uniform(0.03, 0.18, 2) * S
        a = rng.uniform(0, np.pi)
        u = ((xx - cx) * np.cos(a) + (yy - cy) * np.sin(a)) / rx
        v = (-(xx - cx) * np.sin(a) + (yy - cy) * np.cos(a)) / ry
        kind = rng.integers(3)
        shape = (u * u + v * v <= 1) if kind == 0 else (np.abs(u) <= 1) & (np.abs(v) <= 1)
        level = np.full_like(out, rng.uniform(0, 255))
        if kind == 2:  # a striped patch: a texture, not a flat blob
            period = rng.uniform(2, 8)
            level = np.where(np.sin(2 * np.pi * u * rx / period) > 0, level, 255 - level)
        paint = shape & mask
        out[paint] = level[paint]
    return np.clip(out, 0, 255).astype(np.uint8)


def clutter_set(n: int, options: SamplerOptions, n_views: int, size: int) -> np.ndarray:
    rng = np.random.default_rng([SHIFT_SEED, 1])
    out = []
    for i in range(n):
        scene = sample_scene(TEST_SEED, i, options)
        views = render_views(scene, n_views, size, jitter=options.jitter)
        masks = table_masks(scene, n_views, size, options.jitter)
        out.append(np.stack([paint_clutter(v, m, rng) for v, m in zip(views, masks)]))
    return np.stack(out)


def load_photos() -> list[np.ndarray]:
    """matplotlib's sample images as float gray arrays in [0, 1]."""
    import gzip

    from matplotlib import cbook

    out = []
    for name in PHOTOS:
        path = cbook.get_sample_data(name, asfileobj=False)
        if name.endswith(".npz"):
            with np.load(path) as z:
                a = np.asarray(z[z.files[0]] if "elevation" not in z.files else z["elevation"],
                               dtype=np.float64)
        elif name.endswith(".ima.gz"):
            with gzip.open(path) as f:
                a = np.frombuffer(f.read(), np.uint16).astype(np.float64).reshape(256, 256)
        else:
            with Image.open(path) as im:
                a = np.asarray(im.convert("L"), dtype=np.float64)
        lo, hi = np.percentile(a, [0.5, 99.5])
        out.append(np.clip((a - lo) / max(hi - lo, 1e-9), 0, 1))
    return out


def photo_set(n: int, n_views: int, size: int) -> np.ndarray:
    """Each "scene": six random square crops (a quarter to all of the short side) of one image."""
    rng = np.random.default_rng([SHIFT_SEED, 2])
    photos = load_photos()
    out = np.zeros((n, n_views, size, size), np.uint8)
    for i in range(n):
        a = photos[i % len(photos)]
        H, W = a.shape
        for k in range(n_views):
            side = int(rng.uniform(0.25, 1.0) * min(H, W))
            top, left = rng.integers(0, H - side + 1), rng.integers(0, W - side + 1)
            crop = Image.fromarray((a[top:top + side, left:left + side] * 255).astype(np.uint8))
            out[i, k] = np.asarray(crop.resize((size, size), Image.BILINEAR))
    return out


def shuffled_set(views: np.ndarray, n: int) -> np.ndarray:
    """Scenes of one view from each of V different scenes of ``views`` (N, V, S, S)."""
    rng = np.random.default_rng([SHIFT_SEED, 3])
    N, V = views.shape[:2]
    out = np.zeros((n, *views.shape[1:]), np.uint8)
    for i in range(n):
        src = rng.choice(N, size=V, replace=False)
        out[i] = views[src, rng.integers(0, V, size=V)]
    return out


def as_scenes(views: np.ndarray, size: int) -> SceneSet:
    return SceneSet.from_items(((v, None, None) for v in views), size)


# --------------------------------------------------------------------------- scores


@torch.inference_mode()
def first_step_scores(model, scenes: SceneSet) -> dict[str, np.ndarray]:
    """Energy (-logsumexp of the first step's allowed logits) and -max log-prob, per scene."""
    from grasp_demo.model.vocab import BOS_ID, constrain

    feat = features(model, scenes)
    dec = model.decoder
    state = dec.seed(feat)
    prev = torch.full((feat.shape[0],), BOS_ID, dtype=torch.long)
    out, hc = dec._lstm(dec.embed(prev).unsqueeze(1), state[:2])
    logits = constrain(dec._logits(out, (*hc, *state[2:]))[:, 0], step=0)
    finite = torch.where(torch.isfinite(logits), logits, torch.full_like(logits, -1e9))
    return {"energy": (-torch.logsumexp(finite, dim=1)).numpy(),
            "neg_max_logprob": (-torch.log_softmax(finite, dim=1).max(dim=1).values).numpy()}


def pooled_mahalanobis(model, recipe: dict, n_fit: int):
    """The previous score: the pooled feature's Mahalanobis distance (Ledoit-Wolf), fitted on
    ``n_fit`` scenes drawn like the training recipe; a function of a SceneSet."""
    from grasp_demo.data.scenes import generated_scene_set

    fit_kw, _ = recipe_sets(recipe)
    fit = generated_scene_set(n_fit, FIT_SEED, size=model.config.image_size, progress=False,
                              **fit_kw)
    mean, cov, _ = ledoit_wolf(features(model, fit).double().numpy())
    prec = np.linalg.pinv(cov, hermitian=True)

    def score(scenes: SceneSet) -> np.ndarray:
        d = features(model, scenes).double().numpy() - mean
        return np.sqrt(np.maximum(((d @ prec) * d).sum(axis=1), 0))
    return score


def build_sets(recipe: dict, size: int, n_iid: int, n: int) -> dict[str, np.ndarray]:
    """Every set's (N, V, S, S) uint8 views, in-distribution first."""
    options, V = scene_options(recipe)
    sets = {"iid": render_set(n_iid, TEST_SEED, options, V, size)}
    for name, (el, r) in CAMERAS.items():
        sets[f"camera: {name}"] = render_set(n, TEST_SEED, options, V, size,
                                             camera_ring(el, r, V))
    sets["clutter on the table"] = clutter_set(n, options, V, size)
    sets["photos (matplotlib samples)"] = photo_set(n, V, size)
    sets["shuffled views of 6 scenes"] = shuffled_set(sets["iid"], n)
    held = [f for f in FAMILIES if f not in (recipe.get("families") or FAMILIES)]
    if held:
        sets[f"control: held-out families ({', '.join(held)})"] = render_set(
            n, TEST_SEED, dataclasses.replace(options, families=tuple(held)), V, size)
    return sets


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--weights", default=str(DEFAULT_WEIGHTS))
    p.add_argument("--n-iid", type=int, default=600, help="held-out iid scenes (default 600)")
    p.add_argument("--n", type=int, default=300, help="scenes of each shifted kind (default 300)")
    p.add_argument("--compare", action="store_true", help="also the first step's energy / MSP")
    p.add_argument("--n-fit-pooled", type=int, default=1000,
                   help="with --compare: scenes the pooled feature's statistics are fitted on")
    p.add_argument("--json", metavar="FILE", help="write the table as JSON too")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    ckpt = load_checkpoint(args.weights)
    stats = ckpt.ood
    if stats is None:
        print(f"{args.weights}: no OOD statistics; run python -m grasp_demo calibrate-ood",
              file=sys.stderr)
        return 2
    t0 = time.time()
    size = ckpt.config.image_size
    sets = build_sets(ckpt.data_recipe, size, args.n_iid, args.n)
    pooled = pooled_mahalanobis(ckpt.model, ckpt.data_recipe, args.n_fit_pooled) if (
        args.compare) else None
    scores: dict[str, dict[str, np.ndarray]] = {}
    for name, views in sets.items():
        scenes = as_scenes(views, size)
        t = tapped_maps(ckpt.model, scenes)
        parts = stats.parts(t.taps, t.mask)
        scores[name] = {"score": stats.combine(parts).numpy(),
                        **{p: parts[:, k].numpy() for k, p in enumerate(PARTS)}}
        if args.compare:
            scores[name]["pooled_mahalanobis"] = pooled(scenes)
            scores[name].update(first_step_scores(ckpt.model, scenes))
    methods = list(scores["iid"])
    rows = []
    for name, sc in scores.items():
        row = {"set": name, "n": len(sc["score"]),
               "flagged": float((sc["score"] > stats.threshold).mean())}
        if name != "iid":
            row.update({f"auroc_{m}": auroc(scores["iid"][m], sc[m]) for m in methods})
        rows.append(row)
    head = ["set", "n", "flagged (> threshold)"] + [f"AUROC {m}" for m in methods]
    print("| " + " | ".join(head) + " |\n|" + " --- |" * len(head))
    for r in rows:
        cells = [r["set"], str(r["n"]), f"{r['flagged']:.3f}"] + [
            f"{r[f'auroc_{m}']:.3f}" if f"auroc_{m}" in r else "" for m in methods]
        print("| " + " | ".join(cells) + " |")
    print(f"threshold {stats.threshold:.3f} (the {100 * stats.quantile:g} % quantile of "
          f"{len(stats.calib)} calibration scenes, seed {CALIB_SEED}); "
          f"{time.time() - t0:.0f} s", file=sys.stderr)
    if args.json:
        Path(args.json).write_text(json.dumps({"threshold": stats.threshold, "rows": rows},
                                              indent=2) + "\n")
    return 0


if __name__ == "__main__":
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    sys.exit(main())
