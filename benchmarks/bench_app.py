"""Round-trip time of the app's ``predict`` through gradio_client (6 views) and page load time.

    python benchmarks/bench_app.py [--n 20] [--weights weights/grasp_net.pt]

Starts the app in-process on a free port with a throw-away data folder. Uses the shipped weights
when they exist; otherwise a randomly initialised model of the shipped *config* (same compute, so
the timing holds; the answers are meaningless) and says so. Page load is measured in Debian's
Chromium when Playwright and ``/usr/bin/chromium`` are available (first load, then warm loads).
Target of issue 4: predict median <= 300 ms.
"""

from __future__ import annotations

import argparse
import os
import socket
import statistics
import sys
import tempfile
import time
from pathlib import Path

os.environ["GRADIO_ANALYTICS_ENABLED"] = "False"
os.environ["HF_HUB_OFFLINE"] = "1"

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
TARGET_MS = 300.0


def _weights(path: Path, tmp: Path) -> tuple[Path, str]:
    if path.is_file():
        return path, f"shipped weights {path}"
    import torch

    from grasp_demo.checkpoint import save_checkpoint
    from grasp_demo.model import GraspNet, GraspNetConfig
    torch.manual_seed(0)
    out = save_checkpoint(tmp / "random_compact.pt", GraspNet(GraspNetConfig()))
    return out, "NO shipped weights: a random model of the default (compact, 128 px) config"


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _timed(fn, n: int, warm: int = 3) -> tuple[list[float], object]:
    for _ in range(warm):  # warm-up: first calls build caches and allocator pools
        out = fn()
    times = []
    for _ in range(n):
        t0 = time.perf_counter()
        out = fn()
        times.append((time.perf_counter() - t0) * 1000)
    return times, out


def bench_predict(url: str, n: int, views: list[str]) -> dict[str, list[float]]:
    """Round trips of ``/predict`` (the answer: sequence, probabilities, alternatives, baseline)
    with the default client (uploads 6 files; the answer has no files to download), with
    ``ssl_verify=False`` (plain http to localhost has no TLS; the flag only stops gradio_client
    from building a new TLS context, CA bundle and all, for every single request: ~30 ms each),
    the server's own handler time, ``/predict`` followed by ``/visualize`` (everything the page
    shows after Predict: the answer, then the pseudo-colour, saliency and share pictures), and an
    endpoint without files (the queue's floor)."""
    from gradio_client import Client, handle_file
    res: dict[str, list[float]] = {}
    for label, kw in (("default client", {}), ("ssl_verify=False", {"ssl_verify": False})):
        client = Client(url, verbose=False, **kw)
        files = [handle_file(p) for p in views]
        handler: list[float] = []

        def call():
            out = client.predict(files, 3, 3, api_name="/predict")
            handler.append(out[0]["total_ms"])
            return out
        res[label], _ = _timed(call, n)
        res[f"server handler ({label})"] = handler[3:]

        def page_work():
            out = client.predict(files, 3, 3, api_name="/predict")
            return client.predict(files, out[5], api_name="/visualize")
        res[f"/predict then /visualize ({label})"], _ = _timed(page_work, n)
    client = Client(url, verbose=False)
    res["no-file endpoint (list_corrections)"], _ = _timed(
        lambda: client.predict("", "", "", "", api_name="/list_corrections"), n)
    return res


def bench_page(url: str, n: int = 5) -> list[float] | None:
    chromium = "/usr/bin/chromium"
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        return None
    if not os.path.exists(chromium):
        return None
    args = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
            "--disable-background-networking", "--disable-component-update", "--disable-sync"]
    times = []
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=chromium, args=args)
        for _ in range(n):
            page = browser.new_page(viewport={"width": 1280, "height": 900})
            t0 = time.perf_counter()
            page.goto(url)
            page.wait_for_selector("#predict-btn")
            page.wait_for_selector("#corrections")
            times.append((time.perf_counter() - t0) * 1000)
            page.close()
        browser.close()
    return times


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=20, help="timed predict calls (default 20)")
    ap.add_argument("--weights", default=str(REPO / "weights" / "grasp_net.pt"))
    args = ap.parse_args()
    import torch

    import app
    from grasp_demo.app import launch_kwargs
    views = sorted(str(p) for p in (REPO / "examples" / "top" / "s000000").glob("*.png"))
    with tempfile.TemporaryDirectory() as tmp:
        weights, what = _weights(Path(args.weights), Path(tmp))
        demo = app.build_demo(Path(tmp) / "data", weights=weights)
        _, url, _ = demo.queue().launch(server_name="127.0.0.1", server_port=_port(),
                                        prevent_thread_lock=True, quiet=True,
                                        **launch_kwargs(demo))
        try:
            print(f"model: {what}; torch threads: {torch.get_num_threads()}; "
                  f"cpus: {os.cpu_count()}")
            for label, t in bench_predict(url, args.n, views).items():
                med = statistics.median(t)
                verdict = "" if label not in ("default client", "ssl_verify=False") else \
                    f" (target <= {TARGET_MS:.0f} ms: {'met' if med <= TARGET_MS else 'NOT met'})"
                print(f"predict, {len(views)} views, beam 3 - {label}: median {med:.0f} ms, "
                      f"p90 {sorted(t)[int(0.9 * (len(t) - 1))]:.0f} ms, min {min(t):.0f} ms, "
                      f"n={len(t)}{verdict}")
            pages = bench_page(url)
            if pages is None:
                print("page load: skipped (playwright or /usr/bin/chromium missing)")
            else:
                print(f"page load in chromium (until the page's controls exist): first "
                      f"{pages[0]:.0f} ms, median of the rest {statistics.median(pages[1:]):.0f}"
                      " ms")
        finally:
            demo.close()


if __name__ == "__main__":
    main()
