"""Round trips of a prediction (6 views): the HTTP API via httpx beside gradio_client; page load.

    python benchmarks/bench_app.py [--n 20] [--clients 8] [--threads 2]
                                   [--weights weights/grasp_net.pt]
    python benchmarks/bench_app.py --beside OTHER_TREE [--rounds 16]   # page loads only

Starts the app as users do (``python app.py``, its own process, ``--threads`` torch threads) on
a free port with a throw-away data folder; the clients run in this process, on the same machine.
Uses the shipped weights when they exist; otherwise a randomly initialised model of the shipped
*config* (same compute, so the timing holds; the answers are meaningless) and says so. Measures,
in one run: ``POST /api/v1/predict`` through one keep-alive ``httpx.Client``, then ``/predict``
through ``gradio_client``; predictions/s with ``--clients`` concurrent clients of each kind (the
API batches concurrent requests into one forward pass); the CPU an idle server uses, beside a
Gradio page of two buttons with Gradio's own queue settings; and page load in Debian's Chromium when
Playwright and ``/usr/bin/chromium`` are available (first load, then warm loads), each in a new
browser context and on a return visit (the same context again, its cache warm), of three pages:
the front page (``/``: until its controls exist, and until a click on an example shows its
answer), the workbench (``/app``: until its controls exist, and until a click on Predict is
answered: its script is live and the queue answers), and the floor, a Gradio page of two
buttons alone (Predict writes a line), served and timed as the workbench is.
Targets: API median <= 50 ms and >= 30 predictions/s under 8 clients (issue 33); gradio_client
median <= 300 ms (issue 4); the front page's load <= 1.0 s (issue 33). ``--beside OTHER_TREE``
times only the workbench's load, of this app and of another checkout's (its own ``app.py``,
same weights; a checkout from before the front page has its workbench at ``/``), in
alternating rounds, so that a drift of the machine hits both alike, and also until a deep link
(``?example=edge``) shows its answer's steps.
"""

from __future__ import annotations

import argparse
import os
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

os.environ["GRADIO_ANALYTICS_ENABLED"] = "False"
os.environ["HF_HUB_OFFLINE"] = "1"

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
TARGET_MS = 300.0      # gradio_client round trip (issue 4)
API_TARGET_MS = 50.0   # httpx round trip of POST /api/v1/predict (issue 33)
API_TARGET_RATE = 30.0  # predictions/s under 8 concurrent API clients (issue 33)
PAGE_TARGET_MS = 1000.0  # the front page's load until its controls exist (issue 33)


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

        def call(client=client, files=files, handler=handler):
            out = client.predict(files, 3, 3, api_name="/predict")
            handler.append(out[0]["total_ms"])
            return out
        res[label], _ = _timed(call, n)
        res[f"server handler ({label})"] = handler[3:]

        def page_work(client=client, files=files):
            out = client.predict(files, 3, 3, api_name="/predict")
            return client.predict(files, out[5], api_name="/visualize")
        res[f"/predict then /visualize ({label})"], _ = _timed(page_work, n)
    client = Client(url, verbose=False)
    res["no-file endpoint (list_corrections)"], _ = _timed(
        lambda: client.predict("", "", "", "", api_name="/list_corrections"), n)
    return res


def bench_api(url: str, n: int, views: list[str]) -> dict[str, list[float]]:
    """Round trips of ``POST /api/v1/predict`` through one keep-alive ``httpx.Client`` (the views
    read once; each call uploads them again), and the server's own time for each (``ms``)."""
    import httpx
    files = [("views", (Path(p).name, Path(p).read_bytes(), "image/png")) for p in views]
    server: list[float] = []
    with httpx.Client(base_url=url, timeout=60) as c:
        def call():
            r = c.post("/api/v1/predict", files=files, data={"beam": "3", "n_best": "3"})
            r.raise_for_status()
            server.append(r.json()["ms"])
        times, _ = _timed(call, n)
    return {"httpx, POST /api/v1/predict": times, "server time (API)": server[3:]}


