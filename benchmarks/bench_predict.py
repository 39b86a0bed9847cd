"""Latency and throughput of the default model on 2 CPU threads, and the thesis-scale ratio.

    python benchmarks/bench_predict.py [--weights weights/grasp_net.pt] [--repeats 30]
                                       [--fovea 64 --context-size 64] [OTHER_TREE ...]

Measures, with random inputs: one prediction (6 views, 128 px, beam 3, n-best 3, preprocessing
included) and one explanation (Grad-CAM of the best sequence) through ``Predictor``, as the app
and the CLIs run it (mirror averaging on) and in one pass (``--no-mirror``); the same prediction
on the plain eval-mode model instead of the Predictor's inference copy (``model/frozen.py``);
the floating-point operations of one prediction (``torch.utils.flop_counter``) and the share of
the machine's matmul peak they reach (the peak measured in the same run: a 2048 x 2048 float32
matmul on the same threads); batch throughput of the encoder plus greedy decoding (scenes/s);
and the same prediction in one pass with a randomly initialised VGG16-BN backbone at 224 px (the
thesis-scale setup) for the speed ratio.
Without trained weights a randomly initialised default model is timed (same architecture).
With ``--fovea F`` a randomly initialised model with that fovea (and ``--context-size``) is timed
too, in the same run, and its ratio to the default model printed.
With other checkouts of the repository (``OTHER_TREE``), one prediction and one pass of 8 scenes
(``predict_many``) are also timed for this tree and each of them, with the same weights, each tree
in its own process and the trees taking turns for ``--rounds`` rounds (so that a shared machine's
drift falls on all of them alike); the least median of each tree is printed.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, os.environ.get("BENCH_TREE") or str(ROOT))  # --child: another checkout's code

from grasp_demo.checkpoint import DEFAULT_WEIGHTS, save_checkpoint  # noqa: E402
from grasp_demo.inference import Predictor  # noqa: E402
from grasp_demo.model import GraspNet, GraspNetConfig, LSTMStepper, greedy  # noqa: E402


def median_ms(fn, repeats: int, warmup: int = 3) -> float:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return 1e3 * statistics.median(times)


def interleaved_ms(fns: dict, rounds: int, per: int = 4, warmup: int = 10) -> dict:
    """Median ms of each of several functions, measured in alternating rounds, so that caches
    warming up and the machine's drift fall on all of them alike."""
    for fn in fns.values():
        for _ in range(warmup):
            fn()
    times = {k: [] for k in fns}
    for _ in range(rounds):
        for k, fn in fns.items():
            for _ in range(per):
                t = time.perf_counter()
                fn()
                times[k].append(time.perf_counter() - t)
    return {k: 1e3 * statistics.median(v) for k, v in times.items()}


def predictor_for(config: GraspNetConfig, weights: Path | None, tmp: Path,
                  mirror: bool = True) -> Predictor:
    if weights is not None and weights.exists():
        return Predictor(weights, mirror=mirror)
    torch.manual_seed(0)
    return Predictor(save_checkpoint(tmp / f"{config.backbone}.pt", GraspNet(config)),
                     mirror=mirror)


def matmul_peak(n: int = 2048, repeats: int = 10) -> float:
    """GFLOP/s of the best of ``repeats`` float32 n x n matmuls: the machine's practical peak."""
    a, b = torch.randn(n, n), torch.randn(n, n)
    best = min(median_ms(lambda: a @ b, 1, warmup=2) for _ in range(repeats))
    return 2 * n ** 3 / (best / 1e3) / 1e9


def flops_of(fn) -> tuple[float, dict[str, float]]:
    """Floating-point operations of one call of ``fn`` (a multiply-add counts 2), and by op."""
    from torch.utils.flop_counter import FlopCounterMode
    with FlopCounterMode(display=False) as counter:
        fn()
    by_op = {str(k): float(v) for k, v in counter.get_flop_counts().get("Global", {}).items()}
    return float(counter.get_total_flops()), by_op


