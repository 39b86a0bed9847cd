"""GraspWorld geometry, renderer and sampler (§2–3)."""

import os
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from grasp_demo.spec import RANGES, STRATEGY_ORDER
from grasp_demo.world.camera import look_at_camera, nominal_azimuths, ring
from grasp_demo.world.labeler import Dims, canonical, in_margin, near_boundary
from grasp_demo.world.render import layout, render_views
from grasp_demo.world.sampler import SamplerOptions, family_names, parse_strategies, sample_scene
from grasp_demo.world.scene import Appearance, Scene
from grasp_demo.world.shapes import FAMILIES, build_object

GOLDEN = Path(__file__).parent / "golden"
# Plain appearance for geometry tests: no noise, blur, texture or shadows; an object brighter
# than any table pixel can be (0.95 * ambient 0.5 > 0.35 * 1).
PLAIN = Appearance(light_elevation_deg=60, light_azimuth_deg=20, ambient=0.5, albedo_table=0.35,
                   albedo_wall=0.9, albedo_floor=0.05, albedo_object=0.95, albedo_background=0.0,
                   shadows=False)


def box_scene(w=0.06, l=0.12, h=0.08, yaw=0.0, e=0.1, g=None, app=PLAIN, seed=1) -> Scene:
    params = FAMILIES["box"].params(w, l, h, None)
    return Scene("box", params, w, l, h, yaw, e, g, seed, app)


def test_at_least_eight_families_with_the_required_ones():
    assert len(FAMILIES) >= 8
    assert {"box", "cylinder", "lying_cylinder", "sphere"} <= set(FAMILIES)


@pytest.mark.parametrize("name", list(FAMILIES))
def test_family_dimensions_are_exact(name):
    """After placement the footprint rectangle is axis-aligned and centred, and w, l, h are the
    extents of the object's own points; drawn as a mesh (``faceted``, k a multiple of 4, as
    ``generate --facets`` allows) it has the same extents, so the same w, l, h."""
    from grasp_demo.world.geometry import faceted
    rng = np.random.default_rng(0)
    for _ in range(5):
        w, l = sorted(rng.uniform(0.02, 0.3, size=2))
        params = FAMILIES[name].params(w, l, rng.uniform(0.005, 0.3), rng)
        if params is None:
            continue
        obj = build_object(name, params)
        pts = np.concatenate([p.points() for p in obj.primitives])
        assert obj.w <= obj.l + 1e-12
        assert pts[:, 0].max() - pts[:, 0].min() == pytest.approx(obj.w, abs=1e-6)
        assert pts[:, 1].max() - pts[:, 1].min() == pytest.approx(obj.l, abs=1e-6)
        assert pts[:, :2].max(0) + pts[:, :2].min(0) == pytest.approx([0, 0], abs=1e-6)
        assert pts[:, 2].min() == pytest.approx(0, abs=1e-9)
        assert pts[:, 2].max() == pytest.approx(obj.h, abs=1e-9)
        for k in (8, 12):  # to 0.1 mm: points() samples a round outline every 2 degrees
            mesh = np.concatenate([faceted(p, k).points() for p in obj.primitives])
            assert mesh.min(0) == pytest.approx(pts.min(0), abs=1e-4)
            assert mesh.max(0) == pytest.approx(pts.max(0), abs=1e-4)


def test_camera_ring_follows_the_spec():
    assert nominal_azimuths(6) == [0, 60, 120, 180, 240, 300]
    cam = look_at_camera(0.0, 128)
    expected = np.array([0.0, -0.6 * np.cos(np.pi / 4), 0.04 + 0.6 * np.sin(np.pi / 4)])
    assert cam.centre == pytest.approx(expected)
    # The look-at point projects onto the principal point (the image centre).
    assert cam.project(np.array([[0, 0, 0.04]]))[0] == pytest.approx([64, 64])
    # +x is to the right in the front view.
    assert cam.project(np.array([[0.1, 0, 0.04]]))[0, 0] > 64
    with pytest.raises(ValueError):
        ring(13, 64)


def test_box_silhouette_matches_the_pinhole_projection():
    scene = box_scene(yaw=25.0)
    img = render_views(scene, n_views=6, size=128)[0].astype(float) / 255
    mask = img > 0.42
    rows, cols = np.nonzero(mask)
    lay = layout(scene)
    corners = lay.object_prims[0].points()
    uv = look_at_camera(0.0, 128).project(corners)
    assert cols.min() == pytest.approx(np.floor(uv[:, 0].min()), abs=1)
    assert cols.max() == pytest.approx(np.floor(uv[:, 0].max()), abs=1)
    assert rows.min() == pytest.approx(np.floor(uv[:, 1].min()), abs=1)
    assert rows.max() == pytest.approx(np.floor(uv[:, 1].max()), abs=1)


