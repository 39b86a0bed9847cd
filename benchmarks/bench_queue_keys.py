"""A scripted annotator works through a correction session with the keyboard only, in Chromium.

    python benchmarks/bench_queue_keys.py [--n 30] [--views 6] [--size 128] [--viewport 1280x800]

The app runs in-process with the shipped weights and a throw-away data folder; a generated
dataset (labels known) is imported as a session. For each item the annotator presses Alt+N,
waits until the item and its answer are in (Save armed), sets the true strategy with Alt+1..7 and
saves with Alt+S, then waits for the progress line to count it. It reports seconds per corrected
item (median, mean, 90th percentile) and checks every record: bound to the prediction made on its
own views, saved with that item's views, corrected to that item's label. Exit status 1 when the
median exceeds the target (issue 30: <= 1.0 s) or any record mismatches. Needs Debian's chromium.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import statistics
import sys
import tempfile
import time
from pathlib import Path

os.environ["GRADIO_ANALYTICS_ENABLED"] = "False"
os.environ["HF_HUB_OFFLINE"] = "1"
REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from grasp_demo.spec import STRATEGIES, strategy_name  # noqa: E402

TARGET_S = 1.0
CHROMIUM = "/usr/bin/chromium"
ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
        "--disable-background-networking", "--disable-component-update", "--disable-sync"]
KEYS = {name: str(k) for k, name in enumerate(STRATEGIES, start=1)}


def _field(page, elem_id: str):
    return page.locator(f"#{elem_id} textarea, #{elem_id} input").first


_VALUE = "(id) => (document.querySelector(`#${id} textarea, #${id} input`) || {}).value || ''"
READY = f"""([shown]) => {{ const value = {_VALUE};
  const line = value("progress"), save = document.querySelector("#save-btn");
  const m = line.match(/scene (\\S+?)[;.]/);
  return m && m[1] !== shown && save && !save.disabled; }}"""
HAS = f"([id, text]) => ({_VALUE})(id) === text"
COUNTED = f"""([n]) => {{ const value = {_VALUE}; const line = value("progress");
  return line.startsWith(`${{n}} of `) && line.includes("Saved"); }}"""


def _wait(page, js: str, arg, timeout_ms: int) -> None:
    """Wait for a condition on the page, checked every 20 ms (a person sees a change at once;
    Playwright's expect() polls with growing pauses, which would add up to a second)."""
    page.wait_for_function(js, arg=arg, polling=20, timeout=timeout_ms)


def annotate(page, labels: dict[str, list[str]], n: int, timeout_ms: int = 20_000
             ) -> list[float]:
    """Correct ``n`` queue items with the keyboard (the Work queue tab open, a session chosen);
    ``labels`` maps scene ids to their true sequences. Returns seconds per item, from Alt+N to
    the saved item counted in the progress line."""
    times, shown = [], None
    for _ in range(n):
        t0 = time.perf_counter()
        page.keyboard.press("Alt+n")
        _wait(page, READY, [shown], timeout_ms)  # the next item and its answer, Save armed
        line = _field(page, "progress").input_value()
        found = re.search(r"(\d+) of (\d+) done\. .*?scene (\S+?)[;.]", line)
        if found is None:
            raise AssertionError(f"no item in the progress line: {line!r}")
        done, shown = int(found.group(1)), found.group(3)
        label = labels[shown]
        page.keyboard.press(f"Alt+{KEYS[strategy_name(label)]}")
        _wait(page, HAS, ["corrected", " ".join(label)], timeout_ms)
        page.keyboard.press("Alt+s")
        _wait(page, COUNTED, [done + 1], timeout_ms)
        times.append(time.perf_counter() - t0)
    return times


def mismatches(ctx, labels: dict[str, list[str]]) -> list[str]:
    """Records whose answer is not the one predicted on their own views, or whose views or
    label are not their queue item's; empty when every record is right."""
    from grasp_demo.app import corrections as C
    from grasp_demo.app import predictions as P
    from grasp_demo.app.store import StoreError

    bad = []
    for r in ctx.store.query("SELECT c.*, i.views AS item_views, i.scene_id FROM corrections c "
                             "LEFT JOIN session_items i ON i.id = c.session_item ORDER BY c.id"):
        shas = C.view_shas(ctx.store, r["id"])
        try:
            rec = P.lookup(ctx.store, r["prediction_id"] or "")
        except StoreError:
            bad.append(f"record {r['id']}: no prediction id")
            continue
        if rec.views != shas or rec.sequence != r["predicted"].split():
            bad.append(f"record {r['id']}: its answer was predicted on other views")
        if r["item_views"] is None or json.loads(r["item_views"]) != shas:
            bad.append(f"record {r['id']}: not its queue item's views")
        elif r["corrected"].split() != labels[r["scene_id"]]:
            bad.append(f"record {r['id']}: corrected to another item's label")
    return bad


def run(args) -> dict:
    from playwright.sync_api import sync_playwright

    from grasp_demo.app import admin as A
    from grasp_demo.checkpoint import DEFAULT_WEIGHTS
    from grasp_demo.data.dataset_io import read_manifest
    from grasp_demo.data.generate import generate_dataset
    from grasp_demo.world.sampler import SamplerOptions
    sys.path.insert(0, str(REPO / "tests"))
    from app_support import launch

    tmp = Path(tempfile.mkdtemp(prefix="bench-queue-"))
    generate_dataset(tmp / "scenes", args.n, seed=7, n_views=args.views, size=args.size,
                     options=SamplerOptions(balanced=True), workers=1, progress=False)
    labels = {r.id: list(r.label) for r in read_manifest(tmp / "scenes")}
    url, demo = launch("bench", tmp / "data", Path(DEFAULT_WEIGHTS))
    ctx = demo.grasp_ctx
    sid = A.import_session(ctx, None, "admin", str(tmp / "scenes"), "bench")["id"]
    width, height = (int(x) for x in args.viewport.split("x"))
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=ARGS)
        try:
            page = browser.new_page(viewport={"width": width, "height": height})
            page.goto(f"{url}app?tab=queue")
            _field(page, "annotator").fill("bench")
            page.locator("#session input").first.click()
            page.get_by_role("option", name=f"{sid}: bench (0 of {args.n} done)").click()
            times = annotate(page, labels, args.n)
        finally:
            browser.close()
    bad = mismatches(ctx, labels)
    demo.close()
    return {"items": len(times), "median_s": statistics.median(times),
            "mean_s": statistics.fmean(times),
            "p90_s": sorted(times)[max(0, int(0.9 * len(times)) - 1)],
            "first_s": times[0], "mismatched_records": len(bad), "problems": bad[:5],
            "target_s": TARGET_S, "load_avg_1m": os.getloadavg()[0], "cpus": os.cpu_count()}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--n", type=int, default=30, help="items to correct (default 30)")
    ap.add_argument("--views", type=int, default=6, help="views a scene (default 6)")
    ap.add_argument("--size", type=int, default=128, help="view side in px (default 128)")
    ap.add_argument("--viewport", default="1280x800", help="browser size (default 1280x800)")
    out = run(ap.parse_args(argv))
    print(f"{out['items']} items: median {out['median_s']:.2f} s, mean {out['mean_s']:.2f} s, "
          f"p90 {out['p90_s']:.2f} s per corrected item (target <= {TARGET_S} s); "
          f"{out['mismatched_records']} mismatched records; load {out['load_avg_1m']:.1f} on "
          f"{out['cpus']} CPUs")
    print(json.dumps(out))
    return 0 if out["median_s"] <= TARGET_S and not out["mismatched_records"] else 1


if __name__ == "__main__":
    sys.exit(main())
