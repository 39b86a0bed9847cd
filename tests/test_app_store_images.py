"""The app's SQLite store (migrations, WAL, transactions, content addressing) and upload checks."""

from __future__ import annotations

import sqlite3

import pytest
from app_support import image_bytes, write
from PIL import Image

from grasp_demo.app import images as I
from grasp_demo.app.store import MIGRATIONS, Store


def test_migrations_run_once_and_are_recorded(tmp_path) -> None:
    s = Store(tmp_path)
    assert s.schema_version() == len(MIGRATIONS)
    assert Store(tmp_path).migrate() == []  # reopening applies nothing new
    names = [r["name"] for r in s.query("SELECT name FROM migrations ORDER BY number")]
    assert names == [m[0] for m in MIGRATIONS]
    assert s.query("PRAGMA journal_mode")[0][0] == "wal"
    assert s.integrity_check() == "ok"


def test_transaction_rolls_back_and_reraises(tmp_path) -> None:
    s = Store(tmp_path)
    with pytest.raises(RuntimeError):
        with s.transaction() as con:
            con.execute("INSERT INTO settings (key, value) VALUES ('x', '1')")
            raise RuntimeError("boom")
    assert s.query("SELECT * FROM settings WHERE key = 'x'") == []
    with pytest.raises(sqlite3.IntegrityError):  # a failing statement also leaves nothing
        with s.transaction() as con:
            con.execute("INSERT INTO settings (key, value) VALUES ('y', '1')")
            con.execute("INSERT INTO settings (key, value) VALUES ('y', '2')")
    assert s.query("SELECT * FROM settings WHERE key = 'y'") == []


def test_views_are_content_addressed_and_stored_once(tmp_path) -> None:
    s = Store(tmp_path)
    data = image_bytes()
    with s.transaction() as con:
        a = s.put_view(con, data, ext=".png", width=40, height=30, mode="L")
        b = s.put_view(con, data, ext=".png", width=40, height=30, mode="L")
    assert a == b
    files = [p for p in (tmp_path / "views").rglob("*") if p.is_file()]
    assert len(files) == 1 and files[0].name == f"{a}.png" and files[0].read_bytes() == data
    assert not list((tmp_path / "views").rglob("*.tmp"))  # temp file renamed away


@pytest.mark.parametrize("fmt,mode", [("PNG", "L"), ("PNG", "RGB"), ("PNG", "RGBA"),
                                      ("PNG", "P"), ("PNG", "I;16"), ("JPEG", "L"),
                                      ("JPEG", "RGB"), ("WEBP", "RGB"), ("BMP", "RGB"),
                                      ("TIFF", "L"), ("TIFF", "I;16")])
def test_accepted_formats_and_modes(tmp_path, fmt, mode) -> None:
    path = write(tmp_path / f"v.{fmt.lower()}", image_bytes(fmt, mode))
    v = I.read_view(path)
    assert v.gray.dtype.name == "uint8" and v.gray.shape == (30, 40)
    assert v.gray.max() > 200 and v.gray.min() < 60  # the square and the dark corner survive


def _gray_through_to_gray(data: bytes):
    """The reference reduction: the dataset reader's ``to_gray`` of the whole decoded image."""
    import io

    from grasp_demo.data.dataset_io import to_gray
    with Image.open(io.BytesIO(data)) as img:
        img.load()
        return to_gray(img)


def _exif_rotated_gray_png() -> bytes:
    import io
    exif = Image.Exif()
    exif[0x0112] = 6  # Orientation: rotate 90 degrees clockwise to display
    buf = io.BytesIO()
    Image.open(io.BytesIO(image_bytes())).save(buf, format="PNG", exif=exif)
    return buf.getvalue()


@pytest.mark.parametrize("case", ["gray", "gray-transparency", "gray-exif", "rgb"])
def test_an_8_bit_gray_view_taken_as_it_is_has_the_pixels_of_the_general_path(case) -> None:
    # 8-bit gray without transparency or rotation (what the API and the generator send) skips
    # the band-by-band conversion; the others take it. Both give to_gray's pixels.
    data = {"gray": lambda: image_bytes(size=(128, 128)),
            "gray-transparency": lambda: image_bytes(size=(64, 48), transparency=250),
            "gray-exif": _exif_rotated_gray_png,
            "rgb": lambda: image_bytes(mode="RGB", size=(50, 40))}[case]()
    got = I.view_of_bytes(data, "v.png").gray
    want = _gray_through_to_gray(data)
    assert got.dtype == want.dtype and got.shape == want.shape
    assert (got == want).all()
    if case == "gray-exif":
        assert got.shape == (40, 30)  # rotated as a viewer shows it
    if case == "gray-transparency":
        assert (got == 0).any()  # the transparent square composited over black


