"""Training throughput on two cores: one process with two threads against two one-thread processes
(``torchrun --nproc_per_node=2``) that all-reduce gradients every step (DistributedDataParallel)
or step alone and average their parameters every K steps (``--local-sgd K``), side by side in one
run.

    python benchmarks/bench_parallel.py [--steps 40] [--repeats 2] [--local-sgd 8 32]

Each mode times the project's one optimizer-step path (``training.loop.train_one_epoch``) of the
shipped model (``--fovea 24 --context-size 32 --resize-first``) with the shipped command's
augmentation (its random view counts make the processes' steps uneven, as in training) on random
6-view scenes at 128 px, a batch of 32 a process, after a warm-up; a process's figure is the scenes
all processes trained on per second. Prints scenes/s and the ratio to the one-process row.
Validation and data generation are not timed.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))


def worker(steps: int, repeats: int, local_sgd: int, threads: int) -> None:
    import torch
    from bench_train import SHIPPED_AUG, random_scenes
    from torch.nn.parallel import DistributedDataParallel as DDP

    from grasp_demo.model import GraspNet, GraspNetConfig
    from grasp_demo.training.loop import TrainState, init_distributed, train_one_epoch

    d = init_distributed("cpu")
    torch.set_num_threads(threads)
    torch.manual_seed(0)
    net = GraspNet(GraspNetConfig(fovea=24, context_size=32, resize_first=True))
    net = net.to(memory_format=torch.channels_last)
    model = DDP(net) if d.world > 1 and not local_sgd else net
    opt = torch.optim.AdamW(net.parameters(), lr=1e-3)
    scenes = random_scenes(64 * (steps + 3) * d.world)

    def timed(n: int, epoch: int) -> float:
        state = TrainState(total_steps=n, epoch=epoch)
        t = time.perf_counter()
        train_one_epoch(model, opt, scenes, state, batch_size=32, lr=1e-3, augment=SHIPPED_AUG,
                        d=d, on_step=lambda s, _loss: s.step >= n, average_every=local_sgd)
        return time.perf_counter() - t

    timed(3, 0)  # warm-up
    for r in range(repeats):
        t = timed(steps, r + 1)
        if d.main:
            print(f"RESULT {steps * 32 * d.world / t:.2f}", flush=True)


def run_mode(procs: int, local_sgd: int, steps: int, repeats: int) -> list[float]:
    args = [str(Path(__file__).resolve()), "--worker", "--steps", str(steps), "--repeats",
            str(repeats), "--worker-local-sgd", str(local_sgd), "--threads", str(2 // procs)]
    env = dict(os.environ, OMP_NUM_THREADS=str(2 // procs))
    cmd = [sys.executable, *args] if procs == 1 else [
        sys.executable, "-m", "torch.distributed.run", "--standalone",
        f"--nproc_per_node={procs}", *args]
    out = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=ROOT, check=True)
    return [float(line.split()[1]) for line in out.stdout.splitlines()
            if line.startswith("RESULT")]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=40, help="timed steps a repeat (default 40)")
    p.add_argument("--repeats", type=int, default=2, help="timed repeats a mode (default 2)")
    p.add_argument("--local-sgd", type=int, nargs="*", default=[8, 32], metavar="K",
                   help="averaging periods to time (default 8 32)")
    p.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--worker-local-sgd", type=int, default=0, help=argparse.SUPPRESS)
    p.add_argument("--threads", type=int, default=2, help=argparse.SUPPRESS)
    a = p.parse_args()
    if a.worker:
        worker(a.steps, a.repeats, a.worker_local_sgd, a.threads)
        return
    modes = [("1 process, 2 threads", 1, 0), ("2 processes, DDP (all-reduce every step)", 2, 0)]
    modes += [(f"2 processes, local SGD (average every {k} steps)", 2, k) for k in a.local_sgd]
    base = None
    print(f"| mode | scenes/s ({a.repeats} repeats of {a.steps} steps) | ratio |")
    print("| --- | --- | --- |")
    for name, procs, k in modes:
        rates = run_mode(procs, k, a.steps, a.repeats)
        best = max(rates)
        base = base or best
        print(f"| {name} | {', '.join(f'{r:.1f}' for r in rates)} | x{best / base:.2f} |",
              flush=True)


if __name__ == "__main__":
    main()