def test_wall_is_seen_where_the_geometry_puts_it():
    with_wall = render_views(box_scene(g=0.1), n_views=6, size=128)[0].astype(float) / 255
    no_wall = render_views(box_scene(g=None), n_views=6, size=128)[0].astype(float) / 255
    lay = layout(box_scene(g=0.1))
    cam = look_at_camera(0.0, 128)
    top = cam.project(np.array([[0.0, lay.y_wall, 0.15]]))[0]
    foot = cam.project(np.array([[0.0, lay.y_wall, 0.0]]))[0]
    band = slice(int(np.ceil(top[1])) + 1, int(np.floor(foot[1])) - 1)
    assert band.stop > band.start
    # The wall's front face (albedo 0.9) is brighter than any table pixel (at most 0.35).
    assert (with_wall[band, 10:-10] > 0.4).all()
    assert (no_wall[band, 10:-10] <= 0.36).all()


def test_floor_beyond_the_edge_is_seen_from_behind_when_e_is_large():
    scene = box_scene(e=0.3, w=0.03, l=0.03, h=0.03)
    img = render_views(scene, n_views=6, size=128)[3].astype(float) / 255  # azimuth 180
    lay = layout(scene)
    edge_row = look_at_camera(180.0, 128).project(np.array([[0.0, lay.y_edge, 0.0]]))[0, 1]
    assert 5 < edge_row < 123
    above, below = int(edge_row) - 3, int(edge_row) + 3
    assert img[:above, 50:78].max() <= 0.06          # floor, albedo 0.05
    assert img[below:below + 5, 50:78].min() >= 0.15  # table top


def test_shadow_falls_away_from_the_light():
    app = replace(PLAIN, shadows=True, light_azimuth_deg=0.0, light_elevation_deg=35.0)
    scene = box_scene(w=0.05, l=0.05, h=0.15, app=app)
    top_down = [look_at_camera(0.0, 128, elevation_deg=89.0, radius=0.6)]
    img = render_views(scene, cameras=top_down)[0].astype(float) / 255
    lit_table = 0.35 * (0.5 + 0.5 * np.sin(np.deg2rad(35.0)))
    shadow = np.abs(img - 0.35 * 0.5) < 0.01   # table at ambient light only
    rows, cols = np.nonzero(shadow)
    centre = look_at_camera(0.0, 128, elevation_deg=89.0).project(np.array([[0, 0, 0]]))[0]
    assert len(rows) > 50
    # The light is towards -y (the front); the shadow lies behind (+y: up in this image).
    assert rows.mean() < centre[1] - 5
    front = int(centre[1]) + 12  # table in front of the object, towards the light: lit
    assert abs(img[front, int(centre[0])] - lit_table) < 0.01


def test_render_is_deterministic_and_seeded():
    s = sample_scene(5, 3, SamplerOptions())
    a = render_views(s, 4, 48, jitter=True)
    b = render_views(s, 4, 48, jitter=True)
    assert a.dtype == np.uint8 and a.shape == (4, 48, 48)
    assert np.array_equal(a, b)
    assert not np.array_equal(a, render_views(s, 4, 48, jitter=False))
    assert not np.array_equal(a, render_views(sample_scene(5, 4, SamplerOptions()), 4, 48, True))


def test_supersampling_averages_rays_and_keeps_the_scene():
    """supersample = k renders k x k rays a pixel with the same cameras and averages them: the
    result is the block mean of the render at k times the size, and differs from one ray a
    pixel only along edges."""
    scene = box_scene(yaw=20.0, g=0.1)
    plain = render_views(scene, 3, 32, jitter=True)
    ss = render_views(scene, 3, 32, jitter=True, supersample=2)
    big = render_views(scene, 3, 64, jitter=True).astype(float)  # same jitter draws, 2x rays
    block = big.reshape(3, 32, 2, 32, 2).mean(axis=(2, 4))
    assert ss.shape == plain.shape == (3, 32, 32) and ss.dtype == np.uint8
    assert np.abs(ss - block).max() <= 1.0  # rounding of the 64 px render to 8 bits
    diff = np.abs(ss.astype(int) - plain.astype(int))
    assert diff.max() > 20 and (diff <= 2).mean() > 0.7  # edges move; flat areas do not
    with pytest.raises(ValueError, match="supersample"):
        render_views(scene, cameras=ring(2, 32), supersample=2)


