"""Checking uploaded views before anything is stored or predicted.

Accepted: PNG, JPEG, WebP, BMP and TIFF, any size within the limits, any mode (gray, RGB,
RGBA, palette, 16-bit). Refused with a message that says what to do: zero or too many views,
files that are too large, pixel counts past the decompression-bomb limit, non-images, other
formats, truncated files (a PNG whose data holds fewer rows than its header says, too) and
animated images. Views become 8-bit gray with the dataset reader's own ``to_gray``.

Memory: the header (size, mode, so bit depth) is checked before anything is decoded; views are
decoded one at a time, converted to gray in bands of rows, and a view larger than ``WORK_SIDE``
is reduced (box filter) to at most that as it is decoded (JPEG already in the decoder). All
requests together hold at most ``DECODE_BUDGET`` bytes of decoded pixels; a decode that would pass
it waits for others to finish, but no longer than ``DECODE_WAIT_S`` and never behind more than
``DECODE_WAITING`` others: past that it is refused at once with ``DecodeBusy`` ("retry"), so
large uploads cannot hold every server thread while a small request waits behind them.
"""

from __future__ import annotations

import io
import math
import os
import re
import struct
import threading
import warnings
import zlib
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image, ImageFile, ImageOps

from ..data.dataset_io import to_gray
from ..spec import MAX_VIEWS, MIN_VIEWS

FORMATS = {"PNG": ".png", "JPEG": ".jpg", "WEBP": ".webp", "BMP": ".bmp", "TIFF": ".tif"}
SUFFIXES = (*FORMATS.values(), ".jpeg", ".tiff")  # file name endings of the formats accepted
MAX_FILE_BYTES = 20 * 1024 * 1024   # per file
MAX_PIXELS = 40_000_000             # per image (width x height): decompression bombs stop here
MIN_SIDE = 8
WORK_SIDE = 2048                    # px: a view's longest side after decoding (larger: reduced)
DECODE_BUDGET = 256 * 2**20         # bytes of decoded pixels held by all requests at once
DECODE_WAITING = 4                  # decodes that may wait for the budget at once
DECODE_WAIT_S = 15.0                # the longest a decode waits for it
BAND_PIXELS = 2**20                 # pixels converted to gray per step

# A truncated image must fail to decode, never come back with its missing part black.
ImageFile.LOAD_TRUNCATED_IMAGES = False


class UploadError(ValueError):
    """An upload the app refuses; the message names the file and says what to do."""


class DecodeBusy(UploadError):
    """Views that cannot be decoded now (other large ones hold the decode budget): retry soon.
    The API answers it with 503 and Retry-After, the page with its message."""

    retry_after_s = 2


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


class DecodeBudget:
    """Bytes of decoded pixels held at once, by all threads together; a decode that would pass
    the limit waits until enough is released (one larger than the limit waits to be alone), if
    fewer than ``max_waiting`` wait already and for at most ``wait_s``; else ``DecodeBusy``."""

    def __init__(self, limit: int = DECODE_BUDGET, max_waiting: int = DECODE_WAITING,
                 wait_s: float = DECODE_WAIT_S) -> None:
        self.limit, self.used = int(limit), 0
        self.max_waiting, self.wait_s = int(max_waiting), float(wait_s)
        self.waiting = 0
        self._cond = threading.Condition()

    @contextmanager
    def hold(self, n: int, name: str = "the views"):
        n = min(int(n), self.limit)
        with self._cond:
            if self.used + n > self.limit:
                if self.waiting >= self.max_waiting:
                    raise DecodeBusy(f"{name}: the server is decoding other large images "
                                     f"({self.waiting} more wait); retry in a few seconds")
                self.waiting += 1
                try:
                    room = self._cond.wait_for(lambda: self.used + n <= self.limit,
                                               timeout=self.wait_s)
                finally:
                    self.waiting -= 1
                if not room:
                    raise DecodeBusy(f"{name}: the server has been decoding other large images "
                                     f"for {self.wait_s:.0f} s; retry in a few seconds")
            self.used += n
        try:
            yield
        finally:
            with self._cond:
                self.used -= n
                self._cond.notify_all()


BUDGET = DecodeBudget()


def decoded_bytes(mode: str, width: int, height: int) -> int:
    """What PIL holds for an image of this mode once decoded, plus its gray copy."""
    per_pixel = {"1": 1, "L": 1, "P": 1, "I;16": 2, "I;16B": 2, "I;16L": 2, "I;16N": 2}
    return width * height * (per_pixel.get(mode, 4) + 1)


