"""The generator: determinism, labels drawn from the valid set, balance, margins, families."""

from __future__ import annotations

import time
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from grasp_demo.data import generate as gen
from grasp_demo.data.dataset_io import load_dataset
from grasp_demo.data.generate import draw_label, generate, generate_dataset, make_scene
from grasp_demo.spec import STRATEGY_ORDER
from grasp_demo.world.labeler import Dims, canonical, in_margin, valid_sequences
from grasp_demo.world.sampler import SamplerOptions, family_names


def _dims(scene: dict) -> Dims:
    return Dims(w=scene["w"], l=scene["l"], h=scene["h"], e=scene["e"], g=scene["g"])


def _tree_bytes(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes()
            for p in sorted(root.rglob("*")) if p.is_file()}


def test_same_arguments_same_bytes_for_any_worker_count(tmp_path: Path) -> None:
    opts = SamplerOptions(jitter=True)
    generate_dataset(tmp_path / "a", 5, seed=11, n_views=3, size=32, options=opts, workers=1,
                     progress=False)
    generate_dataset(tmp_path / "b", 5, seed=11, n_views=3, size=32, options=opts, workers=2,
                     progress=False)
    a, b = _tree_bytes(tmp_path / "a"), _tree_bytes(tmp_path / "b")
    assert len(a) == 5 * 3 + 2 and a == b  # 15 PNGs, the manifest and info.json
    generate_dataset(tmp_path / "c", 5, seed=12, n_views=3, size=32, options=opts, workers=2,
                     progress=False)
    assert _tree_bytes(tmp_path / "c") != a


def test_files_written_hold_the_pixels_generated_in_memory(tmp_path: Path) -> None:
    """The workers encode the PNGs; decoded, they are the arrays ``generate`` yields."""
    opts = SamplerOptions(jitter=True, balanced=True)
    generate_dataset(tmp_path / "d", 4, seed=13, n_views=2, size=40, options=opts, workers=2,
                     progress=False)
    records, stored = load_dataset(tmp_path / "d")
    made = list(generate(4, 13, 2, 40, opts, workers=1, progress=False))
    assert [r.id for r in records] == [r.id for r, _ in made]
    for (_, views), got in zip(made, stored):
        assert got.shape == views.shape == (2, 40, 40) and np.array_equal(got, views)


@pytest.mark.parametrize("error", [RuntimeError("disk full"), KeyboardInterrupt()])
@pytest.mark.parametrize("when", ["mid-stream", "manifest"])
def test_a_failed_dataset_leaves_nothing_and_stops_the_workers(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, error: BaseException, when: str) -> None:
    """The workers write the PNGs into the hidden folder; when the parent fails (or Ctrl-C
    comes) while they still write, or at the manifest, the workers are stopped and the folder
    removed: nothing is left."""
    def fail(*args, **kwargs):
        raise error

    class Bar:  # tqdm's stand-in: fails at the fifth scene, the workers still busy
        def __init__(self, *args, **kwargs):
            self.n = 0

        def update(self, k):
            self.n += k
            if self.n == 5:
                fail()

        def close(self):
            pass

    monkeypatch.setattr(gen, *(("tqdm", Bar) if when == "mid-stream" else
                               ("write_manifest", fail)))
    with pytest.raises(type(error)):
        generate_dataset(tmp_path / "ds", 60, seed=3, n_views=2, size=24, workers=2,
                         progress=False)
    time.sleep(0.3)  # a worker left running would write on into the folder meanwhile
    assert list(tmp_path.iterdir()) == []


