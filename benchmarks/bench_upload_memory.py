"""Peak memory of the running app under decompression-bomb uploads (issue 31, item 2).

    python benchmarks/bench_upload_memory.py [--weights weights/grasp_net.pt] [--side 6300]

Starts ``app.py`` as a subprocess on a throw-away data folder, warms it up with one ``/predict``
of the six example views, then for each case resets the kernel's peak-RSS mark of the server
(``/proc/<pid>/clear_refs``) and reports how far its peak (``VmHWM``) rose above the resident
memory before the request, and the request's wall time:

- ``/predict`` of twelve all-zero 16-bit PNGs of side x side pixels (77 KB each at 6300);
- four concurrent ``/save_correction`` calls of those twelve views;
- ``/predict`` of the six example views, for reference.

Target: the first case raises peak RSS by at most 300 MB (or is refused within a second).
Linux only (``/proc``).
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import threading
import time
import urllib.request
from pathlib import Path

os.environ["GRADIO_ANALYTICS_ENABLED"] = "False"
os.environ["HF_HUB_OFFLINE"] = "1"

REPO = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(REPO), str(REPO / "tests")]
TARGET_MB = 300.0


def _mb(pid: int, key: str) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith(key + ":"):
            return int(line.split()[1]) / 1024.0
    raise KeyError(key)


def _weights(path: Path, tmp: Path) -> tuple[Path, str]:
    if path.is_file():
        return path, f"shipped weights {path}"
    import torch

    from grasp_demo.checkpoint import save_checkpoint
    from grasp_demo.model import GraspNet, GraspNetConfig
    torch.manual_seed(0)
    out = save_checkpoint(tmp / "random_compact.pt", GraspNet(GraspNetConfig()))
    return out, "NO shipped weights: a random model of the default config"


def _serve(weights: Path, data: Path) -> tuple[subprocess.Popen, str]:
    import socket
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    env = dict(os.environ, PYTHONPATH=str(REPO), OMP_NUM_THREADS="1")
    proc = subprocess.Popen([sys.executable, str(REPO / "app.py"), "--port", str(port),
                             "--data-dir", str(data), "--weights", str(weights)], cwd=REPO,
                            env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    url = f"http://127.0.0.1:{port}/"
    for _ in range(600):
        try:
            urllib.request.urlopen(url, timeout=2)
            return proc, url
        except OSError:
            time.sleep(0.3)
    proc.kill()
    raise SystemExit("the app did not start")


def _measure(pid: int, work) -> tuple[float, float, str]:
    """(peak rise MB, seconds, outcome) of ``work()`` in the server ``pid``."""
    Path(f"/proc/{pid}/clear_refs").write_text("5")
    before = _mb(pid, "VmRSS")
    t0 = time.perf_counter()
    try:
        work()
        outcome = "answered"
    except Exception as exc:  # a refusal: report its message
        outcome = f"refused: {str(exc)[:80]}"
    return _mb(pid, "VmHWM") - before, time.perf_counter() - t0, outcome


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--weights", default=str(REPO / "weights" / "grasp_net.pt"))
    p.add_argument("--side", type=int, default=6300)
    args = p.parse_args()
    from app_support import EXAMPLE_VIEWS
    from gradio_client import Client, handle_file
    from png_support import zero_16bit_views

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        weights, what = _weights(Path(args.weights), tmp)
        bombs = zero_16bit_views(tmp / "bombs", side=args.side)
        proc, url = _serve(weights, tmp / "data")
        try:
            client = Client(url, verbose=False)
            files = lambda paths: [handle_file(x) for x in paths]  # noqa: E731
            client.predict(files(EXAMPLE_VIEWS), 3, 3, api_name="/predict")

            def saves() -> None:
                errors = []

                def one(k: int) -> None:
                    try:
                        Client(url, verbose=False).predict(
                            files(bombs), "reach:top fail", "reach:top close:power",
                            f"ann{k}", "", 1, api_name="/save_correction")
                    except Exception as exc:
                        errors.append(exc)
                threads = [threading.Thread(target=one, args=(k,)) for k in range(4)]
                for t in threads:
                    t.start()
                for t in threads:
                    t.join()
                if errors:
                    raise errors[0]
            cases = [
                (f"/predict, 12 zero 16-bit PNGs of {args.side}^2",
                 lambda: client.predict(files(bombs), 3, 3, api_name="/predict")),
                ("4 concurrent /save_correction of them", saves),
                ("/predict, the 6 example views",
                 lambda: client.predict(files(EXAMPLE_VIEWS), 3, 3, api_name="/predict"))]
            print(f"model: {what}; server pid {proc.pid}; each bomb "
                  f"{Path(bombs[0]).stat().st_size / 1024:.0f} KB")
            print("| case | peak RSS rise | wall time | outcome |\n| --- | --- | --- | --- |")
            for name, work in cases:
                rise, secs, outcome = _measure(proc.pid, work)
                print(f"| {name} | {rise:.0f} MB | {secs:.1f} s | {outcome} |")
            print(f"target: the first row <= {TARGET_MB:.0f} MB (or refused within 1 s)")
        finally:
            proc.terminate()
            proc.wait(30)


if __name__ == "__main__":
    main()
