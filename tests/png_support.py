"""PNG files written chunk by chunk, for the upload-limit tests: decompression bombs (a huge
all-zero image in a few kilobytes) and streams that end early (fewer rows than the header says)."""

from __future__ import annotations

import struct
import zlib
from pathlib import Path

CHANNELS = {0: 1, 2: 3, 3: 1, 4: 2, 6: 4}  # PNG colour type -> samples per pixel


def _chunk(kind: bytes, body: bytes) -> bytes:
    return (struct.pack(">I", len(body)) + kind + body
            + struct.pack(">I", zlib.crc32(kind + body) & 0xFFFFFFFF))


ADAM7 = [(0, 0, 8, 8), (4, 0, 8, 8), (0, 4, 4, 8), (2, 0, 4, 4), (0, 2, 2, 4), (1, 0, 2, 2),
         (0, 1, 1, 2)]  # (x0, y0, dx, dy) of each pass


def _scanlines(width: int, height: int, interlace: bool) -> list[int]:
    """The pixel count of each scanline, in file order."""
    if not interlace:
        return [width] * height
    out = []
    for x0, y0, dx, dy in ADAM7:
        w, h = -(-(width - x0) // dx), -(-(height - y0) // dy)
        if w > 0 and h > 0:
            out += [w] * h
    return out


def png_bytes(width: int, height: int, *, rows: int | None = None, depth: int = 8,
              colour: int = 0, value: int = 0, interlace: bool = False) -> bytes:
    """A PNG whose header says ``width`` x ``height`` and whose (properly closed) zlib stream
    holds ``rows`` scanlines (default: all of them; interlaced files count those of every
    pass), every sample byte set to ``value``."""
    lines = _scanlines(width, height, interlace)
    lines = lines if rows is None else lines[:rows]
    z = zlib.compressobj(9)
    body = b"".join(z.compress(b"\0" + bytes([value]) * (n * CHANNELS[colour] * depth // 8))
                    for n in lines) + z.flush()
    ihdr = struct.pack(">IIBBBBB", width, height, depth, colour, 0, 0, int(interlace))
    return (b"\x89PNG\r\n\x1a\n" + _chunk(b"IHDR", ihdr) + _chunk(b"IDAT", body)
            + _chunk(b"IEND", b""))


def zero_16bit_views(folder: Path, n: int = 12, side: int = 6300) -> list[str]:
    """``n`` all-zero 16-bit gray PNGs of ``side`` x ``side`` pixels (77 KB each at 6300)."""
    folder.mkdir(parents=True, exist_ok=True)
    data = png_bytes(side, side, depth=16)
    paths = []
    for k in range(n):  # distinct names; the same bytes (the store keeps one copy)
        p = folder / f"zero{k:02d}.png"
        p.write_bytes(data)
        paths.append(str(p))
    return paths