def test_object_texture_changes_only_the_object():
    app = replace(PLAIN, texture=0.08, texture_seed=3)
    scene = box_scene(app=app)
    top_down = [look_at_camera(0.0, 96, elevation_deg=89.0, radius=0.6)]
    plain = render_views(scene, cameras=top_down)[0].astype(int)
    tex = render_views(scene, cameras=top_down, object_texture=True)[0].astype(int)
    changed = tex != plain
    centre = look_at_camera(0.0, 96, elevation_deg=89.0).project(np.array([[0, 0, 0.08]]))[0]
    cx, cy = int(centre[0]), int(centre[1])
    assert changed[cy - 4:cy + 5, cx - 4:cx + 5].any()  # the box's top, seen from above
    assert not changed[:, :8].any() and not changed[:, -8:].any()  # the table, far from it
    untextured = box_scene()  # texture amplitude 0: nothing to lay on the object
    assert np.array_equal(render_views(untextured, cameras=top_down),
                          render_views(untextured, cameras=top_down, object_texture=True))


def test_faceted_primitives_are_meshes_on_the_exact_surface():
    """``faceted`` turns an ellipsoid into a k x k/2 latitude-longitude mesh and a frustum into
    k segments around, vertices on the exact surface; the polytope lies inside the primitive,
    so a ray that meets the mesh meets the surface no later, at a point between the mesh's
    least radius and the surface. Boxes stay as they are."""
    from grasp_demo.world.geometry import Ellipsoid, Frustum, Polytope, faceted, yaw_matrix
    rot, c = yaw_matrix(30.0), np.array([0.02, -0.01, 0.03])
    ell = Ellipsoid(c, rot, np.array([0.10, 0.05, 0.03]))
    mesh = faceted(ell, 16)
    assert isinstance(mesh, Polytope) and len(mesh.normals) == 16 * 8  # quads and polar fans
    local = ((mesh.verts - c) @ rot) / ell.radii
    assert np.allclose((local ** 2).sum(axis=1), 1.0)
    cyl = Frustum(c, rot, 0.04, 0.04, 0.05)
    assert len(faceted(cyl, 12).normals) == 12 + 2
    assert len(faceted(Frustum(c, rot, 0.04, 0.0, 0.05), 12).normals) == 12 + 1  # a cone
    box = Polytope.box([0, 0, 0], [0.1, 0.1, 0.1])
    assert faceted(box, 12) is box
    with pytest.raises(ValueError, match="at least 3"):
        faceted(ell, 2)
    rng = np.random.default_rng(0)
    sag = {16: np.cos(np.pi / 16) ** 2, 12: np.cos(np.pi / 12)}  # the mesh's least radius
    for prim, k in ((ell, 16), (cyl, 12)):
        mesh = faceted(prim, k)
        o = rng.normal(size=(2000, 3)) * 0.02 + np.array([0.0, -0.5, 0.3])
        d = prim.center + rng.normal(size=(2000, 3)) * 0.04 - o
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        t_exact, _ = prim.hit(o, d)
        t_mesh, n_mesh = mesh.hit(o, d)
        hit = np.isfinite(t_mesh)
        assert 200 < hit.sum() and np.isfinite(t_exact[hit]).all()  # inside the primitive
        assert (t_mesh[hit] >= t_exact[hit] - 1e-9).all()
        assert np.allclose(np.linalg.norm(n_mesh[hit], axis=1), 1.0)
        p = ((o + t_mesh[:, None] * d)[hit] - c) @ rot  # hit points, in the primitive's frame
        if prim is ell:  # between the mesh's innermost point and the surface
            r = np.linalg.norm(p / ell.radii, axis=1)
        else:  # on a cap, or on the sides between the flats' middles and the rims
            r = np.where(np.abs(np.abs(p[:, 2]) - cyl.hz) < 1e-9, 1.0,
                         np.hypot(p[:, 0], p[:, 1]) / cyl.r0)
        assert r.min() >= sag[k] - 1e-9 and r.max() <= 1 + 1e-9


