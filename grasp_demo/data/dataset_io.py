"""Reading and writing GraspWorld datasets (§6 of the spec): ``manifest.jsonl`` plus PNG views.

A dataset is a folder::

    manifest.jsonl          one JSON object per line, one line per scene
    s000000/v00.png ...     the views, 8-bit grayscale PNG, paths relative to the folder

The reader is strict: a line that is not JSON, a field of the wrong type, an unknown token or a
missing image raises :class:`DatasetError` naming the file and the line; nothing is skipped
silently. The writer builds the whole dataset in a hidden sibling folder and renames it into place
at the end, so an interrupted or failed write leaves nothing behind; it never replaces a folder
that is not empty unless asked to, and never one that is not a dataset.
"""

from __future__ import annotations

import json
import math
import os
import re
import shutil
import uuid
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, replace
from pathlib import Path, PurePosixPath
from typing import Any

import numpy as np
from PIL import Image, ImageOps

from ..spec import sequence_problem
from .png import encode_gray

MANIFEST = "manifest.jsonl"
INFO = "info.json"  # optional: how the dataset was made (not part of §6; readers ignore it)
VALID_SUM_TOL = 1e-3  # a manifest's p may be rounded by its writer; they must still sum to ~1
_ID_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]*$")  # ids the writer turns into folder names
_SCENE_NUMBERS = ("w", "l", "h", "e", "yaw_deg")


class DatasetError(Exception):
    """A dataset not readable or writable as §6 says; the message names the file (and line)."""


@dataclass(frozen=True)
class PngViews:
    """A scene's (V, H, W) uint8 views encoded as PNG files: what the generator's worker
    processes hand the writer, so that encoding runs in parallel and a quarter of the bytes
    cross the process boundary."""

    shape: tuple[int, int, int]
    pngs: tuple[bytes, ...]

    @classmethod
    def encode(cls, views: np.ndarray) -> "PngViews":
        return cls(tuple(int(n) for n in views.shape), tuple(encode_gray(v) for v in views))


@dataclass
class Record:
    """One manifest line: a scene's views, their azimuths and, when labelled, its labels.

    ``views`` are paths relative to the dataset folder; ``label`` is the drawn strategy as primitive
    tokens; ``valid`` maps each valid sequence ("tok tok") to its p; ``scene`` holds what made the
    scene (w, l, h, e, g, shape, seed, ...). ``label``, ``valid`` and ``scene`` may be None.
    """

    id: str
    views: list[str]
    azimuth_deg: list[float]
    label: list[str] | None = None
    valid: dict[str, float] | None = None
    scene: dict | None = None

    def to_dict(self) -> dict[str, Any]:
        """The manifest object, keys in the spec's order; absent label/valid/scene are left out."""
        obj: dict[str, Any] = {"id": self.id, "views": list(self.views),
                               "azimuth_deg": list(self.azimuth_deg)}
        if self.label is not None:
            obj["label"] = list(self.label)
        if self.valid is not None:
            obj["valid"] = dict(self.valid)
        if self.scene is not None:
            obj["scene"] = self.scene
        return obj

    def to_json(self) -> str:
        """One manifest line (without the newline)."""
        return json.dumps(self.to_dict(), allow_nan=False)


# --------------------------------------------------------------------------- validation


class _Invalid(ValueError):
    """A field that breaks §6; the caller adds the file and line."""


def _is_number(x: Any) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def _check_tokens(tokens: list[str], what: str) -> None:
    problem = sequence_problem(tokens, what)
    if problem:
        raise _Invalid(problem)


def _parse_views(obj: dict) -> list[str]:
    views = obj.get("views")
    if not isinstance(views, list) or not views or not all(isinstance(v, str) for v in views):
        raise _Invalid("'views' must be a non-empty list of relative paths (strings)")
    for v in views:
        p = PurePosixPath(v)
        if not v or p.is_absolute() or ".." in p.parts or "\\" in v:
            raise _Invalid(f"view path {v!r} must be relative to the dataset folder, "
                           "with '/' separators and no '..'")
    return list(views)


def _parse_valid(obj: dict) -> dict[str, float] | None:
    valid = obj.get("valid")
    if valid is None:
        return None
    if not isinstance(valid, dict) or not valid:
        raise _Invalid("'valid' must be a non-empty object {\"tok tok\": p}")
    out: dict[str, float] = {}
    for key, p in valid.items():
        if key != key.strip() or "  " in key:
            raise _Invalid(f"valid sequence {key!r}: tokens must be joined by one space")
        _check_tokens(key.split(" ") if key else [], f"valid sequence {key!r}")
        if not _is_number(p) or not 0.0 < p <= 1.0:
            raise _Invalid(f"valid sequence {key!r} has p = {p!r}; p must be a number in (0, 1]")
        out[key] = float(p)
    total = sum(out.values())
    if abs(total - 1.0) > VALID_SUM_TOL:
        raise _Invalid(f"'valid' probabilities sum to {total:.6f}, not 1")
    return out


