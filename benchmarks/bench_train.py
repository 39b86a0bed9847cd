"""Training throughput of the default model: fp32 against bf16 autocast, side by side in one run.

    python benchmarks/bench_train.py [--steps 12] [--batch-size 32] [--threads 2]
                                     [--fovea 24 --context-size 32 [--middle 64] [--patch]
                                      [--fovea-only]]

Times the project's one optimizer-step path (``training.loop.train_one_epoch``: augmentation,
forward, backward, AdamW) on random 6-view scenes at 128 px, the default GraspNet, after a warm-up,
for each precision, with the weights in channels-last layout as ``fit`` keeps them (and, for the
ratio, fp32 in the default layout). Prints scenes/s and the speed-up over plain fp32. bf16 is fast
where the CPU has AMX or AVX-512 BF16 (``lscpu | grep -o amx_bf16``); elsewhere it is emulated and
slower, which this benchmark shows too. With ``--fovea F --context-size C`` it also times, fp32
channels-last, that fovea model as trained by default (pseudo-colour the 128 px view, then resize
it to C) against ``--resize-first`` (resize the gray view, then colour it), and ``--resize-first``
with the augmentation made on what the streams read (``augment.augment_streams``, what training
does) instead of on the whole views, all with the shipped command's augmentation
ranges, with the ratios; and with ``--middle M`` also ``--resize-first`` with a third stream on the
centred M px crop, and with ``--patch`` the context stream's patchify stem (``--context-stem
patch``) on the coloured view.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from grasp_demo.model import AugmentConfig, GraspNet, GraspNetConfig  # noqa: E402
from grasp_demo.model.batch import SceneSet  # noqa: E402
from grasp_demo.training.loop import TrainState, train_one_epoch  # noqa: E402

# The shipped command's --aug flags (README): no blur, so the augmentation can be made by stream.
SHIPPED_AUG = AugmentConfig(blur=0.0, noise=0.01, scale=0.02, hflip=0.5, gamma=0.1, contrast=0.1)


def random_scenes(n: int, size: int = 128, views: int = 6) -> SceneSet:
    """n scenes of random views, each labelled TOP with known geometry (targets are not timed)."""
    g = torch.Generator().manual_seed(0)
    items = []
    scene = {"w": 0.05, "l": 0.08, "h": 0.06, "e": 0.1, "g": None}
    for _ in range(n):
        v = torch.randint(0, 256, (views, size, size), generator=g, dtype=torch.uint8).numpy()
        items.append((v, ["reach:top", "close:power"], {"reach:top close:power": 1.0}, scene))
    return SceneSet.from_items(items, size)


def scenes_per_s(precision: str, channels_last: bool, scenes: SceneSet, steps: int,
                 batch: int, config: GraspNetConfig | None = None,
                 augment: AugmentConfig | None = None, by_stream: bool = False) -> float:
    torch.manual_seed(0)
    net = GraspNet(config or GraspNetConfig())
    if channels_last:
        net = net.to(memory_format=torch.channels_last)
    opt = torch.optim.AdamW(net.parameters(), lr=1e-3)

    def run(n_steps: int) -> float:
        state = TrainState(total_steps=n_steps)
        stop = lambda s, _loss: s.step >= n_steps  # noqa: E731
        t = time.perf_counter()
        train_one_epoch(net, opt, scenes, state, batch_size=batch, lr=1e-3,
                        augment=augment or AugmentConfig(), on_step=stop, precision=precision,
                        by_stream=by_stream)
        return time.perf_counter() - t

    run(2)  # warm-up: oneDNN picks its kernels
    return steps * batch / run(steps)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=12)
    ap.add_argument("--batch-size", type=int, default=32)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--fovea", type=int, default=0, help="also time this fovea model (fp32)")
    ap.add_argument("--context-size", type=int, default=32, help="its context size")
    ap.add_argument("--middle", type=int, default=0,
                    help="with --fovea: also time --resize-first with this middle crop (fp32)")
    ap.add_argument("--patch", action="store_true",
                    help="with --fovea: also time the context stream's patchify stem (fp32)")
    ap.add_argument("--fovea-only", action="store_true",
                    help="skip the default model's precisions; time only the fovea variants")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    scenes = random_scenes(args.batch_size * (args.steps + 2))
    print(f"training throughput, default GraspNet, 6 views at 128 px, batch {args.batch_size}, "
          f"{args.steps} steps, {args.threads} threads, torch {torch.__version__}")
    base = None
    for precision, cl in () if args.fovea_only else (("fp32", False), ("fp32", True),
                                                     ("bf16", True)):
        r = scenes_per_s(precision, cl, scenes, args.steps, args.batch_size)
        base = base or r
        layout = "channels-last" if cl else "default layout"
        print(f"  {precision} {layout:15s} {r:6.1f} scenes/s  x{r / base:.2f}")
    if args.fovea:
        print(f"fovea {args.fovea} px, context {args.context_size} px, fp32 channels-last, "
              "the shipped command's augmentation:")
        first = None
        variants = [("colour, then resize", False, 0, "resize", False),
                    ("resize, then colour", True, 0, "resize", False),
                    ("the same, augm. by stream", True, 0, "resize", True)]
        if args.middle:
            variants.append((f"the same + middle {args.middle}", True, args.middle, "resize", True))
        if args.patch:
            variants.append(("colour, patchify stem", False, 0, "patch", False))
        for name, resize_first, middle, stem, by_stream in variants:
            cfg = GraspNetConfig(fovea=args.fovea, context_size=args.context_size,
                                 predicate_weight=1.0, resize_first=resize_first, middle=middle,
                                 context_stem=stem)
            r = scenes_per_s("fp32", True, scenes, args.steps, args.batch_size, cfg, SHIPPED_AUG,
                             by_stream)
            first = first or r
            print(f"  {name:24s} {r:6.1f} scenes/s  x{r / first:.2f}")


if __name__ == "__main__":
    main()
