"""Views handed from the front page to the workbench, kept in memory for a few minutes.

The front page answers through the API and keeps nothing. When its visitor asks for the why
("Explain and correct it in the workbench"), it sends the views once more to
``POST /api/v1/handoff``, which checks them as ``/predict`` does and keeps them here under a
random id; ``/app?views=<id>`` then opens them in the workbench with their answer. Nothing is
written to the data folder: an id lives ``HANDOFF_TTL_S`` in this process's memory (a restart
forgets it), and the oldest go first past ``HANDOFF_BYTES`` in all.
"""

from __future__ import annotations

import re
import secrets
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass

HANDOFF_TTL_S = 600.0
HANDOFF_BYTES = 256 * 2 ** 20  # every handoff together: room for one upload at the API's limit
_UNSAFE = re.compile(r"[^A-Za-z0-9._-]+")


@dataclass(frozen=True)
class Handed:
    """One view as handed over: a file name safe on any disk (its format's ending) and its
    original bytes."""

    name: str
    data: bytes


def safe_name(k: int, name: str, ext: str) -> str:
    """``v01-<the upload's stem, plain characters only>.<ext>``: numbered in ring order, so
    the names sort as the views came."""
    stem = _UNSAFE.sub("_", name.rsplit("/", 1)[-1].rsplit(".", 1)[0]).strip("._")[:40]
    return f"v{k + 1:02d}" + (f"-{stem}" if stem else "") + ext


class Handoffs:
    """Handed-over view sets by id, each for ``ttl_s``; thread-safe (the API's and the page's
    threads share it)."""

    def __init__(self, ttl_s: float = HANDOFF_TTL_S, max_bytes: int = HANDOFF_BYTES,
                 clock=time.monotonic) -> None:
        self.ttl, self.max_bytes, self.clock = ttl_s, max_bytes, clock
        self._sets: OrderedDict[str, tuple[float, tuple[Handed, ...]]] = OrderedDict()
        self._lock = threading.Lock()

    def put(self, views: list[Handed]) -> str:
        """Keep ``views``; returns their id (unguessable: 32 random bytes)."""
        key = secrets.token_urlsafe(32)
        with self._lock:
            self._drop_expired()
            self._sets[key] = (self.clock() + self.ttl, tuple(views))
            while self._bytes() > self.max_bytes and len(self._sets) > 1:
                self._sets.popitem(last=False)  # the oldest first
        return key

    def get(self, key: str) -> tuple[Handed, ...] | None:
        """The views kept under ``key``, or None when there are none (unknown or expired). They
        stay until they expire: a reload of the workbench opens them again."""
        with self._lock:
            self._drop_expired()
            kept = self._sets.get(key)
        return None if kept is None else kept[1]

    def __len__(self) -> int:
        with self._lock:
            self._drop_expired()
            return len(self._sets)

    def _drop_expired(self) -> None:
        now = self.clock()
        for key in [k for k, (until, _) in self._sets.items() if until <= now]:
            del self._sets[key]

    def _bytes(self) -> int:
        return sum(len(v.data) for _, views in self._sets.values() for v in views)
