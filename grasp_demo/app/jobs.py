"""Retraining from the app: one background job at a time, its state kept in SQLite.

The job fine-tunes a copy of the active model on the saved corrections mixed with freshly generated
scenes (so it does not forget) with the training code's own entry point, ``trainer.fine_tune``
(``fit`` -> ``train_one_epoch``, the project's one optimizer-step path). It then scores the old and the new model on held-out
generated scenes and held-out corrections and registers the new weights as a version. It never
touches the active model: only a promotion does. A job whose server died is marked failed when the
next server starts, so a page reload always shows the truth.
"""

from __future__ import annotations

import json
import math
import os
import socket
import threading
import time
from dataclasses import asdict, dataclass
from pathlib import Path

from ..checkpoint import load_checkpoint
from ..training.evaluate import evaluate
from ..model.batch import SceneSet
from ..spec import seq_key
from ..training.fine_tune import fine_tune
from . import corrections as C
from .images import common_size
from .store import Store, StoreError
from .versions import Registry

OWNER = f"{socket.gethostname()}:{os.getpid()}:{time.time():.0f}"
LIVE = ("queued", "running", "cancelling")
STALE_S = 120.0  # a running job with no heartbeat for this long is dead


class Cancelled(Exception):
    """An admin cancelled the job."""


@dataclass
class RetrainParams:
    """What a retraining job does; small defaults fit a laptop CPU in about a minute."""

    epochs: int = 2
    batch_size: int = 16
    lr: float = 3e-4
    n_generated: int = 96          # generated scenes mixed in so the model does not forget
    n_eval: int = 48               # held-out generated scenes for the before/after comparison
    holdout_every: int = 5         # every k-th correction is held out for evaluation
    accepted_only: bool = False    # train only on corrections a reviewer accepted
    budget_s: float | None = 600.0
    seed: int = 0

    def check(self) -> "RetrainParams":
        if not 1 <= self.epochs <= 100 or self.batch_size < 1 or not 0 < self.lr < 1:
            raise ValueError("retraining needs 1..100 epochs, batch size >= 1 and 0 < lr < 1")
        if self.n_generated < 0 or self.n_eval < 1 or self.holdout_every < 2:
            raise ValueError("n_generated >= 0, n_eval >= 1 and holdout_every >= 2 are required")
        return self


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
    """Starts, runs and cancels retraining jobs for one app."""

    def __init__(self, store: Store, registry: Registry) -> None:
        self.store, self.registry = store, registry
        self._thread: threading.Thread | None = None
        recover(store)

    def start(self, user: str, params: RetrainParams) -> int:
        """Queue a job and start its thread; refuses while another job is live."""
        params.check()
        items = C.training_items(self.store, params.accepted_only)
        if len(items) < 2:
            which = "accepted " if params.accepted_only else ""
            raise StoreError(f"retraining needs at least 2 {which}corrections; there are "
                             f"{len(items)}. Save (or accept) more corrections first")
        with self.store.transaction() as con:
            live = con.execute("SELECT id FROM jobs WHERE state IN (?, ?, ?)", LIVE).fetchone()
            if live is not None:
                raise StoreError(f"retraining job {live['id']} is still running; wait for it to "
                                 "finish (or cancel it) before starting another")
            cur = con.execute("INSERT INTO jobs (created, started_by, state, params, owner, "
                              "heartbeat) VALUES (?, ?, 'queued', ?, ?, ?)",
                              (time.time(), user, json.dumps(asdict(params)), OWNER, time.time()))
            job_id = int(cur.lastrowid)
        self._thread = threading.Thread(target=self._run, args=(job_id, params, items),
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

    def _run(self, job_id: int, params: RetrainParams, items) -> None:
        out: Path | None = None
        try:
            _update(self.store, job_id, state="running", message="preparing data")
            parent = self.registry.active_id()
            _, out = self.registry.new_path()  # removed below unless the job succeeds
            result = self._train(job_id, parent, params, items, out)
            _update(self.store, job_id, state="succeeded", finished=time.time(), result=result,
                    message=f"new model registered as version {result['version']}; promote it "
                            "to use it")
        except Cancelled:
            _discard(out)  # before the final state: whoever sees it finished sees it clean
            _update(self.store, job_id, state="cancelled", finished=time.time(),
                    message="cancelled by an admin; the active model was not changed")
        except Exception as exc:  # report any failure in the UI; the active model is untouched
            _discard(out)
            _update(self.store, job_id, state="failed", finished=time.time(),
                    message=f"{type(exc).__name__}: {exc}; the active model was not changed")

    def _progress(self, job_id: int, steps_per_epoch: int, params: RetrainParams):
        last = [0.0]

        def callback(info: dict) -> None:
            step = int(info["step"])
            if time.time() - last[0] >= 0.5 or step == info["total"]:
                last[0] = time.time()
                state = _update(self.store, job_id, progress={
                    "epoch": (step - 1) // max(1, steps_per_epoch) + 1, "epochs": params.epochs,
                    "step": step, "total": info["total"], "loss": info["loss"]},
                    message="training")
                if state == "cancelling":
                    raise Cancelled()
        return callback

    def _train(self, job_id: int, parent: int, params: RetrainParams, items, out: Path) -> dict:
        """Fine-tune with the training code's own entry point, then compare on held-out sets."""
        held = [it for i, it in enumerate(items) if i % params.holdout_every == 1]
        train = [it for i, it in enumerate(items) if i % params.holdout_every != 1]
        source = self.registry.get(parent).path
        spe = math.ceil((len(train) + params.n_generated) / params.batch_size)
        _update(self.store, job_id, message="training", progress={
            "epoch": 1, "epochs": params.epochs, "step": 0, "total": params.epochs * spe,
            "loss": None})
        path, ft = fine_tune(source, [(common_size(g), toks) for g, toks, _ in train], out=out,
                             n_generated=params.n_generated, n_val=params.n_eval,
                             seed=params.seed + 7001, epochs=params.epochs, lr=params.lr,
                             batch_size=params.batch_size, budget_s=params.budget_s,
                             progress=self._progress(job_id, spe, params))
        _update(self.store, job_id, message="evaluating old and new model")
        metrics = {"generated": {"old": ft["before"], "new": ft["after"]}}
        if held:
            old, new = load_checkpoint(source), load_checkpoint(path)
            held_set = SceneSet.from_items(
                [(common_size(g), toks, {seq_key(toks): 1.0}) for g, toks, _ in held],
                int(old.config.image_size))
            # as the app answers them: with mirror averaging (Predictor's default)
            metrics["corrections"] = {"old": evaluate(old.model, held_set, mirror=True),
                                      "new": evaluate(new.model, held_set, mirror=True)}
        metrics = _clean(metrics)
        recipe = {"corrections_train": [i for *_, i in train],
                  "corrections_heldout": [i for *_, i in held], "generated": params.n_generated,
                  "eval": params.n_eval, "seed": params.seed + 7001,
                  "accepted_only": params.accepted_only}
        vid = self.registry.register(Path(path), parent=parent, data=recipe, metrics=metrics,
                                     note=f"retrained by job {job_id}")
        return {"version": vid, "parent": parent, "metrics": metrics, "steps": ft.get("steps"),
                "elapsed_s": ft.get("elapsed_s")}
