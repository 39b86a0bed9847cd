"""Concurrent predictions answered together: one forward pass for all the requests that wait.

One worker thread takes every request queued while the model was busy (up to ``MAX_BATCH``)
and answers those with the same engine, beam and n_best in one ``Engine.predict_many`` call. A
request that arrives alone is answered at once by ``Engine.predict``, with no waiting window:
batching costs a lone client nothing and lets many clients share the encoder's passes.

At most ``MAX_WAITING`` predictions wait behind the one running; past that ``submit`` raises
``Busy`` at once, so that an overloaded server answers "retry" in milliseconds instead of
answering each request later and later (and computing answers its clients gave up on).
"""

from __future__ import annotations

import queue
import threading
from collections import Counter
from concurrent.futures import Future
from dataclasses import dataclass, field

import numpy as np

from .engine import Engine

MAX_BATCH = 16  # scenes in one pass: 16 x 12 views with mirrors is 384 small images
MAX_WAITING = 64  # predictions queued behind the running pass: 1-2 s of work on 2 cores


class Busy(RuntimeError):
    """Too many predictions are waiting; the caller should retry shortly."""

    def __init__(self, waiting: int) -> None:
        super().__init__(f"the server is busy: its queue of predictions is full ({waiting} "
                         "waiting); retry in a second")
        self.waiting = waiting


@dataclass
class _Job:
    engine: Engine
    grays: list[np.ndarray]
    beam: int
    n_best: int
    future: Future = field(default_factory=Future)

    @property
    def key(self) -> tuple:
        return id(self.engine), self.beam, self.n_best


class Batcher:
    """Queues predictions and answers them in batches from one worker thread."""

    def __init__(self, max_batch: int = MAX_BATCH, max_waiting: int = MAX_WAITING) -> None:
        self.max_batch, self.max_waiting = max_batch, max_waiting
        self.sizes: Counter[int] = Counter()  # batch size -> how many batches had it
        self.submitted = 0
        self._queue: queue.SimpleQueue[_Job | None] = queue.SimpleQueue()
        self._thread: threading.Thread | None = None
        self._start_lock = threading.Lock()

    def check_room(self) -> None:
        """Raise ``Busy`` if a prediction submitted now would be refused (before the caller
        spends time decoding views it could not submit)."""
        waiting = self._queue.qsize()
        if waiting >= self.max_waiting:
            raise Busy(waiting)

    def submit(self, engine: Engine, grays: list[np.ndarray], beam: int, n_best: int) -> Future:
        """Queue one prediction; the future gets its ``inference.Prediction`` (or the error).
        Raises ``Busy`` when ``max_waiting`` predictions already wait."""
        job = _Job(engine, grays, beam, n_best)
        with self._start_lock:
            self.check_room()
            self.submitted += 1
            if self._thread is None:
                self._thread = threading.Thread(target=self._run, name="predict-batcher",
                                                daemon=True)
                self._thread.start()
            self._queue.put(job)
        return job.future

    def close(self) -> None:
        """Stop the worker after the jobs already queued."""
        with self._start_lock:
            if self._thread is not None:
                self._queue.put(None)
                self._thread = None

    def _run(self) -> None:
        while True:
            first = self._queue.get()
            if first is None:
                return
            jobs = [first]
            while len(jobs) < self.max_batch:
                try:
                    job = self._queue.get_nowait()
                except queue.Empty:
                    break
                if job is None:  # close(): answer what was taken, then stop
                    self._answer(jobs)
                    return
                jobs.append(job)
            self._answer(jobs)

    def _answer(self, jobs: list[_Job]) -> None:
        groups: dict[tuple, list[_Job]] = {}
        for job in jobs:
            groups.setdefault(job.key, []).append(job)
        for group in groups.values():
            self.sizes[len(group)] += 1
            head = group[0]
            try:
                if len(group) == 1:
                    preds = [head.engine.predict(head.grays, head.beam, head.n_best)]
                else:
                    preds = head.engine.predict_many([j.grays for j in group], head.beam,
                                                     head.n_best)
            except Exception as exc:  # noqa: BLE001 - handed to every caller of the batch
                for job in group:
                    job.future.set_exception(exc)
                continue
            for job, pred in zip(group, preds):
                job.future.set_result(pred)