def test_facets_flat_shade_the_object_and_leave_the_rest():
    """A faceted render draws a sphere with a few flat facets (few distinct gray levels where
    the exact one has a smooth gradient), changes nothing far from the object, and keeps the
    scene: the table edge and the wall lie at the gaps e and g from the mesh."""
    params = FAMILIES["sphere"].params(0.16, 0.16, 0.16, None)
    scene = Scene("sphere", params, 0.16, 0.16, 0.16, 0.0, 0.1, None, 1, PLAIN)
    top_down = [look_at_camera(0.0, 128, elevation_deg=89.0, radius=0.6)]
    exact = render_views(scene, cameras=top_down)[0]
    mesh = render_views(scene, cameras=top_down, facets=8)[0]
    on_object = exact > 0.35 * 255 + 1  # brighter than any table pixel (PLAIN)
    assert on_object.sum() > 200
    assert len(np.unique(exact[on_object])) > 3 * len(np.unique(mesh[on_object]))
    assert np.array_equal(exact[:, :8], mesh[:, :8]) and np.array_equal(exact[:, -8:], mesh[:, -8:])
    assert layout(scene, facets=8).y_edge == pytest.approx(layout(scene).y_edge, abs=1e-4)
    # A cylinder turned so that a facet, not a vertex, faces the table edge:
    params = FAMILIES["cylinder"].params(0.1, 0.1, 0.05, np.random.default_rng(0))
    turned = Scene("cylinder", params, 0.1, 0.1, 0.05, 20.0, 0.1, 0.05, 1, PLAIN)
    lay = layout(turned, facets=8)
    pts = np.concatenate([p.points() for p in lay.object_prims])
    assert pts[:, 1].min() - lay.y_edge == pytest.approx(turned.e)  # the gaps from the mesh
    assert lay.y_wall - pts[:, 1].max() == pytest.approx(turned.g)
    assert lay.y_edge != pytest.approx(layout(turned).y_edge, abs=1e-4)
    assert np.array_equal(render_views(scene, cameras=top_down, facets=0), exact[None])
    with pytest.raises(ValueError, match="at least 3 segments around, got 2"):
        render_views(scene, cameras=top_down, facets=2)


def test_hard_appearance_share_redraws_the_appearance_only():
    from grasp_demo.world.sampler import hard_end_appearance
    plain = SamplerOptions(balanced=True, margins=True)
    hard = replace(plain, hard_share=1.0)
    half = replace(plain, hard_share=0.5)
    n_hard = 0
    for i in range(14):
        a, b, c = (sample_scene(2, i, o) for o in (plain, hard, half))
        assert replace(b, appearance=a.appearance) == a == replace(c, appearance=a.appearance)
        app = b.appearance
        assert 0.0225 <= app.noise_sigma <= 0.03 and 0.75 <= app.blur_sigma <= 1.0
        assert 0.425 <= app.ambient <= 0.5 and 0.15 <= app.albedo_object <= 0.95
        assert 0.15 - 1e-6 <= abs(app.albedo_object - app.albedo_table) <= 0.25 + 1e-6
        assert app.light_azimuth_deg == a.appearance.light_azimuth_deg
        n_hard += c.appearance != a.appearance
    assert 2 <= n_hard <= 12  # about half
    dark_table = replace(PLAIN, albedo_table=0.35, albedo_object=0.2)  # the object below it
    rng = np.random.default_rng(0)
    for _ in range(20):  # 0.35 - gap can fall below 0.15: then the object goes above the table
        obj = hard_end_appearance(dark_table, rng).albedo_object
        assert 0.15 <= obj <= 0.95 and abs(abs(obj - 0.35) - 0.2) <= 0.05 + 1e-6
    with pytest.raises(ValueError, match="hard-appearance share"):
        replace(plain, hard_share=1.5).check()


@pytest.mark.parametrize("views,size", [(1, 16), (12, 24), (3, 97)])
def test_any_view_count_and_size(views, size):
    out = render_views(sample_scene(0, 0, SamplerOptions()), views, size)
    assert out.shape == (views, size, size)


def test_golden_render():
    """The renderer's output is pinned; rewrite it with GRASP_UPDATE_GOLDEN=1 after a deliberate
    change."""
    out = render_views(sample_scene(123, 4, SamplerOptions(balanced=True)), 3, 48, jitter=True)
    path = GOLDEN / "render_123_4.png"
    sheet = np.concatenate(list(out), axis=1)
    if os.environ.get("GRASP_UPDATE_GOLDEN") == "1":
        Image.fromarray(sheet).save(path)
    golden = np.asarray(Image.open(path))
    diff = np.abs(golden.astype(int) - sheet.astype(int))
    assert (diff <= 1).mean() > 0.999


def test_sampler_ranges_and_determinism():
    opts = SamplerOptions()
    for i in range(60):
        s = sample_scene(9, i, opts)
        for key, (lo, hi) in RANGES.items():
            v = getattr(s, key)
            assert v is None or lo <= v <= hi, (key, v)
        a = s.appearance
        assert 30 <= a.light_elevation_deg <= 80 and 0.2 <= a.ambient <= 0.5
        assert abs(a.albedo_object - a.albedo_table) >= 0.15
        assert a.noise_sigma <= 0.03 and a.blur_sigma <= 1.0
    assert sample_scene(9, 7, opts) == sample_scene(9, 7, opts)


