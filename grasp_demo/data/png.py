"""A fast PNG encoder for 8-bit grayscale views: what the generator writes.

Pillow tries every row filter on every row and picks one, which takes three quarters of its
encoding time here; a rendered view's noise leaves little for LZ77 matches to find either. This
encoder gives every row the Sub filter (each byte less its left neighbour, one numpy operation for
the whole view) and deflates with Huffman coding alone: three to four times faster than Pillow at
level 1, and files about as small. Any PNG reader reads them (Pillow does so in the tests); the
pixels are the same whatever the encoding.
"""

from __future__ import annotations

import struct
import zlib

import numpy as np

SIGNATURE = b"\x89PNG\r\n\x1a\n"
SUB = 1  # PNG's row filter 1: each byte minus the byte to its left (mod 256)


def _chunk(tag: bytes, data: bytes) -> bytes:
    return (struct.pack(">I", len(data)) + tag + data
            + struct.pack(">I", zlib.crc32(data, zlib.crc32(tag))))


def encode_gray(image: np.ndarray) -> bytes:
    """A PNG file of a (H, W) uint8 image (8-bit grayscale, no interlace)."""
    if image.ndim != 2 or image.dtype != np.uint8 or 0 in image.shape:
        raise ValueError(f"a PNG view must be a non-empty (H, W) uint8 array, got "
                         f"{image.dtype} {image.shape}")
    h, w = image.shape
    rows = np.empty((h, w + 1), dtype=np.uint8)
    rows[:, 0] = SUB
    rows[:, 1] = image[:, 0]
    np.subtract(image[:, 1:], image[:, :-1], out=rows[:, 2:])  # uint8: wraps mod 256
    deflate = zlib.compressobj(1, zlib.DEFLATED, 15, 8, zlib.Z_HUFFMAN_ONLY)
    data = deflate.compress(rows.tobytes()) + deflate.flush()
    header = struct.pack(">IIBBBBB", w, h, 8, 0, 0, 0, 0)  # 8 bits, grayscale, deflate, no lace
    return SIGNATURE + _chunk(b"IHDR", header) + _chunk(b"IDAT", data) + _chunk(b"IEND", b"")