def _parse_scene(obj: dict) -> dict | None:
    scene = obj.get("scene")
    if scene is None:
        return None
    if not isinstance(scene, dict):
        raise _Invalid("'scene' must be an object")
    for key in _SCENE_NUMBERS:
        if key in scene and not _is_number(scene[key]):
            raise _Invalid(f"scene.{key} must be a number, got {scene[key]!r}")
    if "g" in scene and scene["g"] is not None and not _is_number(scene["g"]):
        raise _Invalid(f"scene.g must be a number or null, got {scene['g']!r}")
    return scene


def record_from_dict(obj: Any) -> Record:
    """Check one parsed manifest object against §6 and turn it into a :class:`Record`.

    Unknown keys are ignored; ``null`` for label, valid or scene reads as absent.
    Raises:
        ValueError: naming the offending field (the reader adds the file and line).
    """
    if not isinstance(obj, dict):
        raise _Invalid(f"a manifest line must be a JSON object, got {type(obj).__name__}")
    rid = obj.get("id")
    if not isinstance(rid, str) or not rid:
        raise _Invalid("'id' must be a non-empty string")
    views = _parse_views(obj)
    az = obj.get("azimuth_deg")
    if not isinstance(az, list) or not all(_is_number(a) for a in az):
        raise _Invalid("'azimuth_deg' must be a list of numbers")
    if len(az) != len(views):
        raise _Invalid(f"{len(views)} views but {len(az)} azimuths")
    label = obj.get("label")
    if label is not None:
        if not isinstance(label, list) or not all(isinstance(t, str) for t in label):
            raise _Invalid("'label' must be a list of token strings")
        _check_tokens(label, "label")
    valid = _parse_valid(obj)
    if label is not None and valid is not None and " ".join(label) not in valid:
        raise _Invalid(f"label {' '.join(label)!r} is not in the valid set {list(valid)}")
    return Record(id=rid, views=views, azimuth_deg=[float(a) for a in az],
                  label=None if label is None else list(label), valid=valid,
                  scene=_parse_scene(obj))


# --------------------------------------------------------------------------- reading


def read_manifest(dataset_dir: str | os.PathLike, *, check_images: bool = True) -> list[Record]:
    """Read and check ``manifest.jsonl`` of a dataset folder.

    Blank lines are allowed (they hold no scene); every other line must be a valid §6 object.
    Args:
        dataset_dir: the dataset folder.
        check_images: also check that every view file exists.
    Raises:
        DatasetError: "<manifest path>:<line>: <what is wrong>" for the first bad line, or a missing
            manifest, duplicate ids, or a manifest with no scenes.
    """
    root = Path(dataset_dir)
    path = root / MANIFEST
    if not path.is_file():
        raise DatasetError(f"{path}: no manifest (is {root} a dataset folder?)")
    records: list[Record] = []
    seen: dict[str, int] = {}
    with open(path, "rb") as fh:
        for lineno, raw in enumerate(fh, 1):
            where = f"{path}:{lineno}"
            try:
                line = raw.decode("utf-8")
            except UnicodeDecodeError as exc:
                raise DatasetError(f"{where}: not UTF-8 ({exc})") from exc
            if not line.strip():
                continue
            try:
                obj = json.loads(line)
            except json.JSONDecodeError as exc:
                raise DatasetError(f"{where}: not valid JSON ({exc.msg} at column {exc.colno})") \
                    from exc
            try:
                rec = record_from_dict(obj)
            except _Invalid as exc:
                raise DatasetError(f"{where}: {exc}") from exc
            if rec.id in seen:
                raise DatasetError(f"{where}: id {rec.id!r} already used on line {seen[rec.id]}")
            seen[rec.id] = lineno
            if check_images:
                for v in rec.views:
                    if not (root / v).is_file():
                        raise DatasetError(
                            f"{where}: scene {rec.id!r}: image {root / v} is missing")
            records.append(rec)
    if not records:
        raise DatasetError(f"{path}: the manifest holds no scenes")
    return records


