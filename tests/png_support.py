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


def png_bytes(width: int, height: int, *, rows: int | None = None, depth: int = 8,
              colour: int = 0, value: int = 0) -> bytes:
    """A PNG whose header says ``width`` x ``height`` and whose (properly closed) zlib stream
    holds ``rows`` rows (default: all of them), every sample byte set to ``value``."""
    rows = height if rows is None else rows
    row = b"\0" + bytes([value]) * (width * CHANNELS[colour] * depth // 8)
    z = zlib.compressobj(9)
    body = b"".join(z.compress(row) for _ in range(rows)) + z.flush()
    ihdr = struct.pack(">IIBBBBB", width, height, depth, colour, 0, 0, 0)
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