def concurrent_rate(call_factory, clients: int, per_client: int) -> float:
    """Predictions/s of ``clients`` threads, each making its client (``call_factory()``, a
    function that predicts once) and calling it ``per_client`` times after one warm-up call."""
    import threading
    calls = [call_factory() for _ in range(clients)]
    for call in calls:
        call()
    start = threading.Barrier(clients + 1)
    errors: list[BaseException] = []

    def run(call):
        start.wait()
        try:
            for _ in range(per_client):
                call()
        except BaseException as exc:  # noqa: BLE001 - reported below
            errors.append(exc)
    threads = [threading.Thread(target=run, args=(c,)) for c in calls]
    for t in threads:
        t.start()
    start.wait()
    t0 = time.perf_counter()
    for t in threads:
        t.join()
    if errors:
        raise errors[0]
    return clients * per_client / (time.perf_counter() - t0)


def bench_concurrent(url: str, views: list[str], clients: int, per_client: int
                     ) -> dict[str, float]:
    """Predictions/s with ``clients`` concurrent clients: of the API, and of gradio_client."""
    import httpx
    from gradio_client import Client, handle_file
    files = [("views", (Path(p).name, Path(p).read_bytes(), "image/png")) for p in views]

    def api_client():
        c = httpx.Client(base_url=url, timeout=120)
        return lambda: c.post("/api/v1/predict", files=files).raise_for_status()

    def gradio_client():
        c = Client(url, verbose=False, ssl_verify=False)
        handles = [handle_file(p) for p in views]
        return lambda: c.predict(handles, 3, 3, api_name="/predict")
    return {"httpx API": concurrent_rate(api_client, clients, per_client),
            "gradio_client (ssl_verify=False)": concurrent_rate(gradio_client, clients,
                                                                max(2, per_client // 8))}


def start_app(data_dir: Path, weights: Path, threads: int,
              tree: Path = REPO) -> tuple[str, subprocess.Popen]:
    """``python app.py`` of checkout ``tree`` on a free port, as users start it but without the
    retraining's warm-up (which would share the cores with what is timed); returns (url,
    process) when the page answers."""
    import httpx
    port = _port()
    env = dict(os.environ, OMP_NUM_THREADS=str(threads))
    proc = subprocess.Popen([sys.executable, str(tree / "app.py"), "--port", str(port),
                             "--data-dir", str(data_dir), "--weights", str(weights),
                             "--no-warm-up"],
                            cwd=tree, env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE)
    url = f"http://127.0.0.1:{port}/"
    deadline = time.monotonic() + 180
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"app.py exited: {proc.stderr.read().decode()[-2000:]}")
        try:
            if httpx.get(url, timeout=5).status_code == 200:
                return url, proc
        except httpx.HTTPError:
            pass
        time.sleep(0.5)
    proc.kill()
    raise RuntimeError("app.py did not answer within 180 s")


# The smallest Gradio page with the two controls the page load waits for: Gradio's own floor.
FLOOR_PAGE = """
import sys, gradio as gr
with gr.Blocks() as demo:
    out = gr.Markdown(elem_id="headline")
    gr.Button("Predict", elem_id="predict-btn").click(lambda: "Predict failed: no views", None, out)
    gr.Button("Save", elem_id="save-btn")
demo.launch(server_name="127.0.0.1", server_port=int(sys.argv[1]))
"""
ANSWERED = ("() => { const h = document.querySelector('#headline');"
            " return h !== null && h.innerText.includes('no views'); }")
LINKED_ANSWER = ("() => { const s = document.querySelector('#steps');"
                 " return s !== null && s.innerText.includes('<eos>'); }")


def start_floor_page() -> tuple[str, subprocess.Popen]:
    import httpx
    port = _port()
    proc = subprocess.Popen([sys.executable, "-c", FLOOR_PAGE, str(port)], cwd=REPO,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    url = f"http://127.0.0.1:{port}/"
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and proc.poll() is None:
        try:
            if httpx.get(url, timeout=5).status_code == 200:
                return url, proc
        except httpx.HTTPError:
            time.sleep(0.5)
    proc.kill()
    raise RuntimeError("the floor page did not answer within 120 s")


def cpu_ticks(pid: int) -> int:
    """CPU a process has used (utime + stime, fields 14 and 15 of /proc/<pid>/stat), in
    ``os.sysconf("SC_CLK_TCK")`` ticks a second."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return int(fields[11]) + int(fields[12])


def idle_cpu(pids: list[int], seconds: float = 10.0) -> list[float]:
    """Share of one core (%) each process used over the same ``seconds`` of nobody calling it."""
    before = [cpu_ticks(p) for p in pids]
    time.sleep(seconds)
    return [100 * (cpu_ticks(p) - b) / os.sysconf("SC_CLK_TCK") / seconds
            for p, b in zip(pids, before)]


def _line(label: str, t: list[float], target: float | None = None) -> str:
    med = statistics.median(t)
    verdict = "" if target is None else \
        f" (target <= {target:.0f} ms: {'met' if med <= target else 'NOT met'})"
    return (f"predict, 6 views, beam 3 - {label}: median {med:.1f} ms, "
            f"p90 {sorted(t)[int(0.9 * (len(t) - 1))]:.1f} ms, min {min(t):.1f} ms, "
            f"n={len(t)}{verdict}")


CHROMIUM_FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                  "--disable-background-networking", "--disable-component-update",
                  "--disable-sync"]
VIEWPORT = {"width": 1280, "height": 900}


@dataclass
class PageTimes:
    """ms of each load of one page: until the controls exist and until a click on Predict is
    answered (a new browser context: nothing cached), until the controls exist on a return
    visit (the same context again: its cache holds what the first load fetched), and, where
    asked, until a deep link (``?example=edge``) shows its answer's steps; with the server's
    pid, the CPU ms it spent on each first load until the click was answered."""

    controls: list[float] = field(default_factory=list)
    answered: list[float] = field(default_factory=list)
    returned: list[float] = field(default_factory=list)
    linked: list[float] = field(default_factory=list)
    server_cpu: list[float] = field(default_factory=list)  # ms, a first load until answered


@dataclass(frozen=True)
class Kind:
    """A kind of page: where it is on its server, the selectors that must exist before its
    controls count as there, what is clicked then, and the script that says the click's answer
    shows; ``again``: click again until it does (a Gradio page's click does nothing until its
    script is ready)."""

    path: str
    controls: tuple[str, ...]
    click: str
    answered: str
    again: bool = True


# a Gradio page with Predict and Save at "/": the floor, the parts of bench_page_parts.py, and
# the workbench of a checkout from before the front page
GRADIO_AT_ROOT = Kind("", ("#predict-btn", "#save-btn"), "#predict-btn", ANSWERED)
WORKBENCH = Kind("app", GRADIO_AT_ROOT.controls, GRADIO_AT_ROOT.click, ANSWERED)
# the front page (not Gradio's): its controls, then a click on an example until its answer shows
FRONT = Kind("", ("#predict", "#example-top"), "#example-top",
             "() => !document.querySelector('#result').hidden", again=False)


def bench_page(url: str, kind: Kind, n: int = 5) -> PageTimes | None:
    """``bench_pages`` of one page (None without Playwright or Chromium)."""
    out = bench_pages([(url, kind)], n)
    return None if out is None else out[0]


def until_controls(context, url: str, kind: Kind) -> tuple[object, float]:
    """A new page of browser ``context`` loaded from ``url`` until its controls exist; returns
    the page and when its load began (``time.perf_counter``)."""
    page = context.new_page()
    t0 = time.perf_counter()
    page.goto(url + kind.path)
    for selector in kind.controls:
        page.wait_for_selector(selector)
    return page, t0


def bench_pages(pages: list[tuple[str, Kind]], n: int, deep_link: bool = False,
                pids: list[int] | None = None) -> list[PageTimes] | None:
    """``PageTimes`` of several pages (a server's URL and the kind of page) in ``n`` rounds,
    each round loading each page once in a new browser context, then again in that context;
    the deep link (with ``deep_link``) in another new context. ``pids``: the servers'
    processes, one a page."""
    chromium = "/usr/bin/chromium"
    try:
        from playwright.sync_api import TimeoutError as PlaywrightTimeout
        from playwright.sync_api import sync_playwright
    except ImportError:
        return None
    if not os.path.exists(chromium):
        return None
    out = [PageTimes() for _ in pages]
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=chromium, args=CHROMIUM_FLAGS)
        for _ in range(n):
            for k, ((url, kind), times) in enumerate(zip(pages, out)):
                ticks = cpu_ticks(pids[k]) if pids else 0
                context = browser.new_context(viewport=VIEWPORT)
                page, t0 = until_controls(context, url, kind)
                times.controls.append((time.perf_counter() - t0) * 1000)
                while True:
                    page.locator(kind.click).click()
                    try:
                        page.wait_for_function(kind.answered,
                                               timeout=150 if kind.again else 60_000)
                        break
                    except PlaywrightTimeout:
                        continue
                times.answered.append((time.perf_counter() - t0) * 1000)
                if pids:
                    times.server_cpu.append(
                        (cpu_ticks(pids[k]) - ticks) * 1000 / os.sysconf("SC_CLK_TCK"))
                page.close()
                page, t0 = until_controls(context, url, kind)
                times.returned.append((time.perf_counter() - t0) * 1000)
                page.close()
                context.close()
                if deep_link:
                    page = browser.new_page(viewport=VIEWPORT)
                    t0 = time.perf_counter()
                    page.goto(url + kind.path + "?example=edge")
                    page.wait_for_function(LINKED_ANSWER, timeout=60_000)
                    times.linked.append((time.perf_counter() - t0) * 1000)
                    page.close()
        browser.close()
    return out


def workbench_of(url: str) -> Kind:
    """The workbench of a server: at ``/app`` since the front page took ``/``, else at ``/``
    (a checkout from before)."""
    import httpx
    return WORKBENCH if httpx.get(url + WORKBENCH.path, timeout=10).status_code == 200 \
        else GRADIO_AT_ROOT


def beside(other: Path, weights: Path, tmp: Path, threads: int, rounds: int) -> None:
    """Page loads of this app and of checkout ``other``'s, in alternating rounds."""
    apps = [start_app(tmp / "data", weights, threads), start_app(tmp / "other", weights, threads,
                                                                 other)]
    try:
        time.sleep(3)
        pages = bench_pages([(url, workbench_of(url)) for url, _ in apps], rounds + 1,
                            deep_link=True, pids=[proc.pid for _, proc in apps])  # 1: warm-up
    finally:
        for _, proc in apps:
            proc.terminate()
            proc.wait(30)
    if pages is None:
        sys.exit("page load needs playwright and /usr/bin/chromium")
    print(f"workbench page load in chromium, {rounds} alternating rounds (after one), cpus: "
          f"{os.cpu_count()}")
    kinds = (("controls", "until the controls exist"),
             ("answered", "until a click on Predict is answered"),
             ("returned", "on a return visit until the controls exist"),
             ("linked", "until ?example=edge shows its answer"),
             ("server_cpu", "the server's CPU a first load until answered"))
    med = []
    for label, times in (("this checkout", pages[0]), (str(other), pages[1])):
        med.append({k: statistics.median(getattr(times, k)[1:]) for k, _ in kinds})
        print(f"  {label}: " + ", ".join(
            f"{what} {med[-1][k]:.0f} ms ({_quartiles(getattr(times, k)[1:])})"
            for k, what in kinds))
    print("  this checkout against the other: " + ", ".join(
        f"{k} {med[0][k] / med[1][k]:.2f}x" for k, _ in kinds) + " the time")


def _quartiles(t: list[float]) -> str:
    q = statistics.quantiles(t, n=4)
    return f"{q[0]:.0f}-{q[2]:.0f}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=20, help="timed gradio_client calls (default 20; "
                    "the API gets 3 times as many)")
    ap.add_argument("--clients", type=int, default=8, help="concurrent clients (default 8)")
    ap.add_argument("--threads", type=int, default=2, help="the server's torch threads")
    ap.add_argument("--weights", default=str(REPO / "weights" / "grasp_net.pt"))
    ap.add_argument("--beside", metavar="OTHER_TREE", type=Path,
                    help="time only the page load, beside another checkout's app")
    ap.add_argument("--rounds", type=int, default=16, help="page load rounds with --beside")
    args = ap.parse_args()
    views = sorted(str(p) for p in (REPO / "examples" / "top" / "s000000").glob("*.png"))
    with tempfile.TemporaryDirectory() as tmp:
        weights, what = _weights(Path(args.weights), Path(tmp))
        if args.beside:
            print(f"model: {what}")
            return beside(args.beside.resolve(), weights, Path(tmp), args.threads, args.rounds)
        url, proc = start_app(Path(tmp) / "data", weights, args.threads)
        try:
            print(f"model: {what}; server: app.py with {args.threads} torch threads; "
                  f"cpus: {os.cpu_count()}; load average before: {os.getloadavg()[0]:.2f}")
            floor_url, floor = start_floor_page()
            try:
                time.sleep(3)  # both past their start-up
                app_idle, floor_idle = idle_cpu([proc.pid, floor.pid])
            finally:
                floor.terminate()
                floor.wait(30)
            print(f"idle server, share of one core over 10 s: the app {app_idle:.1f} %, "
                  f"a page of two Gradio buttons (Gradio's own queue settings) {floor_idle:.1f} %")
            api = bench_api(url, 3 * args.n, views)
            grad = bench_predict(url, args.n, views)
            api_med = statistics.median(api["httpx, POST /api/v1/predict"])
            for label, t in api.items():
                print(_line(label, t, API_TARGET_MS if label.startswith("httpx") else None))
            for label, t in grad.items():
                target = TARGET_MS if label in ("default client", "ssl_verify=False") else None
                print(_line(f"gradio_client, {label}", t, target))
            for label in ("default client", "ssl_verify=False"):
                print(f"  the API is {statistics.median(grad[label]) / api_med:.1f} x faster "
                      f"than gradio_client ({label})")
            rates = bench_concurrent(url, views, args.clients, per_client=10)
            for label, rate in rates.items():
                verdict = "" if label != "httpx API" else \
                    f" (target >= {API_TARGET_RATE:.0f}: " \
                    f"{'met' if rate >= API_TARGET_RATE else 'NOT met'})"
                print(f"{args.clients} concurrent clients, {label}: {rate:.1f} predictions/s"
                      f"{verdict}")
            ratio = rates["httpx API"] / rates["gradio_client (ssl_verify=False)"]
            print(f"  the API serves {ratio:.1f} x as many predictions/s")
            pages = bench_page(url, FRONT)
            if pages is None:
                print("page load: skipped (playwright or /usr/bin/chromium missing)")
            else:
                workbench = bench_page(url, WORKBENCH)
                floor_url, floor = start_floor_page()
                try:
                    least = bench_page(floor_url, GRADIO_AT_ROOT)
                finally:
                    floor.terminate()
                    floor.wait(30)
                for label, t, click in (
                        ("the front page (/)", pages, "an example's answer shows"),
                        ("the workbench (/app)", workbench, "a click on Predict is answered"),
                        ("a page of two Gradio buttons", least, "a click is answered")):
                    controls = statistics.median(t.controls[1:])
                    verdict = "" if t is not pages else \
                        f" (target <= {PAGE_TARGET_MS:.0f} ms: " \
                        f"{'met' if controls <= PAGE_TARGET_MS else 'NOT met'})"
                    print(f"page load in chromium until the controls exist, {label}: first "
                          f"{t.controls[0]:.0f} ms, median of the rest {controls:.0f} ms"
                          f"{verdict}; until {click}: first {t.answered[0]:.0f} ms, median of "
                          f"the rest {statistics.median(t.answered[1:]):.0f} ms; on a return "
                          f"visit (the browser's cache warm) "
                          f"{statistics.median(t.returned):.0f} ms")
            print(f"load average after: {os.getloadavg()[0]:.2f}")
        finally:
            proc.terminate()
            proc.wait(30)


if __name__ == "__main__":
    main()
