"""What every handler needs: the store, the model registry, the retrainer, and who the user is.

Users: with an auth file, Gradio's login decides who someone is and the file says who is an admin.
Without one (local use on 127.0.0.1 only), annotators type their name and the local user is the
admin of their own machine.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

from ..checkpoint import DEFAULT_WEIGHTS
from ..training.regression import REGRESSION_N
from .auth import (  # noqa: F401
    AuthFileError,
    LoginThrottle,
    LoginThrottled,
    User,
    login_client,
    read_auth_file,
    verify_password,
)
from .checks import plain_name
from .files import Outbox
from .handoff import Handoffs
from .jobs import Retrainer
from .store import Store
from .versions import Registry

REPO_ROOT = Path(__file__).resolve().parents[2]
EXAMPLES_DIR = REPO_ROOT / "examples"
MAX_NAME = 64


@dataclass
class AppContext:
    """One app's state shared by all sessions (per-user state lives in gr.State)."""

    store: Store
    registry: Registry
    retrainer: Retrainer
    users: dict[str, User] | None = None
    examples_dir: Path = EXAMPLES_DIR
    options: dict = field(default_factory=dict)
    throttle: LoginThrottle = field(default_factory=LoginThrottle)
    regression_n: int = REGRESSION_N  # scenes of the regression set a retraining is judged on
    outbox: Outbox = field(default_factory=Outbox)  # copies of stored files handed to users
    handoffs: Handoffs = field(default_factory=Handoffs)  # views from the front page
    keep_warm: bool = False  # warm up again for each version made active (``warm_up``)

    @classmethod
    def create(cls, data_dir: str | os.PathLike = "data",
               weights: str | os.PathLike = DEFAULT_WEIGHTS,
               users: dict[str, User] | None = None,
               examples_dir: str | os.PathLike = EXAMPLES_DIR,
               isolate_jobs: bool = True, regression_n: int = REGRESSION_N) -> "AppContext":
        store = Store(data_dir)
        store.sweep_views()  # what a save cut short or a killed delete left behind
        registry = Registry(store, weights)
        return cls(store=store, registry=registry,
                   retrainer=Retrainer(store, registry, isolate_jobs), users=users,
                   examples_dir=Path(examples_dir), regression_n=int(regression_n))

    def warm_up(self):
        """Prepare the next retraining's evidence in the background (``Retrainer.warm_up``):
        at start, and from then on again whenever a version is made active (``activated``)."""
        self.keep_warm = True
        return self.retrainer.warm_up(self.regression_n)

    def activated(self):
        """A version was promoted or rolled back to: score it on the regression set in the
        background where the app warms up (a retrained version was scored on part of it)."""
        return self.warm_up() if self.keep_warm else None

    @property
    def auth_on(self) -> bool:
        return self.users is not None

    def check_login(self, name: str, password: str) -> bool:
        """Gradio's auth callback: refused while throttled (HTTP 429 with the reason), else a
        constant-time check of the password (plain or scrypt-hashed)."""
        client = login_client.get()
        try:
            self.throttle.check(name, client)
        except LoginThrottled as exc:
            from fastapi import HTTPException
            raise HTTPException(status_code=429, detail=str(exc),
                                headers={"Retry-After": str(exc.retry_after_s)}) from None
        user = (self.users or {}).get(name)
        ok = user is not None and verify_password(user.password, password)
        if ok:
            self.throttle.succeeded(name, client)
        else:
            self.throttle.failed(name, client)
        return ok

    def identify(self, request, typed: str | None) -> tuple[str, bool]:
        """(name, is_admin) of the caller; raises ValueError saying what to do."""
        if self.auth_on:
            name = getattr(request, "username", None) if request is not None else None
            if not name or name not in self.users:
                raise ValueError("you are not logged in; reload the page and log in")
            return name, self.users[name].admin
        if not str(typed or "").strip():
            raise ValueError("fill in your name (the 'Annotator' box) before saving, so "
                             "corrections can be attributed")
        # local mode: the machine's user is its admin
        return plain_name(str(typed), "your name (the 'Annotator' box)", MAX_NAME), True
