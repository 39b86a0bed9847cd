"""Users of an app started with ``--auth``: the users file, hashed passwords, login throttling.

The users file holds one ``name:password[:role]`` a line. The password is either plain text or,
better, an scrypt hash written by ``python -m grasp_demo add-user`` (``scrypt$n$r$p$salt$key``,
hex; the standard library's ``hashlib.scrypt``). Failed logins are counted per user and per
client: after ``MAX_FAILURES`` within ``WINDOW_S`` that user or client is refused for
``LOCK_S``, with a message that says for how long, and the lock is logged. A client that logged
in as a user within ``TRUST_S`` is not held by that user's lock (only by its own), so guessing
a user's password from elsewhere cannot lock that user out of the machines they use.
"""

from __future__ import annotations

import contextvars
import hashlib
import hmac
import logging
import math
import os
import secrets
import threading
import time
from collections import defaultdict, deque
from dataclasses import dataclass
from pathlib import Path

ROLES = ("admin", "annotator")
SCRYPT = {"n": 2 ** 14, "r": 8, "p": 1}
MAX_FAILURES = 10
WINDOW_S = 300.0
LOCK_S = 300.0
TRUST_S = 24 * 3600.0  # a client that logged in as a user is not held by the user's lock

log = logging.getLogger("grasp_demo.auth")
# the client address of the login being checked, set by the server around the auth callback
login_client: contextvars.ContextVar[str | None] = contextvars.ContextVar("login_client",
                                                                        default=None)


class AuthFileError(ValueError):
    """An auth file that cannot be used; the message names the line."""


class LoginThrottled(Exception):
    """Too many failed logins; the message says who and for how long (``retry_after_s``)."""

    def __init__(self, message: str, retry_after_s: int) -> None:
        super().__init__(message)
        self.retry_after_s = retry_after_s


def hash_password(password: str, salt: bytes | None = None) -> str:
    """An scrypt hash of ``password`` in the users file's format."""
    salt = secrets.token_bytes(16) if salt is None else salt
    key = hashlib.scrypt(password.encode(), salt=salt, maxmem=64 * 2 ** 20, **SCRYPT)
    return f"scrypt${SCRYPT['n']}${SCRYPT['r']}${SCRYPT['p']}${salt.hex()}${key.hex()}"


def verify_password(stored: str, given: str) -> bool:
    """Whether ``given`` matches ``stored`` (an scrypt hash, or plain text), in constant time."""
    if stored.startswith("scrypt$"):
        try:
            _, n, r, p, salt, key = stored.split("$")
            got = hashlib.scrypt(str(given).encode(), salt=bytes.fromhex(salt), n=int(n),
                                 r=int(r), p=int(p), maxmem=64 * 2 ** 20)
        except ValueError:
            return False
        return hmac.compare_digest(got.hex(), key)
    return hmac.compare_digest(stored.encode(), str(given).encode())


@dataclass
class User:
    name: str
    password: str  # plain text or an scrypt hash (``verify_password``)
    role: str = "annotator"

    @property
    def admin(self) -> bool:
        return self.role == "admin"


def _check_name(name: str, where: str) -> None:
    if not name or len(name) > 64 or any(not c.isprintable() or c in ":$" for c in name):
        raise AuthFileError(f"{where}: user name {name!r}: use 1-64 printable characters "
                            "without ':' or '$'")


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
        _check_name(parts[0], f"{path}:{n}")
        role = parts[2] if len(parts) == 3 else "annotator"
        if role not in ROLES:
            raise AuthFileError(f"{path}:{n}: role {role!r}; use one of {', '.join(ROLES)}")
        users[parts[0]] = User(parts[0], parts[1], role)
    if not users:
        raise AuthFileError(f"{path}: no users")
    if not any(u.admin for u in users.values()):
        raise AuthFileError(f"{path}: no admin; mark at least one user with ':admin'")
    return users


def add_user(path: str | os.PathLike, name: str, password: str, role: str = "annotator") -> bool:
    """Add (or replace) a user with a hashed password; returns True when it replaced one.
    The file is rewritten atomically, its other lines (comments too) kept."""
    _check_name(name, str(path))
    if role not in ROLES:
        raise AuthFileError(f"role {role!r}; use one of {', '.join(ROLES)}")
    if not password:
        raise AuthFileError("an empty password is not allowed")
    path = Path(path)
    lines = path.read_text(encoding="utf-8").splitlines() if path.exists() else []
    entry = f"{name}:{hash_password(password)}:{role}"
    kept = [ln for ln in lines if ln.strip().split(":")[0] != name or ln.strip().startswith("#")]
    replaced = len(kept) != len(lines)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text("\n".join([*kept, entry]) + "\n", encoding="utf-8")
    os.chmod(tmp, 0o600)
    os.replace(tmp, path)
    return replaced


class LoginThrottle:
    """Counts failed logins per user and per client; refuses either while it is locked."""

    def __init__(self, max_failures: int = MAX_FAILURES, window_s: float = WINDOW_S,
                 lock_s: float = LOCK_S, trust_s: float = TRUST_S,
                 clock=time.monotonic) -> None:
        self.max, self.window, self.lock_s, self.clock = max_failures, window_s, lock_s, clock
        self.trust_s = trust_s
        self._fails: dict[str, deque] = defaultdict(deque)
        self._locked: dict[str, float] = {}
        self._trusted: dict[tuple[str, str], float] = {}  # (user, client) -> last login
        self._mutex = threading.Lock()

    def _keys(self, user: str, client: str | None) -> list[str]:
        return [f"user {user!r}"] + ([f"client {client}"] if client else [])

    def check(self, user: str, client: str | None) -> None:
        """Raise LoginThrottled when the client is locked, or the user is and this client has
        not logged in as them within ``trust_s``."""
        now = self.clock()
        with self._mutex:
            trusted = client is not None and \
                self._trusted.get((user, client), -math.inf) > now - self.trust_s
            for key in self._keys(user, client)[1 if trusted else 0:]:
                until = self._locked.get(key, 0.0)
                if until > now:
                    wait = math.ceil(until - now)
                    raise LoginThrottled(f"too many failed logins for {key}; try again in "
                                         f"{wait} s", wait)

    def failed(self, user: str, client: str | None) -> None:
        now = self.clock()
        with self._mutex:
            for key in self._keys(user, client):
                q = self._fails[key]
                q.append(now)
                while q and q[0] < now - self.window:
                    q.popleft()
                if len(q) >= self.max:
                    self._locked[key] = now + self.lock_s
                    q.clear()
                    log.warning("login locked for %.0f s: %d failures for %s within %.0f s",
                                self.lock_s, self.max, key, self.window)

    def succeeded(self, user: str, client: str | None = None) -> None:
        now = self.clock()
        with self._mutex:
            self._fails.pop(f"user {user!r}", None)
            if client is not None:
                self._trusted = {k: t for k, t in self._trusted.items()
                                 if t > now - self.trust_s}
                self._trusted[(user, client)] = now
