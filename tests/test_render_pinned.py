"""The renderer's bytes are pinned exactly: the shipped weights were trained on its output, and
the command that trained them must keep making the same data. Any change to a pixel (or to a
manifest) of these scenes fails here; a speed-up must leave them all as they are. The compiled
caster uses IEEE arithmetic and square roots only: compiled for an AVX2 CPU instead of an
AVX-512 one (``NUMBA_CPU_NAME=haswell``) it gives this digest too."""

from __future__ import annotations

import hashlib

from grasp_demo.data.generate import make_scene
from grasp_demo.world.camera import look_at_camera
from grasp_demo.world.render import render_views
from grasp_demo.world.sampler import SamplerOptions, family_names, sample_scene

ALL = tuple(family_names())
# (seed, scenes, views, size, options): each renderer variant, and every family on its own
SETS = [
    (0, 14, 6, 32, SamplerOptions(balanced=True, jitter=True)),
    (1, 21, 3, 24, SamplerOptions(families=ALL, margins=True, jitter=True)),
    (2, 7, 2, 16, SamplerOptions(families=ALL, balanced=True, supersample=2)),
    (3, 7, 3, 24, SamplerOptions(families=ALL, balanced=True, object_texture=True)),
    (4, 7, 3, 24, SamplerOptions(families=ALL, balanced=True, jitter=True, facets=16)),
    (5, 7, 3, 20, SamplerOptions(families=ALL, jitter=True, hard_appearance=True)),
] + [(7, 2, 2, 20, SamplerOptions(families=(name,), jitter=True)) for name in ALL]
PINNED = "200ebb4656d5e715b8b06e84b0ff3b3bf42bc06511c280bb4520cc5277481923"


def _digest() -> str:
    h = hashlib.sha256()
    for seed, n, views, size, opts in SETS:
        for i in range(n):
            record, out = make_scene(seed, i, views, size, opts)
            h.update(record.to_json().encode())
            h.update(repr(out.shape).encode() + out.tobytes())
    # scene 13 of this set is one whose views the numpy caster before 2026-12-25 drew one pixel
    # otherwise (rays that graze a surface round either way)
    record, out = make_scene(0, 13, 6, 128, SamplerOptions(families=ALL, balanced=True,
                                                           jitter=True))
    h.update(record.to_json().encode() + out.tobytes())
    scene = sample_scene(6, 3, SamplerOptions(families=ALL))
    cams = [look_at_camera(az, 20, el, r) for az, el, r in ((15, 35, 0.5), (190, 70, 0.7))]
    h.update(render_views(scene, cameras=cams).tobytes())
    return h.hexdigest()


def test_rendered_bytes_are_pinned():
    assert _digest() == PINNED
