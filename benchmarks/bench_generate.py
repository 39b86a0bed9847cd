"""Scenes per second of the GraspWorld generator (6 views, 128 px), in memory and to disk.

    python benchmarks/bench_generate.py [--n 1500]

Prints one line per setup and the ratio to the target of 200 scenes/s to disk on 2 cores. The
last row writes as the generator did before 2026-12-22 (the parent process encoding every PNG at
zlib level 6), for the ratio.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from grasp_demo.data import dataset_io  # noqa: E402
from grasp_demo.data.generate import generate, generate_dataset  # noqa: E402
from grasp_demo.world.sampler import SamplerOptions  # noqa: E402

TARGET = 200.0


def rate(fn, n: int) -> float:
    t0 = time.perf_counter()
    fn()
    return n / (time.perf_counter() - t0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=1500,
                    help="scenes per measurement (enough to amortise the workers' start-up)")
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--views", type=int, default=6)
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
        level, dataset_io.PNG_LEVEL = dataset_io.PNG_LEVEL, 6
        try:  # arrays to the parent, which encodes them: the writer before 2026-12-22
            r = rate(lambda: dataset_io.write_dataset(
                f"{tmp}/old", generate(args.n, 0, args.views, args.size, opts, 2, False)), args.n)
        finally:
            dataset_io.PNG_LEVEL = level
        rows.append(("to disk, the parent encoding (level 6)", r))
    print(f"GraspWorld generator: {args.views} views, {args.size} px, balanced, jitter, "
          f"{args.n} scenes per row")
    for name, r in rows:
        print(f"  {name:40s} {r:7.1f} scenes/s   ({r / TARGET:.2f}x the target of {TARGET:.0f})")


if __name__ == "__main__":
    main()
