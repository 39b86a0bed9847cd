"""The whole learning loop, played by annotators against the running app through gradio_client.

    python benchmarks/bench_loop.py [--families F,G] [--facets K] [--n 100] [--n-test 300]

1. Builds a domain shift the shipped training never saw (default: the opt-in shape families with
   arms, holes and thin parts that the weights were not trained on; ``--families``,
   ``--facets``, ``--hard-appearance`` pick others).
2. Starts ``app.py`` on a free loopback port with a throw-away data folder.
3. For each of N scenes of the shift: ``/predict`` on its views, then ``/save_correction`` of its
   true label bound to that prediction (``prediction_id``), as an annotator would.
4. Starts ``/retrain`` with the form's defaults (the app's recipe) and polls ``/retrain_status``;
   meanwhile times ``/predict`` against its idle latency.
5. Scores the parent and the new version, scene by scene (beam 3, mirror averaging, as the app
   answers), on held-out scenes of the shift and on the README's iid test set (training families,
   seed 10001), with the exact sign test.

Prints the table and a JSON line; exit status 1 when a target is missed. Targets (issue 29): gain
>= +0.05 on the shift; iid loss <= 0.005 and not significant; retraining <= 120 s on 2 cores;
predictions during the job within twice their idle latency.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import sqlite3
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ["GRADIO_ANALYTICS_ENABLED"] = "False"
os.environ["HF_HUB_OFFLINE"] = "1"
REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from grasp_demo.checkpoint import DEFAULT_WEIGHTS, load_checkpoint  # noqa: E402
from grasp_demo.data.generate import generate, generate_dataset  # noqa: E402
from grasp_demo.data.scenes import scene_set_of  # noqa: E402
from grasp_demo.metrics import paired_counts  # noqa: E402
from grasp_demo.model.batch import SceneSet  # noqa: E402
from grasp_demo.training.fine_tune import FineTuneOptions  # noqa: E402
from grasp_demo.training.regression import scores_of  # noqa: E402
from grasp_demo.world.sampler import SamplerOptions  # noqa: E402
from grasp_demo.world.shapes import FAMILIES, OPT_IN  # noqa: E402

TARGETS = {"gain": 0.05, "loss": 0.005, "retrain_s": 120.0, "latency_ratio": 2.0}


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def trained_families(parent) -> tuple[str, ...]:
    """The families a checkpoint was trained on (its recipe's; all default ones if unsaid)."""
    return tuple(parent.data_recipe.get("families") or FAMILIES)


def _shift(args, trained: tuple[str, ...]) -> SamplerOptions:
    families = (tuple(args.families.split(",")) if args.families
                else tuple(f for f in OPT_IN if f not in trained))
    return SamplerOptions(balanced=True, margins=True, jitter=True, families=families,
                          facets=args.facets, hard_appearance=args.hard_appearance)


def _start_app(data: Path, port: int, weights: Path) -> subprocess.Popen:
    proc = subprocess.Popen([sys.executable, str(REPO / "app.py"), "--data-dir", str(data),
                             "--port", str(port), "--weights", str(weights)], cwd=REPO,
                            stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)
    import httpx
    end = time.time() + 120
    while time.time() < end:
        if proc.poll() is not None:
            raise SystemExit(f"the app exited: {proc.stderr.read()[-2000:]}")
        try:
            if httpx.get(f"http://127.0.0.1:{port}/", timeout=2).status_code == 200:
                return proc
        except httpx.HTTPError:
            time.sleep(0.5)
    proc.kill()
    raise SystemExit("the app did not answer within 120 s")


def _predict(client, files) -> tuple[list, float]:
    t0 = time.perf_counter()
    out = client.predict(files, 3, 3, api_name="/predict")
    return out, (time.perf_counter() - t0) * 1000


def annotate(client, folder: Path, annotator: str = "bench") -> list[float]:
    """Predict each scene, then save its true label bound to that prediction; returns the
    prediction round trips (ms)."""
    from gradio_client import handle_file
    times = []
    for line in (folder / "manifest.jsonl").read_text().splitlines():
        rec = json.loads(line)
        files = [handle_file(str(folder / v)) for v in rec["views"]]
        out, ms = _predict(client, files)
        times.append(ms)
        predicted, pid = out[5], out[-1]  # the answer as the editor shows it; prediction_id
        client.predict(files, predicted, " ".join(rec["label"]), annotator, "", None, None, pid,
                       api_name="/save_correction")
    return times


def retrain(client, probe) -> tuple[dict, float, list[float]]:
    """Start a job with the form's defaults; poll it, timing predictions while it runs."""
    t = FineTuneOptions()
    t0 = time.time()
    client.predict("bench", t.epochs, t.n_replay, False, t.lr, False, api_name="/retrain")
    during = []
    while True:
        _, ms = _predict(client, probe)
        during.append(ms)
        status = client.predict(api_name="/retrain_status")
        job = status[3]
        if job.get("state") not in ("queued", "running", "cancelling"):
            return job, time.time() - t0, during
        time.sleep(0.5)


def _pair(old: list[bool], new: list[bool]) -> dict:
    c = paired_counts(old, new)
    return {"n": len(old), "old": sum(old) / len(old), "new": sum(new) / len(new),
            "only_old": c["only_a"], "only_new": c["only_b"], "p": c["sign_p"]}


def score(old, child: Path, sets: dict) -> dict:
    """Parent model ``old`` against the child checkpoint, scene by scene on each set."""
    new = load_checkpoint(child).model
    return {name: _pair(scores_of(old, s).right, scores_of(new, s).right)
            for name, s in sets.items()}


def _warmed_up(data: Path, since: float, timeout: float = 600.0) -> float:
    """Seconds from ``since`` until the app's warm-up has scored version 1 on its regression
    set (``Retrainer.warm_up``), so the idle latency is timed on an idle app."""
    while time.time() < since + timeout:
        done = list((data / "scores").glob("v1_regression_*.json"))
        if done:
            return done[0].stat().st_mtime - since
        time.sleep(1.0)
    raise RuntimeError(f"the app's warm-up did not finish in {timeout:.0f} s")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--families", help="the shift's shape families (default: the opt-in "
                    "families the weights were not trained on)")
    ap.add_argument("--facets", type=int, default=0, help="renderer variant (0: off)")
    ap.add_argument("--hard-appearance", action="store_true")
    ap.add_argument("--n", type=int, default=100, help="corrections saved (default 100)")
    ap.add_argument("--n-test", type=int, default=300, help="held-out scenes of the shift")
    ap.add_argument("--n-iid", type=int, default=2000, help="iid test scenes (README's set)")
    ap.add_argument("--seed", type=int, default=50_001, help="corrections; test set: seed + 1")
    ap.add_argument("--weights", type=Path, default=DEFAULT_WEIGHTS)
    ap.add_argument("--json", type=Path, help="append the result as a JSON line to this file")
    args = ap.parse_args(argv)
    import torch
    torch.set_num_threads(2)
    from gradio_client import Client, handle_file

    with tempfile.TemporaryDirectory(prefix="bench_loop_") as tmp:
        tmp = Path(tmp)
        parent = load_checkpoint(args.weights)
        trained = trained_families(parent)
        shift = _shift(args, trained)
        generate_dataset(tmp / "corrections", args.n, args.seed, options=shift, workers=2,
                         progress=False)
        port = _port()
        started = time.time()
        proc = _start_app(tmp / "data", port, args.weights)
        try:
            client = Client(f"http://127.0.0.1:{port}/", verbose=False, ssl_verify=False)
            probe = [handle_file(str(p)) for p in
                     sorted((REPO / "examples" / "edge").rglob("*.png"))]
            t0 = time.time()
            annotate(client, tmp / "corrections")
            annotate_s = time.time() - t0
            warm_s = _warmed_up(tmp / "data", started)
            idle = [_predict(client, probe)[1] for _ in range(8)][3:]
            job, retrain_s, during = retrain(client, probe)
        finally:
            proc.terminate()
            proc.wait(30)
        if job.get("state") != "succeeded":
            print(f"the retraining job ended {job.get('state')}: {job.get('message')}")
            return 1
        vid = job["result"]["version"]
        with sqlite3.connect(tmp / "data" / "grasp_app.sqlite3") as con:
            child = Path(con.execute("SELECT path FROM versions WHERE id = ?",
                                     (vid,)).fetchone()[0])
        size = parent.config.image_size
        iid = SamplerOptions(balanced=True, margins=True, jitter=True, families=trained)
        sets = {"shift (held out)": _scenes(args.n_test, args.seed + 1, shift, size),
                "iid (seed 10001)": _scenes(args.n_iid, 10001, iid, size)}
        res = score(parent.model, child, sets)
    shift_r, iid_r = res["shift (held out)"], res["iid (seed 10001)"]
    # rounded: the rates are counts over n, and 0.971 - 0.966 is not 0.005 in floats
    gain = round(shift_r["new"] - shift_r["old"], 9)
    loss = round(iid_r["old"] - iid_r["new"], 9)
    ratio = statistics.median(during) / statistics.median(idle)
    checks = {"gain": gain >= TARGETS["gain"],
              "loss": loss <= TARGETS["loss"] and not (iid_r["only_old"] > iid_r["only_new"]
                                                       and iid_r["p"] < 0.05),
              "retrain_s": job["result"].get("elapsed_s") is not None
              and retrain_s <= TARGETS["retrain_s"],
              "latency_ratio": ratio <= TARGETS["latency_ratio"]}
    print(f"shift: families {','.join(shift.families)}"
          + (f", facets {args.facets}" if args.facets else "")
          + (", hard appearance" if args.hard_appearance else ""))
    print(f"{'set':<18} {'n':>5} {'old':>6} {'new':>6} {'only old':>9} {'only new':>9} {'p':>8}")
    for name, r in res.items():
        print(f"{name:<18} {r['n']:>5} {r['old']:>6.3f} {r['new']:>6.3f} {r['only_old']:>9} "
              f"{r['only_new']:>9} {r['p']:>8.3g}")
    print(f"gain on the shift {gain:+.3f} (target >= +{TARGETS['gain']}): "
          f"{'met' if checks['gain'] else 'MISSED'}")
    print(f"loss on iid {loss:+.4f} (target <= {TARGETS['loss']}, not significant): "
          f"{'met' if checks['loss'] else 'MISSED'}")
    print(f"retraining {retrain_s:.0f} s from Start to registered (target <= "
          f"{TARGETS['retrain_s']:.0f} s): {'met' if checks['retrain_s'] else 'MISSED'}")
    print(f"/predict median {statistics.median(idle):.0f} ms idle, "
          f"{statistics.median(during):.0f} ms during the job ({ratio:.2f}x; target <= "
          f"{TARGETS['latency_ratio']}x): {'met' if checks['latency_ratio'] else 'MISSED'}")
    print(f"annotating {args.n} scenes (predict + save) took {annotate_s:.0f} s; the app's "
          f"warm-up (regression set built and scored) ended {warm_s:.0f} s after its start")
    print(f"the app recommended: {job['result']['decision']['reason']}")
    out = {"date": time.strftime("%Y-%m-%d"), "shift": vars(args) | {"weights": str(args.weights),
                                                                     "json": None},
           "sets": res, "gain": gain, "loss": loss, "retrain_s": retrain_s, "warm_up_s": warm_s,
           "predict_ms_idle": statistics.median(idle),
           "predict_ms_during": statistics.median(during), "app": job["result"],
           "checks": checks}
    print(json.dumps(out, default=str))
    if args.json:
        with args.json.open("a") as f:
            f.write(json.dumps(out, default=str) + "\n")
    return 0 if all(checks.values()) else 1


def _scenes(n: int, seed: int, options: SamplerOptions, size: int) -> SceneSet:
    items = generate(n, seed, size=size, options=options, workers=2, progress=False)
    return scene_set_of(items, size)


if __name__ == "__main__":
    sys.exit(main())
