"""Retraining from the app: one background job at a time, its state kept in SQLite.

The job fine-tunes a copy of the active model on the saved corrections and pairs old and new
answers scene by scene on a fixed regression set and on the held-out corrections, through the
training package's one entry point, ``training.retrain.run``. That runs in a subprocess with one
thread (``isolate``), so predictions keep the other core and a cancelled job is terminated. The
job registers the new weights as a version with its evidence and a recommendation; only a
promotion changes the active model. A job whose server died is marked failed when the next server
starts, so a page reload always shows the truth.
"""

from __future__ import annotations

import hashlib
import json
import math
import multiprocessing
import os
import socket
import threading
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

from ..tethered import tethered_process
from ..training.fine_tune import FineTuneOptions
from ..training.regression import REGRESSION_N, Likelier, Paired, Scores, write_scores
from ..training.retrain import RetrainSpec, child_main, run, warm_main
from . import corrections, events
from .images import common_size
from .promotion import decide
from .store import Store, StoreError
from .versions import Registry

OWNER = f"{socket.gethostname()}:{os.getpid()}:{time.time():.0f}"
LIVE = ("queued", "running", "cancelling")
STALE_S = 120.0  # a running job with no heartbeat for this long is dead


class Cancelled(Exception):
    """An admin cancelled the job."""


@dataclass
class RetrainParams:
    """What a retraining job does: the fine-tune recipe (its defaults are the recipe's) and how
    the corrections are split and judged."""

    tune: FineTuneOptions = field(default_factory=FineTuneOptions)
    holdout_every: int = 5         # every k-th correction is held out for evaluation
    accepted_only: bool = False    # train only on corrections a reviewer accepted
    regression_n: int = REGRESSION_N

    @classmethod
    def of_form(cls, epochs=None, n_generated=None, lr=None, accepted_only=False,
                regression_n: int = REGRESSION_N, **tune) -> "RetrainParams":
        """The admin form's fields; a blank field keeps the recipe's default."""
        given = {"epochs": epochs, "n_replay": n_generated, "lr": lr, **tune}
        opts = replace(FineTuneOptions(), **{k: v for k, v in given.items()
                                             if v not in (None, "")})
        return cls(tune=opts, accepted_only=bool(accepted_only), regression_n=int(regression_n))

    def check(self) -> "RetrainParams":
        self.tune.check()
        if self.holdout_every < 2 or self.regression_n < 1:
            raise ValueError("holdout_every >= 2 and regression_n >= 1 are required")
        return self


def fingerprint(parent: int, params: RetrainParams, items) -> str:
    """What makes two jobs the same: parent, settings and the corrections with their labels."""
    body = json.dumps([parent, asdict(params), [(i, " ".join(t)) for _, t, i in items]],
                      sort_keys=True, default=str)
    return hashlib.sha256(body.encode()).hexdigest()


def _clean(obj):
    """JSON-safe: NaN/inf become None."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _clean(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_clean(v) for v in obj]
    return obj


def job_row(store: Store, job_id: int | None = None) -> dict | None:
    """A job (the latest when no id) as a dict with parsed JSON fields, or None."""
    sql, params = ("SELECT * FROM jobs WHERE id = ?", (int(job_id),)) if job_id else (
        "SELECT * FROM jobs ORDER BY id DESC LIMIT 1", ())
    found = store.query(sql, params)
    if not found:
        return None
    d = dict(found[0])
    for k in ("params", "progress", "result"):
        d[k] = json.loads(d[k])
    return d


def recover(store: Store) -> list[int]:
    """Mark jobs left running by a dead server as failed; returns their ids."""
    now, dead = time.time(), []
    with store.transaction() as con:
        for r in con.execute("SELECT id, owner, heartbeat FROM jobs WHERE state IN (?, ?, ?)",
                             LIVE).fetchall():
            if r["owner"] != OWNER or (r["heartbeat"] or 0) < now - STALE_S:
                con.execute("UPDATE jobs SET state = 'failed', finished = ?, message = ? "
                            "WHERE id = ?", (now, "the server stopped while this job ran "
                                             "(killed or restarted); the active model was not "
                                             "changed", r["id"]))
                dead.append(int(r["id"]))
    return dead


def _update(store: Store, job_id: int, **fields) -> str:
    """Write some job fields plus a heartbeat; returns the job's state (to see cancellation)."""
    sets = ", ".join(f"{k} = ?" for k in fields) + (", " if fields else "") + "heartbeat = ?"
    vals = [json.dumps(_clean(v)) if isinstance(v, dict) else v for v in fields.values()]
    with store.transaction() as con:
        con.execute(f"UPDATE jobs SET {sets} WHERE id = ?", (*vals, time.time(), job_id))
        return con.execute("SELECT state FROM jobs WHERE id = ?", (job_id,)).fetchone()["state"]


def _discard(path: Path | None) -> None:
    """Remove a job's unregistered weights file, if it got as far as writing one."""
    if path is not None:
        path.unlink(missing_ok=True)