def _err(tmp_path, files) -> str:
    with pytest.raises(I.UploadError) as info:
        I.read_views(files)
    return str(info.value)


def test_bad_uploads_have_clear_messages(tmp_path, monkeypatch) -> None:
    good = write(tmp_path / "ok.png", image_bytes())
    assert "no views" in _err(tmp_path, [])
    assert "13 views is too many" in _err(tmp_path, [good] * 13)
    text = write(tmp_path / "notes.png", b"this is not an image at all")
    assert "notes.png: not an image" in _err(tmp_path, [text])
    for fmt, head in (("PNG", image_bytes()[:16]), ("JPEG", image_bytes("JPEG")[:3] + b"\0" * 9),
                      ("WebP", b"RIFF\0\0\0\0WEBPjunk")):  # the signature, then a broken header
        bad = write(tmp_path / f"bad.{fmt.lower()}", head + b"\xff" * 64)
        assert f"a damaged {fmt} file: its header cannot be read" in _err(tmp_path, [bad]), fmt
    trunc = write(tmp_path / "cut.png", image_bytes(size=(200, 200))[:300])
    assert "cut.png" in _err(tmp_path, [trunc]) and "truncated" in _err(tmp_path, [trunc])
    gif = tmp_path / "anim.gif"
    Image.new("L", (20, 20)).save(gif, save_all=True, append_images=[Image.new("L", (20, 20), 99)])
    assert "GIF format is not accepted" in _err(tmp_path, [str(gif)])
    frames = [Image.new("RGB", (20, 20), c) for c in ("red", "blue")]
    apng = tmp_path / "anim.png"
    frames[0].save(apng, save_all=True, append_images=frames[1:])
    assert "animated" in _err(tmp_path, [str(apng)])
    empty = write(tmp_path / "empty.png", b"")
    assert "empty" in _err(tmp_path, [empty])
    monkeypatch.setattr(I, "MAX_PIXELS", 1000)
    assert "pixels is more than the limit" in _err(tmp_path, [good])
    monkeypatch.setattr(I, "MAX_FILE_BYTES", 10)
    assert "MB is more than the limit" in _err(tmp_path, [good])


def test_decompression_bomb_is_refused_before_decoding(tmp_path) -> None:
    # 20000 x 20000 = 400 MP of zeros compresses to a few hundred kB; PIL must never decode it.
    bomb = tmp_path / "bomb.png"
    Image.new("1", (20000, 20000)).save(bomb, optimize=True)
    with pytest.raises(I.UploadError, match="bomb.png: 400,000,000 pixels is more than the "
                                             "limit of 40,000,000 pixels; downscale"):
        I.read_views([str(bomb)])  # PIL's own check fires first, in the app's words


def test_common_size_crops_to_squares() -> None:
    import numpy as np
    out = I.common_size([np.zeros((30, 40), np.uint8), np.zeros((64, 64), np.uint8)])
    assert out.shape == (2, 30, 30)


def test_the_decode_budget_refuses_rather_than_queue_without_end() -> None:
    import threading
    import time
    budget = I.DecodeBudget(limit=10, max_waiting=1, wait_s=30)
    order: list[str] = []
    with budget.hold(10):  # another request's large view is being decoded
        waiter = threading.Thread(target=lambda: order.append(_held(budget, 5)))
        waiter.start()
        deadline = time.monotonic() + 10
        while budget.waiting < 1 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert budget.waiting == 1
        t0 = time.monotonic()
        with pytest.raises(I.DecodeBusy, match="v.png: the server is decoding other large "
                                               r"images \(1 more wait\); retry"):
            with budget.hold(5, "v.png"):
                pass
        assert time.monotonic() - t0 < 1  # at once, not behind the two before it
        assert order == []
    waiter.join(10)
    assert order == ["held"] and budget.used == 0 and budget.waiting == 0
    with budget.hold(3):  # room: no wait at all, whatever max_waiting says
        with budget.hold(7):
            assert budget.used == 10
    short = I.DecodeBudget(limit=10, max_waiting=4, wait_s=0.2)
    with short.hold(10):
        t0 = time.monotonic()
        with pytest.raises(I.DecodeBusy, match="retry in a few seconds"):
            with short.hold(1):
                pass
        assert 0.15 < time.monotonic() - t0 < 5
    assert short.used == 0 and short.waiting == 0


def _held(budget, n: int) -> str:
    with budget.hold(n):
        return "held"
