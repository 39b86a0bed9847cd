"""Scenes per second of the GraspWorld generator (6 views, 128 px), in memory and to disk.

    python benchmarks/bench_generate.py [--n 1500] [--rounds 3 OTHER_TREE ...]

Prints one line per setup and the ratio to the target of 200 scenes/s to disk on 2 cores. The
last rows write as the generator did before 2026-12-24 (the workers encoding with Pillow at zlib
level 1, each with OpenBLAS's own threads), for the ratio, and the encoders' time a scene alone.
With other checkouts of the repository, each tree (this one first) then writes the same data set
to disk with 2 workers in its own process, the trees taking turns for ``--rounds`` rounds so that
a drifting machine's speed falls on all alike.
"""

from __future__ import annotations

import argparse
import io
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from PIL import Image

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from grasp_demo.data import dataset_io  # noqa: E402
from grasp_demo.data.generate import (  # noqa: E402
    CHUNK,
    _mp_context,
    _worker_init,
    generate,
    generate_dataset,
    make_scene,
)
from grasp_demo.data.png import encode_gray  # noqa: E402
from grasp_demo.world.sampler import SamplerOptions  # noqa: E402

TARGET = 200.0
ROOT = Path(__file__).resolve().parent.parent
# A tree's to-disk rate, in its own process (the tree's code, this script's measurement).
CHILD = """
import sys, tempfile, time
sys.path.insert(0, sys.argv[1])
from grasp_demo.data.generate import generate_dataset
from grasp_demo.world.sampler import SamplerOptions
n, views, size = map(int, sys.argv[2:5])
opts = SamplerOptions(balanced=True, jitter=True)
with tempfile.TemporaryDirectory() as tmp:
    generate_dataset(f"{tmp}/warm", 32, 99, views, size, opts, workers=2, progress=False)
    t0 = time.perf_counter()
    generate_dataset(f"{tmp}/ds", n, 0, views, size, opts, workers=2, progress=False)
    print(n / (time.perf_counter() - t0))
"""


def rate(fn, n: int) -> float:
    t0 = time.perf_counter()
    fn()
    return n / (time.perf_counter() - t0)


def pillow_views(views: np.ndarray) -> dataset_io.PngViews:
    """The views as the writer before 2026-12-24 encoded them: Pillow, zlib level 1."""
    out = []
    for view in views:
        buf = io.BytesIO()
        Image.fromarray(view).save(buf, format="PNG", compress_level=1)
        out.append(buf.getvalue())
    return dataset_io.PngViews(tuple(views.shape), tuple(out))


def _pillow_job(args: tuple) -> tuple:
    n_views, size, opts, index = args
    record, views = make_scene(0, index, n_views, size, opts)
    return record, pillow_views(views)


def write_before(out: str, n: int, n_views: int, size: int, opts: SamplerOptions) -> None:
    """To disk as before 2026-12-24: the same pool, chunks and writer, Pillow in the workers,
    and no limit on their BLAS threads."""
    with _mp_context().Pool(2, initializer=_worker_init, initargs=(None,)) as pool:
        jobs = ((n_views, size, opts, i) for i in range(n))
        dataset_io.write_dataset(out, pool.imap(_pillow_job, jobs,
                                                chunksize=max(1, min(CHUNK, n // 16))))


def encoder_ms(n_views: int, size: int, opts: SamplerOptions, n: int = 60) -> dict[str, float]:
    """ms a scene to encode its views: this encoder, and Pillow at level 1, on the same scenes."""
    scenes = [make_scene(0, i, n_views, size, opts)[1] for i in range(n)]
    out = {}
    for name, fn in (("this encoder", lambda v: [encode_gray(x) for x in v]),
                     ("Pillow, level 1", pillow_views)):
        t0 = time.perf_counter()
        for views in scenes:
            fn(views)
        out[name] = (time.perf_counter() - t0) * 1000 / n
    return out


def beside(trees: list[str], rounds: int, n: int, views: int, size: int) -> None:
    """Scenes/s to disk of each tree, taking turns; the best of each and its ratio to this one."""
    rates: dict[str, list[float]] = {t: [] for t in trees}
    for _ in range(rounds):
        for tree in trees:
            out = subprocess.run([sys.executable, "-c", CHILD, tree, str(n), str(views),
                                  str(size)], cwd=tree, capture_output=True, text=True,
                                 check=True, env=dict(os.environ, PYTHONPATH=""))
            rates[tree].append(float(out.stdout))
    print(f"to disk, 2 workers, {n} scenes, the trees taking turns for {rounds} rounds (best):")
    here = max(rates[trees[0]])
    for tree, rs in rates.items():
        print(f"  {tree:40s} {max(rs):7.1f} scenes/s ({', '.join(f'{r:.1f}' for r in rs)}); "
              f"this tree {here / max(rs):.2f}x")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("trees", nargs="*", help="other checkouts to time beside this one")
    ap.add_argument("--n", type=int, default=1500,
                    help="scenes per measurement (enough to amortise the workers' start-up)")
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--views", type=int, default=6)
    ap.add_argument("--rounds", type=int, default=3, help="turns of each tree, with OTHER_TREE")
    args = ap.parse_args()
    opts = SamplerOptions(balanced=True, jitter=True)
    list(generate(8, seed=99, n_views=args.views, size=args.size, options=opts, workers=2,
                  progress=False))  # warm the worker start-up path once
    rows = []
    for workers in (1, 2):
        r = rate(lambda w=workers: list(generate(args.n, 0, args.views, args.size, opts, w, False)),
                 args.n)
        rows.append((f"in memory, {workers} worker(s)", r))
    with tempfile.TemporaryDirectory() as tmp:
        r = rate(lambda: generate_dataset(f"{tmp}/ds", args.n, 0, args.views, args.size, opts,
                                          workers=2, progress=False), args.n)
        rows.append(("to disk (PNG + manifest), 2 workers", r))
        r = rate(lambda: write_before(f"{tmp}/old", args.n, args.views, args.size, opts), args.n)
        rows.append(("to disk, as before 2026-12-24", r))
    print(f"GraspWorld generator: {args.views} views, {args.size} px, balanced, jitter, "
          f"{args.n} scenes per row")
    for name, r in rows:
        print(f"  {name:40s} {r:7.1f} scenes/s   ({r / TARGET:.2f}x the target of {TARGET:.0f})")
    print(f"  to disk against before: {rows[2][1] / rows[3][1]:.2f}x")
    enc = encoder_ms(args.views, args.size, opts)
    print("  encoding a scene's views, one core: "
          + ", ".join(f"{k} {v:.2f} ms" for k, v in enc.items())
          + f" ({enc['Pillow, level 1'] / enc['this encoder']:.1f}x)")
    if args.trees:
        beside([str(ROOT)] + [str(Path(t).resolve()) for t in args.trees], args.rounds, args.n,
               args.views, args.size)


if __name__ == "__main__":
    main()
