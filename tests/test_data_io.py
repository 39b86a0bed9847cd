"""§6 dataset format: round trip, strict reading, image modes, atomic and safe writing."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from grasp_demo.data.dataset_io import (
    MANIFEST,
    DatasetError,
    Record,
    load_dataset,
    load_views,
    read_manifest,
    record_from_dict,
    to_gray,
    write_dataset,
)

EDGE, FLIP = "reach:top slide:edge edge-grasp", "reach:top flip close:pinch"


def _record(i: int, n_views: int = 3) -> Record:
    return Record(id=f"s{i:06d}", views=[],
                  azimuth_deg=[360.0 * k / n_views for k in range(n_views)],
                  label=EDGE.split(), valid={EDGE: 0.75, FLIP: 0.25},
                  scene={"shape": "box", "w": 0.07, "l": 0.16, "h": 0.012, "yaw_deg": 33.0,
                         "e": 0.1167, "g": None, "seed": i})


def _items(n: int, n_views: int = 3, size: int = 24, seed: int = 0):
    rng = np.random.default_rng(seed)
    return [(_record(i, n_views), rng.integers(0, 256, (n_views, size, size), dtype=np.uint8))
            for i in range(n)]


@pytest.fixture()
def dataset(tmp_path: Path) -> Path:
    out = tmp_path / "ds"
    write_dataset(out, _items(3))
    return out


def _rewrite_line(ds: Path, lineno: int, text: str) -> None:
    lines = (ds / MANIFEST).read_text().splitlines()
    lines[lineno - 1] = text
    (ds / MANIFEST).write_text("\n".join(lines) + "\n")


def _edit_line(ds: Path, lineno: int, **changes) -> None:
    obj = json.loads((ds / MANIFEST).read_text().splitlines()[lineno - 1])
    obj.update(changes)
    _rewrite_line(ds, lineno, json.dumps(obj))


def test_round_trip_is_exact(tmp_path: Path) -> None:
    items = _items(4, n_views=5, size=20)
    written = write_dataset(tmp_path / "ds", items)
    records, views = load_dataset(tmp_path / "ds")
    assert records == written
    assert [r.views for r in records][0] == [f"s000000/v{k:02d}.png" for k in range(5)]
    for (rec, original), got, back in zip(items, views, records):
        assert got.dtype == np.uint8 and got.shape == (5, 20, 20)
        np.testing.assert_array_equal(got, original)
        assert (back.label, back.valid, back.scene) == (rec.label, rec.valid, rec.scene)
    assert sorted(p.name for p in (tmp_path / "ds").iterdir()) == \
        [MANIFEST] + [f"s{i:06d}" for i in range(4)]


def test_manifest_keys_follow_spec_order(dataset: Path) -> None:
    first = json.loads((dataset / MANIFEST).read_text().splitlines()[0])
    assert list(first) == ["id", "views", "azimuth_deg", "label", "valid", "scene"]
    unlabelled = Record(id="x", views=["x/v00.png"], azimuth_deg=[0.0])
    assert list(json.loads(unlabelled.to_json())) == ["id", "views", "azimuth_deg"]


def test_unlabelled_and_unknown_keys_are_read(dataset: Path) -> None:
    obj = json.loads((dataset / MANIFEST).read_text().splitlines()[1])
    for key in ("label", "valid", "scene"):
        obj.pop(key)
    obj["photographer"] = "someone"  # readers ignore keys they do not know
    _rewrite_line(dataset, 2, json.dumps(obj))
    rec = read_manifest(dataset)[1]
    assert (rec.label, rec.valid, rec.scene) == (None, None, None)
    assert rec.id == "s000001" and len(rec.views) == 3


def test_blank_lines_hold_no_scene(dataset: Path) -> None:
    text = (dataset / MANIFEST).read_text()
    (dataset / MANIFEST).write_text(text.replace("\n", "\n\n", 1) + "\n")
    assert [r.id for r in read_manifest(dataset)] == ["s000000", "s000001", "s000002"]


@pytest.mark.parametrize("line, message", [
    ('{"id": "s000001", "views": [', "not valid JSON"),
    ('["not", "an", "object"]', "must be a JSON object"),
    ('{"id": 7, "views": ["s000001/v00.png"], "azimuth_deg": [0]}', "'id'"),
    ('{"id": "s000001", "views": "s000001/v00.png", "azimuth_deg": [0]}', "'views'"),
    ('{"id": "s000001", "views": ["s000001/v00.png"], "azimuth_deg": ["0"]}', "'azimuth_deg'"),
    ('{"id": "s000001", "views": ["s000001/v00.png"], "azimuth_deg": [0, 90]}', "1 views but 2"),
    ('{"id": "s000001", "views": ["/etc/passwd"], "azimuth_deg": [0]}', "must be relative"),
    ('{"id": "s000001", "views": ["../x.png"], "azimuth_deg": [0]}', "must be relative"),
])
def test_malformed_line_names_file_and_line(dataset: Path, line: str, message: str) -> None:
    _rewrite_line(dataset, 2, line)
    with pytest.raises(DatasetError, match=message) as err:
        read_manifest(dataset)
    assert f"{dataset / MANIFEST}:2:" in str(err.value)


@pytest.mark.parametrize("changes, message", [
    ({"label": ["reach:top", "grab"]}, r"unknown token.*grab"),
    ({"label": "reach:top close:power"}, "'label' must be a list"),
    ({"label": []}, "label is empty"),
    ({"valid": {"reach:top teleport": 1.0}, "label": None}, r"unknown token.*teleport"),
    ({"valid": {EDGE: "0.5", FLIP: 0.5}}, "must be a number"),
    ({"valid": {EDGE: 0.5, FLIP: 0.1}}, "sum to 0.6"),
    ({"valid": {"reach:top  fail": 1.0}, "label": None}, "one space"),
    ({"valid": {FLIP: 1.0}}, "not in the valid set"),
    ({"scene": {"w": "wide"}}, "scene.w must be a number"),
    ({"scene": {"g": "none"}}, "scene.g must be a number or null"),
    ({"label": ["reach:top"] * 9, "valid": None}, "at most 8"),
])
def test_bad_labels_name_file_and_line(dataset: Path, changes: dict, message: str) -> None:
    _edit_line(dataset, 3, **changes)
    with pytest.raises(DatasetError, match=message) as err:
        read_manifest(dataset)
    assert f"{dataset / MANIFEST}:3:" in str(err.value)


def test_missing_image_names_file_line_and_path(dataset: Path) -> None:
    (dataset / "s000002" / "v01.png").unlink()
    with pytest.raises(DatasetError) as err:
        read_manifest(dataset)
    text = str(err.value)
    assert f"{dataset / MANIFEST}:3:" in text and "s000002/v01.png" in text and "missing" in text
    rec = read_manifest(dataset, check_images=False)[2]  # the manifest itself is fine
    with pytest.raises(DatasetError, match="s000002/v01.png.*missing"):
        load_views(dataset, rec)


def test_duplicate_id_and_empty_or_absent_manifest(dataset: Path, tmp_path: Path) -> None:
    first = (dataset / MANIFEST).read_text().splitlines()[0]
    _rewrite_line(dataset, 3, first)
    with pytest.raises(DatasetError, match=r":3: id 's000000' already used on line 1"):
        read_manifest(dataset)
    (dataset / MANIFEST).write_text("\n")
    with pytest.raises(DatasetError, match="no scenes"):
        read_manifest(dataset)
    with pytest.raises(DatasetError, match="no manifest"):
        read_manifest(tmp_path / "nowhere")


def test_unreadable_image_names_the_path(dataset: Path) -> None:
    bad = dataset / "s000000" / "v02.png"
    bad.write_bytes(b"this is not a PNG")
    rec = read_manifest(dataset)[0]
    with pytest.raises(DatasetError, match="cannot read image") as err:
        load_views(dataset, rec)
    assert str(bad) in str(err.value)


def test_mixed_sizes_are_an_error_unless_resized(dataset: Path) -> None:
    Image.new("L", (40, 30), 200).save(dataset / "s000001" / "v01.png")
    rec = read_manifest(dataset)[1]
    with pytest.raises(DatasetError, match=r"v01.png: view is 40x30 but .*v00.png is 24x24"):
        load_views(dataset, rec)
    views = load_views(dataset, rec, size=16)
    assert views.shape == (3, 16, 16) and views.dtype == np.uint8
    assert np.all(views[1] == 200)  # centre crop of a uniform image stays uniform


def test_any_image_mode_becomes_8_bit_gray() -> None:
    rgb = np.zeros((4, 4, 3), np.uint8)
    rgb[..., 0] = 255  # pure red: ITU-R 601 luma 0.299 -> 76
    assert np.all(to_gray(Image.fromarray(rgb)) == 76)
    g16 = np.full((4, 4), 65535, np.uint16)
    g16[0, 0] = 257 * 100
    out = to_gray(Image.fromarray(g16))
    assert out.dtype == np.uint8 and out[0, 0] == 100 and out[1, 1] == 255
    rgba = np.dstack([np.full((4, 4, 3), 200, np.uint8), np.full((4, 4), 128, np.uint8)])
    assert np.all(to_gray(Image.fromarray(rgba)) == 100)  # alpha over black: 200 * 128/255
    pal = Image.fromarray(np.full((4, 4), 90, np.uint8)).convert("P")
    assert np.all(to_gray(pal) == 90)


def test_failed_write_leaves_nothing(tmp_path: Path) -> None:
    def scenes():
        items = _items(5)
        yield from items[:3]
        raise RuntimeError("renderer crashed")

    with pytest.raises(RuntimeError, match="renderer crashed"):
        write_dataset(tmp_path / "ds", scenes())
    assert list(tmp_path.iterdir()) == []  # neither the dataset nor its temporary folder


def test_interrupted_write_leaves_nothing(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    calls = []
    real_write = Path.write_bytes

    def write_bytes(self, data):
        calls.append(1)
        if len(calls) == 7:  # the third scene's first view
            raise KeyboardInterrupt
        return real_write(self, data)

    monkeypatch.setattr(Path, "write_bytes", write_bytes)
    with pytest.raises(KeyboardInterrupt):
        write_dataset(tmp_path / "ds", _items(5))
    assert list(tmp_path.iterdir()) == []


def test_bad_scene_is_refused_before_anything_is_written(tmp_path: Path) -> None:
    rec, views = _items(1)[0]
    cases = [
        ((Record("a/b", [], [0.0]), views[:1]), "names a folder"),
        ((rec, views.astype(np.float32)), "uint8 array"),
        ((rec, views[:2]), "2 views but 3 azimuths"),
        ((Record("x", [], [0.0], label=["reach:top", "grab"]), views[:1]), "unknown token"),
    ]
    for item, message in cases:
        with pytest.raises(DatasetError, match=message):
            write_dataset(tmp_path / "ds", [item])
        assert list(tmp_path.iterdir()) == []
    with pytest.raises(DatasetError, match="appears twice"):
        write_dataset(tmp_path / "ds", [(rec, views), (rec, views)])
    with pytest.raises(DatasetError, match="no scenes"):
        write_dataset(tmp_path / "ds", [])
    assert list(tmp_path.iterdir()) == []


def test_existing_folders_are_protected(tmp_path: Path) -> None:
    out = tmp_path / "ds"
    write_dataset(out, _items(2, seed=1))
    before = (out / MANIFEST).read_bytes()
    with pytest.raises(DatasetError, match="exists and is not empty"):
        write_dataset(out, _items(3))
    assert (out / MANIFEST).read_bytes() == before
    write_dataset(out, _items(3, seed=2), overwrite=True)  # a dataset may be replaced on request
    assert len(read_manifest(out)) == 3
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds"]  # no old or temporary folder left

    user = tmp_path / "home"
    user.mkdir()
    (user / "thesis.tex").write_text("precious")
    with pytest.raises(DatasetError, match="not a dataset"):
        write_dataset(user, _items(1), overwrite=True)
    assert (user / "thesis.tex").read_text() == "precious"

    (tmp_path / "empty").mkdir()  # an empty folder is fine
    write_dataset(tmp_path / "empty", _items(1))
    assert len(read_manifest(tmp_path / "empty")) == 1
    (tmp_path / "file").write_text("x")
    with pytest.raises(DatasetError, match="not a folder"):
        write_dataset(tmp_path / "file", _items(1), overwrite=True)


def test_record_from_dict_accepts_the_spec_example() -> None:
    example = {"id": "s000042",
               "views": [f"s000042/v{k:02d}.png" for k in range(6)],
               "azimuth_deg": [0, 60, 120, 180, 240, 300],
               "label": ["reach:top", "slide:edge", "edge-grasp"],
               "valid": {EDGE: 0.75, FLIP: 0.25},
               "scene": {"shape": "box", "w": 0.07, "l": 0.16, "h": 0.012, "yaw_deg": 33.0,
                         "e": 0.1167, "g": None, "seed": 42}}
    rec = record_from_dict(example)
    assert rec.azimuth_deg == [0.0, 60.0, 120.0, 180.0, 240.0, 300.0]
    assert json.loads(rec.to_json()) == example


def test_a_terminated_generate_leaves_nothing(tmp_path: Path) -> None:
    """``kill`` (SIGTERM) stops ``generate`` as Ctrl-C does: status 143, one line, no hidden
    partial folder."""
    import signal
    import subprocess
    import sys
    import time
    out = tmp_path / "ds"
    proc = subprocess.Popen([sys.executable, "-m", "grasp_demo", "generate", "--out", str(out),
                             "--n", "5000", "--workers", "2", "--quiet"],
                            cwd=Path(__file__).resolve().parents[1], stderr=subprocess.PIPE,
                            text=True)
    deadline = time.monotonic() + 60
    while not list(tmp_path.glob(".ds.partial-*/*")) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert list(tmp_path.glob(".ds.partial-*")), "the write never began"
    time.sleep(0.5)  # scenes are being written
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 143, err
    assert "terminated" in err and "Traceback" not in err, err
    assert list(tmp_path.iterdir()) == []