def _blas_threads(_: int) -> list[int]:
    from threadpoolctl import threadpool_info
    return [i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"]


def test_each_worker_uses_one_blas_thread() -> None:
    """Two workers on two cores: OpenBLAS's own threads (one a core each) only slowed them. Each
    BLAS a worker has loaded (NumPy's, and SciPy's that the forkserver preloads) uses one."""
    with gen._mp_context().Pool(2, initializer=gen._worker_init,
                                initargs=(gen.WORKER_BLAS_THREADS,)) as pool:
        counts = pool.map(_blas_threads, range(2))
    assert gen.WORKER_BLAS_THREADS == 1 and counts and all(c and set(c) == {1} for c in counts)


def test_scenes_come_in_index_order_with_spec_fields() -> None:
    items = list(generate(6, seed=5, n_views=4, size=24, workers=2, progress=False))
    assert [r.id for r, _ in items] == [f"s{i:06d}" for i in range(6)]
    for rec, views in items:
        assert views.shape == (4, 24, 24) and views.dtype == np.uint8
        assert rec.azimuth_deg == [0.0, 90.0, 180.0, 270.0]
        assert rec.views == [f"{rec.id}/v{k:02d}.png" for k in range(4)]
        assert {"shape", "w", "l", "h", "e", "g", "seed"} <= set(rec.scene)
        assert " ".join(rec.label) in rec.valid
        # The written valid set is §4's for the written dimensions (these are rounded to 1e-6).
        expected = valid_sequences(_dims(rec.scene))
        assert list(rec.valid) == list(expected)
        assert np.allclose(list(rec.valid.values()), list(expected.values()), atol=1e-4)
    rec, views = make_scene(5, 2, n_views=4, size=24)
    assert rec == items[2][0] and np.array_equal(views, items[2][1])


def test_labels_follow_the_valid_distribution() -> None:
    valid = {"reach:top slide:edge edge-grasp": 0.75, "reach:top flip close:pinch": 0.25}
    draws = Counter(" ".join(draw_label(valid, seed=1, index=i)) for i in range(4000))
    assert set(draws) == set(valid)
    assert abs(draws["reach:top slide:edge edge-grasp"] / 4000 - 0.75) < 0.03
    assert draw_label(valid, 1, 17) == draw_label(valid, 1, 17)


def test_dataset_reads_back(tiny_dataset: Path) -> None:
    records, views = load_dataset(tiny_dataset)
    assert len(records) == 8 and all(v.shape == (6, 32, 32) for v in views)
    assert all(v.std() > 0 for v in views)  # something was rendered


def test_balanced_gives_every_strategy_at_least_8_percent() -> None:
    n = 70
    counts = Counter(canonical(_dims(r.scene)) for r, _ in
                     generate(n, seed=2, n_views=1, size=16, options=SamplerOptions(balanced=True),
                              workers=2, progress=False))
    assert set(counts) == set(STRATEGY_ORDER)
    assert min(counts.values()) >= 0.08 * n, counts


def test_margins_leave_out_every_scene_in_the_margins() -> None:
    records = [r for r, _ in generate(60, seed=4, n_views=1, size=16,
                                      options=SamplerOptions(balanced=True, margins=True),
                                      workers=2, progress=False)]
    in_margins = [r.id for r in records if in_margin(_dims(r.scene))]
    assert in_margins == []


def test_families_restrict_shapes_and_unknown_ones_are_refused() -> None:
    names = family_names()
    assert len(names) >= 8
    chosen = tuple(names[:2])
    shapes = {r.scene["shape"] for r, _ in generate(10, seed=0, n_views=1, size=16,
                                                   options=SamplerOptions(families=chosen),
                                                   workers=1, progress=False)}
    assert shapes <= set(chosen)
    with pytest.raises(ValueError, match="choose from: " + ", ".join(names)):
        next(generate(2, options=SamplerOptions(families=("box", "teapot")), progress=False))


@pytest.mark.parametrize("kwargs, message", [
    ({"n": 0}, "at least 1"), ({"n_views": 13}, "from 1 to 12"), ({"n_views": 0}, "from 1 to 12"),
    ({"size": 0}, "view size"), ({"seed": -1}, "non-negative"), ({"workers": 0}, "workers"),
    ({"options": SamplerOptions(near=1.5)}, "near-threshold share"),
    ({"options": SamplerOptions(near=0.5, near_band=0)}, "near-threshold band"),
    ({"options": SamplerOptions(facets=10)},
     "facets must be 0 .exact surfaces. or a multiple of 4"),
])
def test_bad_arguments_are_refused_before_work(kwargs: dict, message: str) -> None:
    args = {"n": 2, **kwargs}
    with pytest.raises(ValueError, match=message):
        next(generate(progress=False, **args))
