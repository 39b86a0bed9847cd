"""Milliseconds per scene of ``make_scene`` on one core (6 views, 128 px, balanced, jitter),
for this tree and, side by side, for other checkouts of the repository.

    OMP_NUM_THREADS=1 python benchmarks/bench_render.py [--n 300] [--rounds 3] [OTHER_TREE ...]

Each tree runs in its own process, the trees taking turns for ``--rounds`` rounds, so that a
shared machine's drift falls on all of them alike; the least time of each tree is reported.
Then each other tree's views of the same scenes are compared with this tree's, pixel by pixel.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent


def _time_here(n: int, size: int, views: int, save: str | None) -> float:
    sys.path.insert(0, os.environ["BENCH_TREE"])
    from grasp_demo.data.generate import make_scene
    from grasp_demo.world.sampler import SamplerOptions
    opts = SamplerOptions(balanced=True, jitter=True)
    for i in range(5):  # warm the caches (imports, pixel grids)
        make_scene(1, i, views, size, opts)
    out = []
    t0 = time.perf_counter()
    for i in range(n):
        out.append(make_scene(0, i, views, size, opts)[1])
    ms = (time.perf_counter() - t0) / n * 1000
    if save:
        np.save(save, np.stack(out))
    return ms


def compare(here: np.ndarray, other: np.ndarray) -> str:
    """How the other tree's views differ from this tree's: pixels, levels and scenes."""
    diff = np.abs(here.astype(np.int16) - other.astype(np.int16))
    scenes = int(diff.reshape(len(diff), -1).any(axis=1).sum())
    return (f"{int((diff > 0).sum())} of {diff.size} pixels differ ({(diff > 0).mean():.1e}), "
            f"{int((diff > 2).sum())} by more than 2 levels, at most {int(diff.max())}; "
            f"in {scenes} of {len(diff)} scenes")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("trees", nargs="*", help="other checkouts to time beside this one")
    ap.add_argument("--n", type=int, default=300)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--views", type=int, default=6)
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--save", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        print(_time_here(args.n, args.size, args.views, args.save))
        return
    trees = [str(ROOT)] + [str(Path(t).resolve()) for t in args.trees]
    times: dict[str, list[float]] = {t: [] for t in trees}
    with tempfile.TemporaryDirectory() as tmp:
        saved = {t: f"{tmp}/{k}.npy" for k, t in enumerate(trees)}
        for r in range(args.rounds):
            for tree in trees:
                env = dict(os.environ, BENCH_TREE=tree, OMP_NUM_THREADS="1")
                cmd = [sys.executable, __file__, "--child", "--n", str(args.n), "--size",
                       str(args.size), "--views", str(args.views)]
                if r == 0 and len(trees) > 1:
                    cmd += ["--save", saved[tree]]
                out = subprocess.run(cmd, env=env, cwd=tree, capture_output=True, text=True,
                                     check=True)
                times[tree].append(float(out.stdout))
        print(f"make_scene, {args.views} views, {args.size} px, balanced, jitter, {args.n} "
              f"scenes, least of {args.rounds} rounds")
        here = min(times[trees[0]])
        for tree, ts in times.items():
            print(f"  {tree:40s} {min(ts):6.2f} ms/scene  ({', '.join(f'{t:.2f}' for t in ts)})"
                  f"; this tree {here / min(ts):.2f}x the time")
        for tree in trees[1:]:
            print(f"  views of {tree}: "
                  f"{compare(np.load(saved[trees[0]]), np.load(saved[tree]))}")


if __name__ == "__main__":
    main()
