"""The compiled ray caster (``world.raycast``) against the numpy primitives it replaced, and its
shared-origin and shared-direction shortcuts against the plain per-ray path, to the bit."""

from __future__ import annotations

import numpy as np
import pytest

from grasp_demo.world import raycast
from grasp_demo.world.camera import look_at_camera
from grasp_demo.world.geometry import Ellipsoid, Frustum, Polytope, lying_matrix, yaw_matrix
from grasp_demo.world.render import cast_view, env_hit, layout, light_direction, object_hit
from grasp_demo.world.sampler import SamplerOptions, family_names, sample_scene

ROT = yaw_matrix(30) @ lying_matrix()
PRIMS = {
    "box": Polytope.box([-0.03, -0.05, 0.0], [0.03, 0.05, 0.08]),
    "prism": Polytope.prism(np.array([[0.0, -0.04], [0.05, 0.02], [-0.03, 0.03]]), 0.0, 0.05),
    "ellipsoid": Ellipsoid(np.array([0.01, 0.0, 0.04]), ROT, np.array([0.03, 0.05, 0.02])),
    "cylinder": Frustum(np.array([0.0, 0.01, 0.03]), ROT, 0.03, 0.03, 0.05),
    "cone": Frustum(np.array([0.0, 0.0, 0.04]), np.eye(3), 0.04, 0.0, 0.04),
    "frustum": Frustum(np.array([0.02, 0.0, 0.04]), yaw_matrix(10), 0.02, 0.04, 0.04),
}


def _rays(n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Rays from a shell around the origin towards points near it: hits, misses and grazes."""
    rng = np.random.default_rng(seed)
    o = rng.normal(size=(n, 3))
    o *= 0.3 / np.linalg.norm(o, axis=1, keepdims=True)
    d = rng.normal(scale=0.04, size=(n, 3)) - o
    return o, d / np.linalg.norm(d, axis=1, keepdims=True)


@pytest.mark.parametrize("name", list(PRIMS))
def test_compiled_hits_agree_with_the_numpy_primitives(name):
    """Distances and normals within 1e-9 where both hit; hit or miss differs only for rays
    that graze the surface (the two round differently there): at most 1 in 1 000."""
    prim = PRIMS[name]
    o, d = _rays(4000, seed=len(name))
    t_ref, n_ref = prim.hit(o, d)
    t, n = object_hit(o, d, [prim])
    both = np.isfinite(t) & np.isfinite(t_ref)
    assert 0.2 < both.mean() < 0.9  # the rays meet it and miss it
    assert (np.isfinite(t) != np.isfinite(t_ref)).mean() <= 1e-3
    np.testing.assert_allclose(t[both], t_ref[both], rtol=0, atol=1e-9)
    np.testing.assert_allclose(n[both], n_ref[both], rtol=0, atol=1e-9)


def test_a_shared_origin_or_direction_gives_the_same_bits_as_each_ray_alone():
    """``cast`` (through ``cast_view``) computes a camera's terms once and the light's once;
    the points, faces and cosines it writes are those of the plain per-ray tests
    (``object_hit``, ``env_hit``)."""
    names = family_names()
    for index, family in enumerate(names):
        scene = sample_scene(9, index, SamplerOptions(families=(family,)))
        lay, light = layout(scene), light_direction(scene.appearance)
        cam = look_at_camera(35.0 * index, 40)
        face, ndotl, point = cast_view(cam, lay, light, shadows=False)
        d = cam.rays()
        t_env, f_env = env_hit(cam.centre, d, lay)
        t_obj, n_obj = object_hit(cam.centre, d, lay.object_prims)
        on_obj = t_obj < t_env
        assert on_obj.any(), family
        np.testing.assert_array_equal(face, np.where(on_obj, raycast.OBJECT_FACE, f_env))
        t = np.where(on_obj, t_obj, t_env)
        hit = face >= 0
        for k in range(3):
            expect = (cam.centre[k] + t * d[:, k]).astype(np.float32)
            np.testing.assert_array_equal(point[k][hit], expect[hit])
        cos = n_obj[:, 0] * light[0] + n_obj[:, 1] * light[1] + n_obj[:, 2] * light[2]
        np.testing.assert_array_equal(ndotl[on_obj], np.maximum(0.0, cos[on_obj])
                                      .astype(np.float32))


def test_shadow_rays_share_the_lights_direction_to_the_bit():
    """A lit point is in shadow exactly where a ray from it towards the light (stepped off the
    surface) meets the object or a plane: ``cast``'s shadows against the plain per-ray tests."""
    scene = sample_scene(4, 0, SamplerOptions(families=("bracket",)))  # a tall one
    lay, light = layout(scene), light_direction(scene.appearance)
    # seen from the side the shadow falls on
    cam = look_at_camera(scene.appearance.light_azimuth_deg + 180, 48)
    n = 48 * 48
    face, lit, _ = cast_view(cam, lay, light, shadows=False)
    _, shaded, _ = cast_view(cam, lay, light, shadows=True)
    d = cam.rays()
    t_env, _ = env_hit(cam.centre, d, lay)
    t_obj, _ = object_hit(cam.centre, d, lay.object_prims)
    t = np.minimum(t_env, t_obj)
    ray = (lit > 0) & (face >= 0)
    start = cam.centre + t[:, None] * d + raycast.SHADOW_BIAS * light
    blocked = np.zeros(n, dtype=bool)
    for j in np.nonzero(ray)[0]:
        te, _ = env_hit(start[j], light[None, :], lay, want_floor=False)
        to, _ = object_hit(start[j], light[None, :], lay.object_prims)
        blocked[j] = np.isfinite(te[0]) or np.isfinite(to[0])
    assert 0.02 < blocked[ray].mean() < 0.9  # the scene has shadows and lit ground
    np.testing.assert_array_equal(shaded == 0, ~ray | blocked)
    np.testing.assert_array_equal(shaded[ray & ~blocked], lit[ray & ~blocked])


def test_an_unknown_primitive_is_a_clear_error():
    class Blob:
        center, radius = np.zeros(3), 1.0

    with pytest.raises(TypeError, match="no compiled ray test for Blob"):
        raycast.pack([Blob()], np.zeros(3), 1.0)