def throughput(p: Predictor, batch: int, size: int, seconds: float = 5.0) -> float:
    """Scenes/s of encode + greedy decoding over batches of 6-view scenes."""
    x = torch.rand(batch, 6, 1, size, size)
    mask = torch.ones(batch, 6, dtype=torch.bool)
    n, t0 = 0, time.perf_counter()
    with torch.inference_mode():
        while time.perf_counter() - t0 < seconds:
            greedy(LSTMStepper(p.net.decoder, p.net.encode(x, mask, mirror=p.mirror)),
                   batch)
            n += batch
    return n / (time.perf_counter() - t0)


def timings(p: Predictor, views: list, repeats: int, batch: int) -> tuple[float, float, float]:
    """Median predict ms, median explain ms and greedy batch throughput (scenes/s) of one model."""
    pred = median_ms(lambda: p.predict(views, beam=3, n_best=3), repeats)
    expl = median_ms(lambda: p.explain(views), max(5, repeats // 3))
    return pred, expl, throughput(p, batch, p.size)


def _time_here(weights: Path, repeats: int) -> tuple[float, float]:
    """Median ms of one prediction and of a pass of 8 scenes, with the code on ``sys.path``."""
    p = Predictor(weights)
    rng = np.random.default_rng(0)
    scene = [[rng.integers(0, 256, (p.size, p.size), dtype=np.uint8) for _ in range(6)]
             for _ in range(9)]
    return (median_ms(lambda: p.predict(scene[0], beam=3, n_best=3), repeats),
            median_ms(lambda: p.predict_many(scene[1:], beam=3, n_best=3), max(4, repeats // 4)))


def beside_trees(trees: list[Path], weights: Path, threads: int, repeats: int, rounds: int
                 ) -> dict[Path, list[tuple[float, float]]]:
    """Per tree (this one first), each round's median ms of one prediction and of a pass of 8."""
    out: dict[Path, list[tuple[float, float]]] = {t: [] for t in trees}
    for _ in range(rounds):
        for tree in trees:
            run = subprocess.run([sys.executable, __file__, "--child", "--threads", str(threads),
                                  "--weights", str(weights.resolve()), "--repeats", str(repeats)],
                                 env=dict(os.environ, BENCH_TREE=str(tree)), cwd=tree,
                                 capture_output=True, text=True, check=True)
            one, many = map(float, run.stdout.split())
            out[tree].append((one, many))
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--weights", type=Path, default=DEFAULT_WEIGHTS)
    ap.add_argument("--repeats", type=int, default=30)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--fovea", type=int, default=0, help="also time a model with this fovea")
    ap.add_argument("--context-size", type=int, default=0, help="its context size (with --fovea)")
    ap.add_argument("trees", nargs="*", type=Path,
                    help="other checkouts whose predictor to time beside this one's")
    ap.add_argument("--rounds", type=int, default=3, help="turns of the trees (with OTHER_TREE)")
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    if args.child:  # one tree's figures, for beside_trees
        print(*_time_here(args.weights, args.repeats))
        return 0
    rng = np.random.default_rng(0)
    with tempfile.TemporaryDirectory() as tmp:
        ours = predictor_for(GraspNetConfig(), args.weights, Path(tmp))
        S = ours.size
        views = [rng.integers(0, 256, (S, S), dtype=np.uint8) for _ in range(6)]
        peak = matmul_peak()
        pred, expl, tput = timings(ours, views, args.repeats, args.batch)
        flops, by_op = flops_of(lambda: ours.predict(views, beam=3, n_best=3))
        net = ours.net  # the same prediction on the plain eval model, in alternating rounds

        def on(model):
            def run():
                ours.net = model
                ours.predict(views, beam=3, n_best=3)
            return run
        side = interleaved_ms({"copy": on(net), "plain": on(ours.model)},
                              max(5, args.repeats // 2))
        ours.net = net
        copy_ms, plain = side["copy"], side["plain"]
        ours.mirror = False
        one_pred, one_expl, one_tput = timings(ours, views, args.repeats, args.batch)
        ours.mirror = True
        if args.fovea:
            fov = predictor_for(GraspNetConfig(fovea=args.fovea, context_size=args.context_size),
                                None, Path(tmp) / "fovea")
            fov_pred, fov_expl, fov_tput = timings(fov, views, args.repeats, args.batch)
        vgg = predictor_for(GraspNetConfig(backbone="vgg16_bn", image_size=224), None, Path(tmp),
                            mirror=False)
        big = [rng.integers(0, 256, (224, 224), dtype=np.uint8) for _ in range(6)]
        vgg_ms = median_ms(lambda: vgg.predict(big, beam=3, n_best=3), max(3, args.repeats // 10),
                           warmup=1)
    source = str(args.weights) if args.weights.exists() else "random init (no weights yet)"
    params = sum(p.numel() for p in ours.model.parameters())
    print(f"threads: {torch.get_num_threads()}   model: {source}   parameters: "
          f"{params / 1e6:.2f} M   load average: {os.getloadavg()[0]:.2f}")
    print(f"predict  (6 views, {S} px, beam 3): {pred:8.1f} ms median  (target <= 12: "
          f"{'met' if pred <= 12 else 'NOT met'})")
    print(f"  in alternating rounds: inference copy {copy_ms:.1f} ms, plain eval model "
          f"{plain:.1f} ms; the copy is {plain / copy_ms:.2f} x "
          "as fast")
    ops = ", ".join(f"{k.split('.')[-1]} {v / 1e6:.0f}" for k, v in by_op.items())
    print(f"  {flops / 1e9:.3f} GFLOP a prediction (MFLOP: {ops}): {flops / pred / 1e6:.1f} "
          f"GFLOP/s, {flops / pred / 1e6 / peak:.0%} of the matmul peak ({peak:.1f} GFLOP/s, "
          f"2048^2 float32 on {torch.get_num_threads()} threads)")
    print(f"  at that peak the FLOPs alone take {flops / peak / 1e6:.1f} ms: 12 ms needs "
          f"{flops / 12e6 / peak:.0%} of the peak")
    print(f"explain  (Grad-CAM, 6 views):        {expl:8.1f} ms median  (target <= 150)")
    print(f"throughput (batch {args.batch}, greedy):        {tput:8.1f} scenes/s")
    print(f"one pass (--no-mirror): predict {one_pred:.1f} ms, explain {one_expl:.1f} ms, "
          f"throughput {one_tput:.1f} scenes/s (mirror averaging costs {pred / one_pred:.2f} x)")
    print(f"VGG16-BN 224 px predict (thesis scale): {vgg_ms:8.1f} ms median")
    print(f"speed-up over the thesis scale:       {vgg_ms / pred:8.1f} x  (target >= 10)")
    if args.fovea:
        print(f"fovea {args.fovea} px, context {args.context_size or S} px (random init):")
        print(f"  predict {fov_pred:8.1f} ms ({fov_pred / pred:.2f} x the model above), "
              f"explain {fov_expl:8.1f} ms ({fov_expl / expl:.2f} x), "
              f"throughput {fov_tput:8.1f} scenes/s ({fov_tput / tput:.2f} x)")
    if args.trees:
        if not args.weights.exists():
            print("other trees: need the shipped weights (--weights) to time them alike")
            return 1
        here = ROOT
        side = beside_trees([here, *[t.resolve() for t in args.trees]], args.weights,
                            args.threads, args.repeats, args.rounds)
        print(f"beside other trees ({args.rounds} rounds, least median; predict / a pass of 8):")
        base = min(r[0] for r in side[here]), min(r[1] for r in side[here])
        for tree, rows in side.items():
            one, many = min(r[0] for r in rows), min(r[1] for r in rows)
            print(f"  {str(tree):40s} {one:6.1f} ms ({one / base[0]:.2f} x)  "
                  f"{many:6.1f} ms ({many / base[1]:.2f} x)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