def _png_raw_size(width: int, height: int, depth: int, colour: int, interlace: int) -> int:
    """Bytes a PNG's filtered rows inflate to (one filter byte per row; Adam7 has 7 passes)."""
    bits = {0: 1, 2: 3, 3: 1, 4: 2, 6: 4}.get(colour, 4) * depth
    passes = ([(0, 0, 8, 8), (4, 0, 8, 8), (0, 4, 4, 8), (2, 0, 4, 4), (0, 2, 2, 4),
               (1, 0, 2, 2), (0, 1, 1, 2)] if interlace else [(0, 0, 1, 1)])
    total = 0
    for x0, y0, dx, dy in passes:
        w, h = -(-(width - x0) // dx), -(-(height - y0) // dy)
        if w > 0 and h > 0:
            total += h * (1 + -(-w * bits // 8))
    return total


def check_png_rows(data: bytes, name: str) -> None:
    """Refuse a PNG whose image data holds fewer rows than its header says: PIL decodes such a
    file (its zlib stream is properly closed) with the missing rows black. The data is inflated
    in bounded pieces and thrown away, so this costs time, not memory."""
    pos, need, got, z = 8, None, 0, zlib.decompressobj()
    try:
        while pos + 8 <= len(data) and not z.eof:
            n, kind = struct.unpack(">I4s", data[pos:pos + 8])
            body, pos = data[pos + 8:pos + 8 + n], pos + 12 + n
            if kind == b"IHDR" and len(body) >= 13:
                w, h, depth, colour, _, _, interlace = struct.unpack(">IIBBBBB", body[:13])
                need = _png_raw_size(w, h, depth, colour, interlace)
            elif kind == b"IDAT" and need is not None:
                while body and got < need:
                    got += len(z.decompress(body, 2**20))
                    body = z.unconsumed_tail
                if got >= need:
                    return
            elif kind == b"IEND":
                break
    except zlib.error as exc:
        raise UploadError(f"{name}: the image data is damaged ({exc}); export it again and "
                          "upload the new file") from exc
    if need is not None and got < need:
        raise UploadError(f"{name}: the image data ends early: it holds {got / need:.0%} of the "
                          "rows its header promises (a truncated or badly written PNG); export "
                          "it again and upload the new file")


def _open_checked(data: bytes, name: str) -> Image.Image:
    """Open an image and check its header (format, size, frames, decoded size) without
    decoding the pixels, turning every PIL failure into a clear UploadError."""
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
            if min(w, h) < MIN_SIDE:
                raise UploadError(f"{name}: {w}x{h} pixels is too small; views need at least "
                                  f"{MIN_SIDE} pixels on each side")
            if getattr(img, "n_frames", 1) > 1 or getattr(img, "is_animated", False):
                raise UploadError(f"{name}: animated or multi-page images are not accepted; "
                                  "upload each view as a single still image")
    except UploadError:
        raise
    except Exception as exc:
        raise _pil_error(exc, name, data[:12]) from exc
    if fmt == "PNG":
        check_png_rows(data, name)
    return img


def _pil_error(exc: Exception, name: str, head: bytes = b"") -> UploadError:
    """PIL's failure in the app's words; ``head``, the file's first bytes, tells a damaged file
    of an accepted format from one that is not an image at all."""
    if isinstance(exc, (Image.DecompressionBombError, Image.DecompressionBombWarning)):
        # PIL's own bomb check, which fires at opening, before the app's smaller limit is read
        size = re.search(r"\((\d+) pixels\)", str(exc))
        what = f"{int(size.group(1)):,} pixels is" if size else "the image has"
        return UploadError(f"{name}: {what} more than the limit of {MAX_PIXELS:,} pixels; "
                           "downscale the image and upload again")
    if isinstance(exc, Image.UnidentifiedImageError):
        fmt = _signature(head)
        if fmt:  # it starts as one of the accepted formats, but its header does not read
            return UploadError(f"{name}: a damaged {fmt} file: its header cannot be read (a "
                               "bad checksum, or the file was cut short); export it again and "
                               "upload the new file")
        return UploadError(f"{name}: not an image file (or a format the app cannot read); "
                           "upload PNG, JPEG, WebP, BMP or TIFF")
    if isinstance(exc, (OSError, SyntaxError, ValueError, struct.error, EOFError)):
        return UploadError(f"{name}: the image is damaged or truncated ({exc}); export it "
                           "again and upload the new file")
    return UploadError(f"{name}: the image cannot be read ({type(exc).__name__}: {exc}); "
                       "save it as an 8-bit or 16-bit PNG and upload again")


SIGNATURES = ((b"\x89PNG\r\n\x1a\n", "PNG"), (b"\xff\xd8\xff", "JPEG"), (b"II*\x00", "TIFF"),
              (b"MM\x00*", "TIFF"))


def _signature(head: bytes) -> str | None:
    """The accepted format whose signature a file's first bytes are, if any."""
    if head[:4] == b"RIFF" and head[8:12] == b"WEBP":
        return "WebP"
    if head[:2] == b"BM" and head[6:10] == b"\0\0\0\0":  # "BM", the size, 4 reserved zeros
        return "BMP"
    return next((fmt for sig, fmt in SIGNATURES if head.startswith(sig)), None)


def _reduction(w: int, h: int) -> int:
    """The integer factor that brings the longest side to WORK_SIDE or less (keeping the
    shortest at MIN_SIDE or more)."""
    return max(1, min(math.ceil(max(w, h) / WORK_SIDE), min(w, h) // MIN_SIDE))


def lean_gray(img: Image.Image) -> np.ndarray:
    """``to_gray`` of a decoded image, band of rows by band of rows (the same pixels, without
    whole-image temporaries), then reduced by ``_reduction`` (box filter)."""
    ImageOps.exif_transpose(img, in_place=True)
    w, h = img.size
    if img.mode == "L" and "transparency" not in img.info and w * h <= BAND_PIXELS and \
            _reduction(w, h) == 1:  # 8-bit gray in one band (the API's views): to_gray's pixels
        return np.array(img, dtype=np.uint8)
    step = max(1, BAND_PIXELS // w)
    gray = np.empty((h, w), dtype=np.uint8)
    for y in range(0, h, step):
        gray[y:y + step] = to_gray(img.crop((0, y, w, min(h, y + step))))
    k = _reduction(w, h)
    if k > 1:
        gray = np.asarray(Image.fromarray(gray).reduce(k), dtype=np.uint8)
    return gray


def decode_gray(img: Image.Image, name: str) -> np.ndarray:
    """Decode an opened, checked image into gray, within the decode budget."""
    k = _reduction(*img.size)
    try:
        if k > 1 and img.format == "JPEG":  # the decoder itself reduces by 2, 4 or 8
            img.draft(img.mode, (-(-img.size[0] // k), -(-img.size[1] // k)))
        with BUDGET.hold(decoded_bytes(img.mode, *img.size), name):
            img.load()
            try:
                return lean_gray(img)
            finally:
                img.close()  # the decoded pixels go before the next view is decoded
    except UploadError:
        raise
    except Exception as exc:  # PIL's failures, and modes it can open but not convert
        raise _pil_error(exc, name) from exc


def read_view(path: str | os.PathLike, name: str | None = None) -> View:
    """Read and check one uploaded file; raises UploadError."""
    name = name or _name(path)
    try:
        size = os.path.getsize(path)
    except OSError as exc:
        raise UploadError(f"{name}: the upload cannot be read ({exc}); upload it again") from exc
    check_size(size, name)
    return view_of_bytes(Path(path).read_bytes(), name)


def check_size(size: int, name: str) -> None:
    """Refuse an empty file or one past MAX_FILE_BYTES, before it is read."""
    if size == 0:
        raise UploadError(f"{name}: the file is empty; upload an image")
    if size > MAX_FILE_BYTES:
        raise UploadError(f"{name}: {size / 2**20:.1f} MB is more than the limit of "
                          f"{MAX_FILE_BYTES // 2**20} MB per view; compress or downscale it")


def view_of_bytes(data: bytes, name: str) -> View:
    """Check one uploaded file's bytes (as ``read_view`` does a file's); raises UploadError."""
    check_size(len(data), name)
    img = _open_checked(data, name)
    (w, h), fmt, mode = img.size, img.format, img.mode
    gray = decode_gray(img, name)
    return View(name=name, data=data, ext=FORMATS[fmt], gray=gray, mode=mode, width=w, height=h)


def gray_of_file(path: str | os.PathLike) -> np.ndarray:
    """A stored view as 8-bit gray, read exactly as an upload is (the same reduction)."""
    return read_view(path).gray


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
    """Check a whole upload (1..12 views, in upload order); raises UploadError for the first
    fault. Views are decoded one after the other."""
    paths = _paths_of(files)
    check_count(len(paths))
    return [read_view(p) for p in paths]


def check_count(n: int) -> None:
    """Refuse fewer than MIN_VIEWS or more than MAX_VIEWS views."""
    if n < MIN_VIEWS:
        raise UploadError("no views: upload 1 to 12 images of the object (or pick an example)")
    if n > MAX_VIEWS:
        raise UploadError(f"{n} views is too many: upload at most {MAX_VIEWS} views of "
                          "one object")


def common_size(grays: list[np.ndarray]) -> np.ndarray:
    """Views as one (V, S, S) uint8 array: centre-cropped to squares, resized to the smallest
    side."""
    from ..data.dataset_io import square_resize

    side = min(min(g.shape) for g in grays)
    return np.stack([square_resize(g, side) for g in grays])
