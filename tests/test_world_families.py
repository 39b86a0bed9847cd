"""The opt-in shape families (world/assemblies.py): they render, their labels follow §4 from
their exact dimensions, their footprint is the silhouette's, their fill spans 0.2 to 1, and
they leave the default families' output as it was."""

import hashlib
import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from grasp_demo.data.generate import generate, generate_dataset, make_scene
from grasp_demo.spec import STRATEGY_ORDER
from grasp_demo.world.geometry import convex_hull, min_area_rect, union_area
from grasp_demo.world.labeler import canonical, in_margin, valid_sequences
from grasp_demo.world.render import object_hit, render_views
from grasp_demo.world.sampler import SamplerOptions, family_names, sample_scene
from grasp_demo.world.scene import Appearance, Scene
from grasp_demo.world.shapes import FAMILIES, OPT_IN, build_object, footprint_fill

NEW = list(OPT_IN)
PLAIN = Appearance(light_elevation_deg=60, light_azimuth_deg=20, ambient=0.5, albedo_table=0.35,
                   albedo_object=0.95, albedo_background=0.0, shadows=False)


def _scenes(name: str, n: int = 14, seed: int = 5) -> list[Scene]:
    opts = SamplerOptions(balanced=True, margins=True, jitter=True, families=(name,))
    return [sample_scene(seed, i, opts) for i in range(n)]


def test_the_new_families_are_opt_in_and_nameable():
    assert len(NEW) >= 6 and not set(NEW) & set(FAMILIES)
    assert family_names() == [*FAMILIES, *NEW]
    drawn = {sample_scene(3, i, SamplerOptions()).shape for i in range(200)}
    assert drawn <= set(FAMILIES)


def test_default_output_is_unchanged():
    """The manifests of default sets (plain and balanced), as made before the new families."""
    h = hashlib.sha256()
    for opts in (SamplerOptions(), SamplerOptions(balanced=True, margins=True, jitter=True)):
        for rec, _ in generate(14, seed=7, n_views=2, size=24, options=opts, workers=1,
                               progress=False):
            h.update(rec.to_json().encode())
    assert h.hexdigest() == "0a44c22f044005cb1306f36d0f24a28d46219afd8564ffd8dbc8c9360b01826b"


@pytest.mark.parametrize("name", NEW)
def test_family_renders_and_is_seen(name):
    s = replace(_scenes(name, 1)[0], appearance=PLAIN)
    bright = render_views(s, n_views=3, size=48)
    dark = render_views(replace(s, appearance=replace(PLAIN, albedo_object=0.15)), 3, 48)
    assert bright.shape == (3, 48, 48) and bright.dtype == np.uint8
    assert ((bright.astype(int) - dark) > 20).sum(axis=(1, 2)).min() > 0  # the object shows


@pytest.mark.parametrize("name", NEW)
def test_balanced_sets_reach_every_strategy_with_labels_from_exact_dims(name):
    scenes = _scenes(name)
    assert [canonical(s.dims) for s in scenes] == [STRATEGY_ORDER[i % 7] for i in range(14)]
    for s in scenes:
        obj = build_object(s.shape, s.params)
        assert (s.w, s.l, s.h) == (round(obj.w, 6), round(obj.l, 6), round(obj.h, 6))
        assert not in_margin(s.dims)
    rec, _ = make_scene(5, 3, n_views=1, size=16, options=SamplerOptions(
        balanced=True, margins=True, families=(name,)))
    assert rec.valid == valid_sequences(scenes[3].dims)
    assert rec.scene["fill"] == round(footprint_fill(name, rec.scene["params"]), 4)


