"""What the app hands out, and to whom: stored views and exports, never the data folder itself.

Gradio's file route never serves the data folder (``launch_kwargs`` blocks it): not the database,
its ``-wal``/``-shm``, the models, the views or the exports. A handler that gives a user a stored
file first checks that they may have it, then hands over a copy from the :class:`Outbox` (a
private temporary folder); Gradio moves that into its cache under a name hashed with a secret of
the running server, so the link reaches only the user it was handed to.

Exports live in ``exports/<owner>/``: each user's apart (an owner name that is not a plain file
name is replaced by a hash of it). Every path is resolved and checked to stay inside that folder,
symlinks are refused, and an export never replaces another: a name already used is refused.
"""

from __future__ import annotations

import hashlib
import os
import re
import shutil
import stat
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

from .store import Store, StoreError

EXPORT_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,63}$")
OUTBOX_TTL_S = 600.0  # Gradio copies a handed-out file into its cache as the request returns


class PermissionDenied(StoreError):
    """The user may not do this (not their record or export, or not an admin)."""


class Outbox:
    """Copies of stored files for one answer each, in a private temporary folder outside the
    data folder; copies older than ``OUTBOX_TTL_S`` are removed as new ones are made."""

    def __init__(self) -> None:
        self._dir: tempfile.TemporaryDirectory | None = None

    def _folder(self) -> Path:
        """A new folder for one answer's files, the expired ones removed."""
        if self._dir is None:
            self._dir = tempfile.TemporaryDirectory(prefix="grasp-outbox-")
        root = Path(self._dir.name)
        for old in root.iterdir():
            if old.stat().st_mtime < time.time() - OUTBOX_TTL_S:
                shutil.rmtree(old, ignore_errors=True)
        return Path(tempfile.mkdtemp(dir=root))

    def hand_bytes(self, named: list[tuple[str, bytes]]) -> list[str]:
        """Write files of these plain names (no folders) and return their paths."""
        out = self._folder()
        paths = []
        for name, data in named:
            if Path(name).name != name or name in ("", ".", ".."):
                raise ValueError(f"{name!r} is not a plain file name")
            (out / name).write_bytes(data)
            paths.append(str(out / name))
        return paths

    def hand(self, paths: list[Path]) -> list[str]:
        """Copy regular files (never through a symlink) and return the copies' paths."""
        out = self._folder()
        copies = []
        for p in paths:
            if not stat.S_ISREG(os.lstat(p).st_mode):
                raise PermissionDenied(f"{Path(p).name} is not a plain file; it is not handed out")
            dest = out / Path(p).name
            shutil.copyfile(p, dest, follow_symlinks=False)
            copies.append(str(dest))
        return copies


def owner_folder(user: str) -> str:
    """The folder name of a user's exports: the name itself when it is a plain file name,
    else ``~`` and a hash of it ('~' is never part of a plain name, so the two cannot meet)."""
    if EXPORT_NAME.match(user) and ".." not in user:
        return user
    return "~" + hashlib.sha256(user.encode()).hexdigest()[:16]


@dataclass(frozen=True)
class ExportPaths:
    """The three things an export writes: the dataset folder, its CSV and its zip."""

    owner_dir: Path
    folder: Path
    csv: Path
    zip: Path


def _real_dir(path: Path, base: Path) -> Path:
    """Make ``path`` (a folder inside ``base``) if needed; refuse a symlink or a non-folder."""
    try:
        path.mkdir(exist_ok=True)
    except FileExistsError:
        pass
    if path.is_symlink() or not path.is_dir():
        raise PermissionDenied(f"{path.relative_to(base)} in the data folder is a symlink or not "
                               "a folder; exports are not written through it (ask the admin)")
    return path


def export_paths(store: Store, user: str, name: str) -> ExportPaths:
    """Where ``user``'s export ``name`` goes; refuses bad names, symlinks, paths that leave
    ``exports/<owner>/`` and names already used (nothing is ever overwritten)."""
    if not EXPORT_NAME.match(name or "") or ".." in name:
        raise ValueError(f"export name {name!r}: use 1-64 letters, digits, '.', '_' or '-' "
                         "(it names a folder inside the data folder)")
    base = store.data_dir
    owner = _real_dir(_real_dir(base / "exports", base) / owner_folder(user), base)
    paths = ExportPaths(owner, owner / name, owner / f"{name}.csv", owner / f"{name}.zip")
    for p in (paths.folder, paths.csv, paths.zip):
        if p.is_symlink():
            raise PermissionDenied(f"{p.name} in your export folder is a symlink; exports are "
                                   "never written through one (ask the admin to remove it)")
        if os.path.lexists(p):
            kind = "a folder" if p.is_dir() else "a file"
            raise StoreError(f"export name {name!r} is taken: {p.name} already exists in your "
                             f"exports ({kind}); choose another name (nothing is overwritten)")
        if p.resolve().parent != owner.resolve():
            raise PermissionDenied(f"{p.name} would leave your export folder; it is not written")
    return paths


def place(staged: Path, dest: Path) -> None:
    """Move a finished file or folder into place, refusing to replace anything (a file by a
    hard link, which fails on any existing name; a folder by a rename checked just before)."""
    if os.path.lexists(dest):
        raise StoreError(f"{dest.name} appeared while the export was written; nothing was "
                         "overwritten, export again under another name")
    if staged.is_dir():
        os.rename(staged, dest)
    else:
        os.link(staged, dest)


def owned_export(store: Store, event: dict, user: str, admin: bool) -> list[Path]:
    """The zip and CSV of an export (its event), if ``user`` may have them (owner or admin)."""
    if event["actor"] != user and not admin:
        raise PermissionDenied(f"that export belongs to {event['actor']!r}; only they or an "
                               "admin can download it")
    d = event["detail"]
    owner = store.data_dir / "exports" / owner_folder(event["actor"])
    found = [owner / f"{d['name']}.zip", owner / f"{d['name']}.csv"]
    if not all(p.is_file() and not p.is_symlink() for p in found):
        raise StoreError(f"export {d['name']!r} is no longer on the server")
    return found