class Retrainer:
    """Starts, runs and cancels retraining jobs for one app.

    ``isolate``: run the work in a subprocess of one thread (the app's default); False runs it
    in the job's thread, which tests use to reach inside it.
    """

    def __init__(self, store: Store, registry: Registry, isolate: bool = True) -> None:
        self.store, self.registry, self.isolate = store, registry, isolate
        self._thread: threading.Thread | None = None
        recover(store)  # every job not of this server is dead now, so its files can go
        registry.clean_leftovers()

    def warm_up(self, regression_n: int = REGRESSION_N):
        """Build the regression set and score the active version on it now, in a one-thread,
        low-priority subprocess, so the first job does not spend half a minute on it; a job
        that starts before it finishes waits for it. Returns the process (None when jobs run
        in their thread: tests build what they need)."""
        if not self.isolate:
            return None
        active = self.registry.active_id()
        proc = tethered_process(warm_main, name="retrain-warm-up", daemon=True,
                                args=(str(self.registry.get(active).path), active,
                                      str(self.registry.shipped),
                                      str(self.store.data_dir / "scores"), int(regression_n)))
        proc.start()
        return proc

    def start(self, user: str, params: RetrainParams, again: bool = False) -> int:
        """Queue a job and start its thread; refuses while another job is live, and (unless
        ``again``) when a finished job already did exactly this."""
        params.check()
        items = corrections.training_items(self.store, params.accepted_only)
        if len(items) < 2:
            which = "accepted " if params.accepted_only else ""
            raise StoreError(f"retraining needs at least 2 {which}corrections; there are "
                             f"{len(items)}. Save (or accept) more corrections first")
        parent = self.registry.active_id()
        fp = fingerprint(parent, params, items)
        with self.store.transaction() as con:
            live = con.execute("SELECT id FROM jobs WHERE state IN (?, ?, ?)", LIVE).fetchone()
            if live is not None:
                raise StoreError(f"retraining job {live['id']} is still running; wait for it to "
                                 "finish (or cancel it) before starting another")
            if not again:
                for r in con.execute("SELECT id, params, result FROM jobs WHERE state = "
                                     "'succeeded' ORDER BY id DESC").fetchall():
                    if json.loads(r["params"]).get("fingerprint") == fp:
                        vid = json.loads(r["result"]).get("version")
                        raise StoreError(
                            f"job {r['id']} already trained version {vid} from the same model, "
                            "settings and corrections; the same job would give the same model. "
                            "Tick 'run again anyway' to start it all the same")
            cur = con.execute("INSERT INTO jobs (created, started_by, state, params, owner, "
                              "heartbeat) VALUES (?, ?, 'queued', ?, ?, ?)",
                              (time.time(), user,
                               json.dumps({**asdict(params), "fingerprint": fp, "parent": parent},
                                          default=str), OWNER, time.time()))
            job_id = int(cur.lastrowid)
            events.log(con, user, "retrain started", job=job_id, parent=parent,
                       tune=asdict(params.tune), accepted_only=params.accepted_only,
                       records=[i for *_, i in items])
        self._thread = threading.Thread(target=self._run, args=(job_id, parent, params, items),
                                        name=f"retrain-{job_id}", daemon=True)
        self._thread.start()
        return job_id

    def cancel(self, job_id: int) -> None:
        with self.store.transaction() as con:
            con.execute("UPDATE jobs SET state = 'cancelling' WHERE id = ? AND state IN (?, ?)",
                        (int(job_id), "queued", "running"))

    def join(self, timeout: float | None = None) -> None:
        if self._thread is not None:
            self._thread.join(timeout)

    # ------------------------------------------------------------------ the job itself

    def _run(self, job_id: int, parent: int, params: RetrainParams, items) -> None:
        out: Path | None = None
        try:
            _update(self.store, job_id, state="running", message="preparing data")
            _, out = self.registry.new_path()  # removed below unless the job succeeds
            result = self._train(job_id, parent, params, items, out)
            _update(self.store, job_id, state="succeeded", finished=time.time(), result=result,
                    message=f"new model registered as version {result['version']}: "
                            f"{result['decision']['reason']}")
            self._logged(job_id, "succeeded", version=result["version"])
        except Cancelled:
            _discard(out)  # before the final state: whoever sees it finished sees it clean
            _update(self.store, job_id, state="cancelled", finished=time.time(),
                    message="cancelled by an admin; the active model was not changed")
            self._logged(job_id, "cancelled")
        except Exception as exc:  # report any failure in the UI; the active model is untouched
            _discard(out)
            _update(self.store, job_id, state="failed", finished=time.time(),
                    message=f"{type(exc).__name__}: {exc}; the active model was not changed")
            self._logged(job_id, "failed", error=f"{type(exc).__name__}: {exc}")

    def _logged(self, job_id: int, outcome: str, **detail) -> None:
        """The event of a job's end; a log that cannot be written does not change the job."""
        job = job_row(self.store, job_id) or {}
        try:
            events.add(self.store, job.get("started_by", "?"), "retrain finished", job=job_id,
                       outcome=outcome, **detail)
        except StoreError:
            pass

    def _on_progress(self, job_id: int, params: RetrainParams):
        """Progress from the work (steps, then the evaluation) into the job row; raises
        Cancelled once an admin asked to stop."""
        last, history, first = [0.0], [], []  # first: (time, step) of the first report

        def callback(info: dict) -> None:
            if info.get("phase") == "evaluating":
                state = _update(self.store, job_id, message="scoring old and new model")
            elif time.time() - last[0] >= 0.5 or info["step"] == info["total"]:
                last[0] = now = time.time()
                first[:] = first or [now, int(info["step"])]
                history.append([int(info["step"]), info["loss"]])  # for the page's loss plot
                state = _update(self.store, job_id, message="training", progress={
                    "step": int(info["step"]), "total": info["total"], "loss": info["loss"],
                    "epochs": params.tune.epochs,
                    "epoch": min(params.tune.epochs, int(info["progress"] * params.tune.epochs)
                                 + 1), "history": history[-400:], "since": first, "at": now})
            else:
                return
            if state == "cancelling":
                raise Cancelled()
        return callback

    def _work(self, job_id: int, spec: RetrainSpec, params: RetrainParams) -> dict:
        """``training.retrain.run``, here or in a one-thread subprocess fed through a pipe."""
        progress = self._on_progress(job_id, params)
        if not self.isolate:
            return run(spec, progress)
        here, there = multiprocessing.Pipe(duplex=False)
        proc = tethered_process(child_main, args=(spec,), live=(there,), daemon=True,
                                name=f"retrain-{job_id}")
        proc.start()
        there.close()
        try:
            while True:
                if not here.poll(0.5):
                    if _update(self.store, job_id) == "cancelling":  # heartbeat
                        raise Cancelled()
                    if not proc.is_alive() and not here.poll(0):
                        raise RuntimeError(f"the retraining process ended (exit code "
                                           f"{proc.exitcode}) without a result")
                    continue
                try:
                    kind, body = here.recv()
                except EOFError:
                    raise RuntimeError(f"the retraining process ended (exit code "
                                       f"{proc.exitcode}) without a result") from None
                if kind == "progress":
                    progress(body)
                elif kind == "done":
                    return body
                else:
                    raise RuntimeError(body)
        finally:
            if proc.is_alive():
                proc.terminate()
            proc.join(10)
            here.close()

    def _train(self, job_id: int, parent: int, params: RetrainParams, items, out: Path) -> dict:
        """Fine-tune and score, then register the new weights with their evidence."""
        held = [it for i, it in enumerate(items) if i % params.holdout_every == 1]
        train = [it for i, it in enumerate(items) if i % params.holdout_every != 1]
        spec = RetrainSpec(source=str(self.registry.get(parent).path), parent=parent,
                           shipped=str(self.registry.shipped), out=str(out),
                           cache_dir=str(self.store.data_dir / "scores"),
                           train=[(common_size(g), toks) for g, toks, _ in train],
                           held=[(common_size(g), toks) for g, toks, _ in held],
                           options=params.tune, regression_n=params.regression_n,
                           threads=1 if self.isolate else max(1, torch_threads()))
        _update(self.store, job_id, message="training", progress={
            "epoch": 1, "epochs": params.tune.epochs, "step": 0, "total": None, "loss": None})
        r = self._work(job_id, spec, params)
        pairs = {k: Paired(**v) for k, v in r["pairs"].items()}
        likelier = Likelier(**r["likelier"]) if r.get("likelier") else None
        decision = decide(pairs["regression"], pairs.get("corrections"), likelier)
        comparison = {k: asdict(v) for k, v in pairs.items()}
        metrics = {k: {"old": {"valid_rate": v.old_valid}, "new": {"valid_rate": v.new_valid},
                       "n": v.n} for k, v in pairs.items()}
        recipe = {"corrections_train": [i for *_, i in train],
                  "corrections_heldout": [i for *_, i in held], "regression": r["regression_key"],
                  "tune": asdict(params.tune), "accepted_only": params.accepted_only}
        vid = self.registry.register(Path(r["path"]), parent=parent, data=recipe,
                                     metrics={**metrics, "comparison": comparison,
                                              "likelier": r.get("likelier"),
                                              "decision": decision.to_dict()},
                                     note=f"retrained by job {job_id}")
        if r.get("new_regression"):  # scored on every scene: no need to score it again
            write_scores(self.store.data_dir / "scores", vid, r["regression_key"],
                         Scores(**r["new_regression"]))
        return {"version": vid, "parent": parent, "metrics": metrics, "comparison": comparison,
                "likelier": r.get("likelier"), "decision": decision.to_dict(),
                "steps": r.get("steps"), "elapsed_s": r.get("elapsed_s")}


def torch_threads() -> int:
    import torch
    return torch.get_num_threads()