def _top_silhouette(prims, half: float, n: int = 360) -> tuple[np.ndarray, float]:
    """Centres (M, 2) of the pixels of an n x n grid over [-half, half]^2 whose vertical ray
    meets the object, and the pixel's side."""
    px = 2 * half / n
    c = -half + px * (np.arange(n) + 0.5)
    xx, yy = np.meshgrid(c, c)
    o = np.stack([xx.ravel(), yy.ravel(), np.full(n * n, 1.0)], axis=1)
    t, _ = object_hit(o, np.array([0.0, 0.0, -1.0]), prims)
    return o[np.isfinite(t), :2], px


@pytest.mark.parametrize("name", NEW)
def test_footprint_and_fill_match_the_rendered_silhouette(name):
    """Rays cast straight down find the outline the hull measured: its least rectangle is
    w x l (to 3 pixels or 1 %: pixel centres fall short of the outline, most at a thin arm's
    or a sharp corner's tip) and its area fill * w * l (to the pixels along the outline)."""
    for s in _scenes(name, 3, seed=11):
        obj = build_object(s.shape, s.params)
        pts, px = _top_silhouette(obj.primitives, 0.52 * obj.l)
        w, l, _, centre = min_area_rect(pts)
        assert w == pytest.approx(obj.w, abs=max(3 * px, 0.01 * obj.w))
        assert l == pytest.approx(obj.l, abs=max(3 * px, 0.01 * obj.l))
        assert centre == pytest.approx([0, 0], abs=2 * px)
        fill = footprint_fill(s.shape, s.params)
        perimeter = 2 * np.pi * obj.l * 2  # generous: a ring's or a star's outline is long
        assert len(pts) * px ** 2 == pytest.approx(fill * obj.w * obj.l,
                                                   abs=perimeter * px + 1e-9)


def test_fill_spans_a_fifth_to_one_across_the_families():
    fills = {name: [footprint_fill(s.shape, s.params) for s in _scenes(name, 21, seed=2)]
             for name in NEW}
    every = np.concatenate(list(fills.values()))
    assert every.min() < 0.25 and every.max() > 0.99
    bins = np.histogram(every, bins=[0, 0.4, 0.6, 0.8, 1.01])[0]
    assert (bins >= 0.1 * len(every)).all()  # each of the evaluation's fill bins is well filled
    assert footprint_fill("box", FAMILIES["box"].params(0.05, 0.1, 0.1, None)) == pytest.approx(1)
    cyl = FAMILIES["cylinder"].params(0.1, 0.1, 0.05, np.random.default_rng(0))
    assert footprint_fill("cylinder", cyl) == pytest.approx(np.pi / 4, rel=1e-3)


def test_union_area_of_overlapping_and_apart_squares():
    sq = np.array([[0, 0], [1, 0], [1, 1], [0, 1.0]])
    assert union_area([sq, sq + 0.5]) == pytest.approx(1.75, rel=1e-3)
    assert union_area([sq, sq + 3.0]) == pytest.approx(2.0, rel=1e-6)
    tri = convex_hull(np.array([[0, 0], [2, 0], [0, 2.0], [0.5, 0.5]]))
    assert union_area([tri]) == pytest.approx(2.0, rel=1e-6)


def test_generation_is_deterministic_and_params_rebuild_the_object(tmp_path: Path):
    opts = SamplerOptions(balanced=True, margins=True, jitter=True, families=tuple(NEW))
    for out in ("a", "b"):
        generate_dataset(tmp_path / out, 9, seed=4, n_views=2, size=24, options=opts, workers=1,
                         progress=False)
    files = sorted(p.relative_to(tmp_path / "a") for p in (tmp_path / "a").rglob("*")
                   if p.is_file())
    assert len(files) == 9 * 2 + 2
    assert all((tmp_path / "a" / f).read_bytes() == (tmp_path / "b" / f).read_bytes()
               for f in files)
    for line in (tmp_path / "a" / "manifest.jsonl").read_text().splitlines():
        scene = json.loads(line)["scene"]
        obj = build_object(scene["shape"], scene["params"])  # params as read back from JSON
        assert round(obj.w, 6) == scene["w"] and round(obj.h, 6) == scene["h"]