def to_gray(image: Image.Image) -> np.ndarray:
    """Any PIL image as an 8-bit grayscale (H, W) array.

    EXIF orientation is applied (photos); 16-bit images are scaled 0..65535 -> 0..255 (mode "I" is
    read as 16-bit too); alpha is composited over black; colour goes through PIL's ITU-R 601 luma.
    """
    image = ImageOps.exif_transpose(image)
    if image.mode in ("I;16", "I;16B", "I;16L", "I;16N", "I"):
        # (a + 128) // 257 is rint(a / 257) for every integer a (there are no ties)
        a = np.asarray(image)
        if a.dtype.kind == "u" and a.dtype.itemsize <= 2:  # 16-bit: lands in 0..255
            return ((a.astype(np.uint32) + 128) // 257).astype(np.uint8)
        return np.clip((a.astype(np.int64) + 128) // 257, 0, 255).astype(np.uint8)
    if image.mode in ("RGBA", "LA", "PA", "La", "RGBa") or "transparency" in image.info:
        la = np.asarray(image.convert("LA"), dtype=np.uint16)
        return ((la[..., 0] * la[..., 1] + 127) // 255).astype(np.uint8)
    return np.asarray(image.convert("L"), dtype=np.uint8).copy()


def square_resize(gray: np.ndarray, size: int) -> np.ndarray:
    """Centre-crop to a square, then resize to size x size (bilinear, anti-aliased by PIL)."""
    h, w = gray.shape
    side = min(h, w)
    top, left = (h - side) // 2, (w - side) // 2
    img = Image.fromarray(gray[top:top + side, left:left + side])
    if side != size:
        img = img.resize((size, size), Image.Resampling.BILINEAR)
    return np.asarray(img, dtype=np.uint8)


def load_views(dataset_dir: str | os.PathLike, record: Record, *,
               size: int | None = None) -> np.ndarray:
    """A scene's views as a uint8 array of shape (V, H, W), in manifest order.

    Args:
        dataset_dir: the dataset folder the record's paths are relative to.
        record: the scene.
        size: None to keep the stored size (then all views must share one size, else an error);
            an int to centre-crop every view to a square and resize it to size x size.
    Raises:
        DatasetError: naming the file, for a missing or unreadable image or mismatched sizes.
    """
    root = Path(dataset_dir)
    out: list[np.ndarray] = []
    for v in record.views:
        path = root / v
        try:
            with Image.open(path) as img:
                img.load()
                gray = to_gray(img)
        except FileNotFoundError as exc:
            raise DatasetError(f"{path}: image of scene {record.id!r} is missing") from exc
        except Exception as exc:  # PIL raises many types for bad files; name the file and go on
            raise DatasetError(f"{path}: cannot read image of scene {record.id!r}: {exc}") from exc
        if size is not None:
            gray = square_resize(gray, size)
        elif out and gray.shape != out[0].shape:
            raise DatasetError(
                f"{path}: view is {gray.shape[1]}x{gray.shape[0]} but {root / record.views[0]} is "
                f"{out[0].shape[1]}x{out[0].shape[0]}; a scene's views must share one size "
                "(or load with size= to resize them)")
        out.append(gray)
    return np.stack(out)


def load_dataset(dataset_dir: str | os.PathLike, *,
                 size: int | None = None) -> tuple[list[Record], list[np.ndarray]]:
    """All records of a dataset and their views ((V, H, W) uint8 each); see :func:`load_views`."""
    records = read_manifest(dataset_dir)
    return records, [load_views(dataset_dir, r, size=size) for r in records]


# --------------------------------------------------------------------------- writing


def _is_empty_dir(path: Path) -> bool:
    return path.is_dir() and not any(path.iterdir())


def _check_target(out: Path, overwrite: bool) -> None:
    """Refuse a target we must not replace; see :func:`write_dataset`."""
    if not out.exists() and not out.is_symlink():
        return
    if not out.is_dir() or out.is_symlink():
        raise DatasetError(f"{out}: exists and is not a folder; refusing to replace it")
    if _is_empty_dir(out):
        return
    if not overwrite:
        raise DatasetError(f"{out}: folder exists and is not empty; choose another folder or "
                           "ask to overwrite it")
    if not (out / MANIFEST).is_file():
        raise DatasetError(f"{out}: folder is not empty and is not a dataset (no {MANIFEST}); "
                           "refusing to replace it even with overwrite")


def _checked_pngs(rec: Record, views: Any) -> PngViews:
    """The scene's views as PNG files (encoded here unless they come encoded)."""
    if not _ID_RE.match(rec.id):
        raise DatasetError(f"scene id {rec.id!r}: use letters, digits, '.', '_' and '-' only "
                           "(it names a folder)")
    if isinstance(views, PngViews) and len(views.pngs) == views.shape[0] >= 1:
        return views
    if not isinstance(views, np.ndarray) or views.dtype != np.uint8 or views.ndim != 3 \
            or views.shape[0] < 1:
        desc = f"{views.dtype} {views.shape}" if isinstance(views, np.ndarray) else type(views)
        raise DatasetError(f"scene {rec.id!r}: views must be a uint8 array (V, H, W), got {desc}")
    return PngViews.encode(views)


def write_scene(folder: Path, rec: Record, views: np.ndarray | PngViews) -> Record:
    """Write one scene's views as ``folder/<id>/vNN.png`` and return its record with those view
    paths, checked first as the reader would check it (the generator's workers call this for
    the scenes they make, the parent only writing the manifest)."""
    views = _checked_pngs(rec, views)
    rec = replace(rec, views=[f"{rec.id}/v{k:02d}.png" for k in range(len(views.pngs))])
    try:
        record_from_dict(rec.to_dict())  # never write what the reader would reject
    except _Invalid as exc:
        raise DatasetError(f"scene {rec.id!r}: {exc}") from exc
    (folder / rec.id).mkdir()
    for rel, png in zip(rec.views, views.pngs):
        (folder / rel).write_bytes(png)
    return rec


def write_manifest(folder: Path, records: list[Record], info: dict | None) -> None:
    """The manifest of the scenes written into ``folder``, and ``info.json`` when given."""
    if not records:
        raise DatasetError("no scenes to write")
    with open(folder / MANIFEST, "w", encoding="utf-8", newline="\n") as fh:
        fh.writelines(r.to_json() + "\n" for r in records)
    if info is not None:
        with open(folder / INFO, "w", encoding="utf-8", newline="\n") as fh:
            json.dump(info, fh, indent=2, allow_nan=False)
            fh.write("\n")


def _write_into(tmp: Path, items: Iterable[tuple[Record, np.ndarray | PngViews]],
                info: dict | None) -> list[Record]:
    """Write every scene's PNGs and then the manifest into ``tmp``; return the written records."""
    records: list[Record] = []
    seen: set[str] = set()
    for rec, views in items:
        if rec.id in seen:
            raise DatasetError(f"scene id {rec.id!r} appears twice")
        seen.add(rec.id)
        records.append(write_scene(tmp, rec, views))
    write_manifest(tmp, records, info)
    return records


def _move_into_place(tmp: Path, out: Path) -> None:
    """Rename the finished ``tmp`` to ``out``; an old dataset there is removed only afterwards."""
    if not out.exists():
        os.rename(tmp, out)
        return
    if _is_empty_dir(out):
        out.rmdir()
        os.rename(tmp, out)
        return
    old = out.parent / f".{out.name}.old-{uuid.uuid4().hex[:8]}"
    os.rename(out, old)
    try:
        os.rename(tmp, out)
    except BaseException:
        os.rename(old, out)  # put the user's dataset back
        raise
    shutil.rmtree(old, ignore_errors=True)


def write_dataset(out_dir: str | os.PathLike,
                  items: Iterable[tuple[Record, np.ndarray | PngViews]], *,
                  overwrite: bool = False, info: dict | None = None) -> list[Record]:
    """Write scenes as a §6 dataset at ``out_dir``, atomically.

    Each item is (record, views) with views a uint8 (V, H, W) array or its ``PngViews``. Views
    are written as ``<id>/vNN.png``; the record's own ``views`` paths are replaced by those.
    Everything goes into a hidden temporary sibling folder that is renamed to ``out_dir`` only
    when complete; on any error or interrupt it is removed and ``out_dir`` is left as it was.
    Args:
        out_dir: the dataset folder to create. It may exist if empty; a non-empty one is replaced
            only with ``overwrite=True`` and only if it is a dataset (holds manifest.jsonl).
        items: the scenes, in the order the manifest will list them.
        overwrite: replace an existing dataset at ``out_dir``.
        info: optional JSON object written as ``info.json`` (how the dataset was made).
    Returns:
        The records as written (with their view paths).
    Raises:
        DatasetError: for a target that must not be replaced, a bad id, bad views or labels.
    """
    with partial_folder(out_dir, overwrite) as tmp:
        return _write_into(tmp, items, info)


@contextmanager
def partial_folder(out_dir: str | os.PathLike, overwrite: bool = False) -> Iterator[Path]:
    """A hidden temporary sibling folder of ``out_dir`` to write a dataset into: renamed to
    ``out_dir`` when the block ends, removed on any error or interrupt (``out_dir`` is then left
    as it was). The target is checked before and again after (see :func:`write_dataset`)."""
    out = Path(out_dir)
    _check_target(out, overwrite)  # fail before any work
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.parent / f".{out.name}.partial-{uuid.uuid4().hex[:12]}"
    tmp.mkdir()  # not mkdtemp: the finished folder should get the usual permissions (umask)
    try:
        yield tmp
        _check_target(out, overwrite)  # again: something may have appeared meanwhile
        _move_into_place(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise

