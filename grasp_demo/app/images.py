"""Checking uploaded views before anything is stored or predicted.

Accepted: PNG, JPEG, WebP, BMP and TIFF, any size within the limits, any mode (gray, RGB, RGBA,
palette, 16-bit). Refused with a message that says what to do: zero or too many views, files that are
too large, pixel counts past the decompression-bomb limit, non-images, other formats, truncated
files and animated images. Views become 8-bit gray with the dataset reader's own ``to_gray``.
"""

from __future__ import annotations

import io
import os
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image

from ..data.dataset_io import to_gray
from ..spec import MAX_VIEWS, MIN_VIEWS

FORMATS = {"PNG": ".png", "JPEG": ".jpg", "WEBP": ".webp", "BMP": ".bmp", "TIFF": ".tif"}
MAX_FILE_BYTES = 20 * 1024 * 1024   # per file
MAX_PIXELS = 40_000_000             # per image (width x height): decompression bombs stop here
MIN_SIDE = 8


class UploadError(ValueError):
    """An upload the app refuses; the message names the file and says what to do."""


@dataclass
class View:
    """One accepted view: the original bytes (stored as-is), its gray pixels and what it was."""

    name: str
    data: bytes
    ext: str
    gray: np.ndarray  # (H, W) uint8
    mode: str
    width: int
    height: int


def _name(path: str | os.PathLike) -> str:
    return Path(path).name


def _open_checked(data: bytes, name: str) -> Image.Image:
    """Open and fully decode an image, turning every PIL failure into a clear UploadError."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error", Image.DecompressionBombWarning)
            img = Image.open(io.BytesIO(data))
            fmt = img.format
            if fmt not in FORMATS:
                raise UploadError(f"{name}: {fmt or 'this'} format is not accepted; upload PNG, "
                                  "JPEG, WebP, BMP or TIFF")
            w, h = img.size
            if w * h > MAX_PIXELS:
                raise UploadError(f"{name}: {w}x{h} pixels is more than the limit of "
                                  f"{MAX_PIXELS:,} pixels; downscale the image and upload again")
            if getattr(img, "n_frames", 1) > 1 or getattr(img, "is_animated", False):
                raise UploadError(f"{name}: animated or multi-page images are not accepted; "
                                  "upload each view as a single still image")
            img.load()
    except UploadError:
        raise
    except (Image.DecompressionBombError, Image.DecompressionBombWarning) as exc:
        raise UploadError(f"{name}: the image is too large to decode safely ({exc}); "
                          "downscale it and upload again") from exc
    except Image.UnidentifiedImageError as exc:
        raise UploadError(f"{name}: not an image file (or a format the app cannot read); "
                          "upload PNG, JPEG, WebP, BMP or TIFF") from exc
    except (OSError, SyntaxError, ValueError) as exc:
        raise UploadError(f"{name}: the image is damaged or truncated ({exc}); export it "
                          "again and upload the new file") from exc
    return img


def read_view(path: str | os.PathLike, name: str | None = None) -> View:
    """Read and check one uploaded file; raises UploadError."""
    name = name or _name(path)
    try:
        size = os.path.getsize(path)
    except OSError as exc:
        raise UploadError(f"{name}: the upload cannot be read ({exc}); upload it again") from exc
    if size == 0:
        raise UploadError(f"{name}: the file is empty; upload an image")
    if size > MAX_FILE_BYTES:
        raise UploadError(f"{name}: {size / 2**20:.1f} MB is more than the limit of "
                          f"{MAX_FILE_BYTES // 2**20} MB per view; compress or downscale it")
    data = Path(path).read_bytes()
    img = _open_checked(data, name)
    w, h = img.size
    if min(w, h) < MIN_SIDE:
        raise UploadError(f"{name}: {w}x{h} pixels is too small; views need at least "
                          f"{MIN_SIDE} pixels on each side")
    try:
        gray = to_gray(img)
    except Exception as exc:  # an exotic mode PIL can open but not convert
        raise UploadError(f"{name}: image mode {img.mode} cannot be converted to gray ({exc}); "
                          "save it as an 8-bit or 16-bit PNG") from exc
    return View(name=name, data=data, ext=FORMATS[img.format], gray=gray, mode=img.mode,
                width=w, height=h)


def _paths_of(files) -> list[str]:
    """Gradio hands uploads as paths, dicts with a "path"/"name", or objects with ``.name``."""
    out: list[str] = []
    for f in files or []:
        if isinstance(f, (str, os.PathLike)):
            out.append(str(f))
        elif isinstance(f, dict):
            out.append(str(f.get("path") or f.get("name") or f.get("image", {}).get("path")))
        elif isinstance(f, (tuple, list)) and f:  # gallery items: (path, caption)
            out.append(str(f[0]))
        else:
            out.append(str(getattr(f, "path", None) or f.name))
    return out


def read_views(files) -> list[View]:
    """Check a whole upload (1..12 views, in upload order); raises UploadError for the first fault."""
    paths = _paths_of(files)
    if len(paths) < MIN_VIEWS:
        raise UploadError("no views: upload 1 to 12 images of the object (or pick an example)")
    if len(paths) > MAX_VIEWS:
        raise UploadError(f"{len(paths)} views is too many: upload at most {MAX_VIEWS} views of "
                          "one object")
    return [read_view(p) for p in paths]


def common_size(grays: list[np.ndarray]) -> np.ndarray:
    """Views as one (V, S, S) uint8 array: centre-cropped to squares, resized to the smallest side."""
    from ..data.dataset_io import square_resize

    side = min(min(g.shape) for g in grays)
    return np.stack([square_resize(g, side) for g in grays])
