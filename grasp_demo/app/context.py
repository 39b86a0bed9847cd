"""What every handler needs: the store, the model registry, the retrainer, and who the user is.

Users: with an auth file, Gradio's login decides who someone is and the file says who is an admin.
Without one (local use on 127.0.0.1 only), annotators type their name and the local user is the
admin of their own machine.
"""

from __future__ import annotations

import hmac
import os
from dataclasses import dataclass, field
from pathlib import Path

from ..checkpoint import DEFAULT_WEIGHTS
from .jobs import Retrainer
from .store import Store
from .versions import Registry

REPO_ROOT = Path(__file__).resolve().parents[2]
EXAMPLES_DIR = REPO_ROOT / "examples"
ROLES = ("admin", "annotator")
MAX_NAME = 64


class AuthFileError(ValueError):
    """An auth file that cannot be used; the message names the line."""


@dataclass
class User:
    name: str
    password: str
    role: str = "annotator"

    @property
    def admin(self) -> bool:
        return self.role == "admin"


def read_auth_file(path: str | os.PathLike) -> dict[str, User]:
    """``name:password[:role]`` per line (role admin or annotator; '#' starts a comment)."""
    users: dict[str, User] = {}
    text = Path(path).read_text(encoding="utf-8")
    for n, line in enumerate(text.splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.split(":")
        if len(parts) not in (2, 3) or not parts[0] or not parts[1]:
            raise AuthFileError(f"{path}:{n}: expected name:password[:role]")
        role = parts[2] if len(parts) == 3 else "annotator"
        if role not in ROLES:
            raise AuthFileError(f"{path}:{n}: role {role!r}; use one of {', '.join(ROLES)}")
        users[parts[0]] = User(parts[0], parts[1], role)
    if not users:
        raise AuthFileError(f"{path}: no users")
    if not any(u.admin for u in users.values()):
        raise AuthFileError(f"{path}: no admin; mark at least one user with ':admin'")
    return users


@dataclass
class AppContext:
    """One app's state shared by all sessions (per-user state lives in gr.State)."""

    store: Store
    registry: Registry
    retrainer: Retrainer
    users: dict[str, User] | None = None
    examples_dir: Path = EXAMPLES_DIR
    options: dict = field(default_factory=dict)

    @classmethod
    def create(cls, data_dir: str | os.PathLike = "data",
               weights: str | os.PathLike = DEFAULT_WEIGHTS,
               users: dict[str, User] | None = None,
               examples_dir: str | os.PathLike = EXAMPLES_DIR,
               isolate_jobs: bool = True) -> "AppContext":
        store = Store(data_dir)
        registry = Registry(store, weights)
        return cls(store=store, registry=registry,
                   retrainer=Retrainer(store, registry, isolate_jobs), users=users,
                   examples_dir=Path(examples_dir))

    @property
    def auth_on(self) -> bool:
        return self.users is not None

    def check_login(self, name: str, password: str) -> bool:
        """Gradio's auth callback: constant-time password comparison."""
        user = (self.users or {}).get(name)
        return user is not None and hmac.compare_digest(user.password.encode(),
                                                        str(password).encode())

    def identify(self, request, typed: str | None) -> tuple[str, bool]:
        """(name, is_admin) of the caller; raises ValueError saying what to do."""
        if self.auth_on:
            name = getattr(request, "username", None) if request is not None else None
            if not name or name not in self.users:
                raise ValueError("you are not logged in; reload the page and log in")
            return name, self.users[name].admin
        name = (typed or "").strip()
        if not name:
            raise ValueError("fill in your name (the 'Annotator' box) before saving, so "
                             "corrections can be attributed")
        if len(name) > MAX_NAME or any(ord(c) < 32 for c in name):
            raise ValueError(f"a name is at most {MAX_NAME} printable characters")
        return name, True  # local mode: the machine's user is its admin
