"""The generator's PNG encoder: any reader gets the pixels back, and bad arrays are refused."""

from __future__ import annotations

import io
import zlib

import numpy as np
import pytest
from PIL import Image

from grasp_demo.data.generate import make_scene
from grasp_demo.data.png import encode_gray


def _decoded(png: bytes) -> np.ndarray:
    with Image.open(io.BytesIO(png)) as img:
        assert img.format == "PNG" and img.mode == "L"
        img.load()  # checks every chunk's CRC and the deflate stream's end
        return np.asarray(img)


@pytest.mark.parametrize("shape", [(1, 1), (1, 9), (7, 1), (5, 3), (128, 128), (33, 200)])
def test_pillow_reads_back_the_same_pixels(shape: tuple[int, int]) -> None:
    rng = np.random.default_rng(sum(shape))
    for image in (rng.integers(0, 256, size=shape, dtype=np.uint8),
                  np.zeros(shape, np.uint8), np.full(shape, 255, np.uint8),
                  np.tile(np.arange(shape[1], dtype=np.uint8) * 37, (shape[0], 1))):
        got = _decoded(encode_gray(image))
        assert got.shape == shape and np.array_equal(got, image)


def test_a_rendered_scene_round_trips_and_is_no_larger_than_pillow_level_1() -> None:
    _, views = make_scene(3, 5, n_views=6, size=128)
    ours, pillows = 0, 0
    for view in views:
        png = encode_gray(view)
        assert np.array_equal(_decoded(png), view)
        buf = io.BytesIO()
        Image.fromarray(view).save(buf, format="PNG", compress_level=1)
        ours, pillows = ours + len(png), pillows + len(buf.getvalue())
    assert ours < 1.1 * pillows  # Sub rows, Huffman only: about as small as Pillow's level 1


def test_the_stream_is_a_valid_png_with_one_idat() -> None:
    image = np.arange(12, dtype=np.uint8).reshape(3, 4)
    png = encode_gray(image)
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    pos, tags = 8, []
    while pos < len(png):
        n = int.from_bytes(png[pos:pos + 4], "big")
        tag, data = png[pos + 4:pos + 8], png[pos + 8:pos + 8 + n]
        assert int.from_bytes(png[pos + 8 + n:pos + 12 + n], "big") == zlib.crc32(tag + data)
        tags.append(tag)
        pos += 12 + n
    assert tags == [b"IHDR", b"IDAT", b"IEND"]
    rows = zlib.decompress(png[8 + 12 + 13 + 8:][:int.from_bytes(png[33:37], "big")])
    assert len(rows) == 3 * (4 + 1) and rows[0] == 1  # a filter byte a row: Sub


@pytest.mark.parametrize("bad", [np.zeros((2, 3, 3), np.uint8), np.zeros((4, 4), np.float32),
                                 np.zeros((0, 4), np.uint8), np.zeros(5, np.uint8)])
def test_anything_but_a_non_empty_2d_uint8_array_is_refused(bad: np.ndarray) -> None:
    with pytest.raises(ValueError, match="non-empty \\(H, W\\) uint8"):
        encode_gray(bad)