def test_balanced_margins_and_families():
    opts = SamplerOptions(balanced=True, margins=True, families=("box", "cylinder", "plate"))
    scenes = [sample_scene(1, i, opts) for i in range(70)]
    counts = {n: sum(canonical(s.dims) == n for s in scenes) for n in STRATEGY_ORDER}
    assert min(counts.values()) >= 0.08 * 70
    assert not any(in_margin(s.dims) for s in scenes)
    assert {s.shape for s in scenes} <= {"box", "cylinder", "plate"}


def test_unknown_family_and_impossible_balance_are_clear_errors():
    with pytest.raises(ValueError, match="choose from"):
        sample_scene(0, 0, SamplerOptions(families=("teapot",)))
    with pytest.raises(ValueError, match="FLIP"):
        sample_scene(0, 5, SamplerOptions(balanced=True, families=("sphere",)))
    assert "box" in family_names()


def test_near_boundary_finds_the_thresholds_within_the_band():
    small_top = Dims(w=0.04, l=0.04, h=0.06, e=0.25)  # 20 % above the 5 cm of PINCH
    assert canonical(small_top) == "TOP" and not in_margin(small_top)
    assert near_boundary(small_top, 0.3) and not near_boundary(small_top, 0.1)
    far_top = Dims(w=0.05, l=0.08, h=0.09, e=0.25)  # every threshold over 30 % away
    assert canonical(far_top) == "TOP" and not near_boundary(far_top, 0.3)
    coaster = Dims(w=0.05, l=0.06, h=0.01, e=0.23)  # flat, 15 % past the 20 cm of EDGE
    assert canonical(coaster) == "FAIL" and not in_margin(coaster)
    assert near_boundary(coaster, 0.2) and not near_boundary(coaster, 0.1)


def test_near_draws_scenes_close_to_a_threshold_and_leaves_other_sets_as_they_were():
    nine = ("box", "cylinder", "lying_cylinder", "sphere", "ellipsoid", "plate", "cone", "bottle",
            "bracket")
    plain = SamplerOptions(balanced=True, margins=True, jitter=True, families=nine)
    # the first scenes of the README's iid test set (seed 10001), made before ``near`` existed
    first = [sample_scene(10001, i, plain) for i in range(3)]
    assert [(s.shape, s.w, s.h, s.e) for s in first] == [
        ("bottle", 0.045931, 0.068908, 0.09703), ("cone", 0.031379, 0.036789, 0.106565),
        ("box", 0.011987, 0.148969, 0.193065)]
    every = replace(plain, near=1.0)
    scenes = [sample_scene(2, i, every) for i in range(28)]
    assert all(near_boundary(s.dims, 0.3) and not in_margin(s.dims) for s in scenes)
    assert {canonical(s.dims) for s in scenes} == set(STRATEGY_ORDER)  # still balanced
    half = replace(plain, near=0.5)
    share = np.mean([near_boundary(sample_scene(3, i, half).dims, 0.3) for i in range(140)])
    natural = np.mean([near_boundary(sample_scene(3, i, plain).dims, 0.3) for i in range(140)])
    assert share > natural + 0.05


def test_near_strategies_limit_the_redraw_to_the_listed_strategies():
    plain = SamplerOptions(balanced=True, margins=True, jitter=True)
    tops = replace(plain, near=1.0, near_strategies=("TOP", "PINCH"))
    # a scene of another strategy is the scene drawn as if it were not near: the same random
    # stream (whether to be near is drawn first) and no redraw
    never = replace(plain, near=1e-12)
    for i in range(21):
        scene, as_drawn = sample_scene(4, i, tops), sample_scene(4, i, never)
        if canonical(scene.dims) in ("TOP", "PINCH"):
            assert near_boundary(scene.dims, 0.3)
        else:
            assert scene == as_drawn
    assert tops.near_applies("PINCH") and not tops.near_applies("FAIL")
    assert plain.near_applies("FAIL")
    assert parse_strategies(" top,PINCH,top ") == ("TOP", "PINCH")
    assert parse_strategies(None) is None
    with pytest.raises(ValueError, match="unknown near-threshold strategy GRASP; choose from: TOP"):
        replace(tops, near_strategies=("TOP", "GRASP")).check()
    with pytest.raises(ValueError, match="none given"):
        replace(tops, near_strategies=()).check()
