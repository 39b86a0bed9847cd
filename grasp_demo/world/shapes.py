"""Shape families. Each is two small functions: parameters from target dimensions, and primitives
from parameters. Adding a family means writing those two and decorating them with ``@family``.

``FAMILIES`` are the families drawn when a set names none; ``OPT_IN`` are drawn only when named
(``assemblies.py``: unions of parts, rings, trays, rods, polytopes, extrusions), so that sets made
without ``families`` stay as they were.

A family builds its object in any convenient frame; ``build_object`` then measures the footprint
(least-area enclosing rectangle of the outline seen from above), turns the object so that the
rectangle's short side ``w`` runs along x and its long side ``l`` along y, centres the rectangle at
x = y = 0 and puts the lowest point at z = 0 (§2). So w, l and h are exact by construction.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from . import assemblies  # noqa: F401  (registers the opt-in families)
from .catalog import FAMILIES, OPT_IN, Family, _r, family, family_of  # noqa: F401
from .geometry import (
    Ellipsoid,
    Frustum,
    Polytope,
    Primitive,
    convex_hull,
    lying_matrix,
    min_area_rect,
    union_area,
    yaw_matrix,
)

EYE = np.eye(3)


@dataclass(frozen=True)
class ObjectModel:
    """An object placed per §2 at yaw 0: primitives and its exact footprint sides and height."""

    primitives: list[Primitive]
    w: float
    l: float
    h: float


def build_object(shape: str, params: dict) -> ObjectModel:
    """Primitives of ``shape`` with ``params``, placed per §2 at yaw 0, with exact w, l, h.

    Cached: the sampler measures an object and the renderer then builds the same one again.
    The result must not be modified.
    """
    return _build_object(shape, tuple(sorted(params.items())))


@lru_cache(maxsize=32)
def _build_object(shape: str, items: tuple) -> ObjectModel:
    params = dict(items)
    prims = family_of(shape).primitives(params)
    pts = np.concatenate([p.points() for p in prims])
    w, l, angle, centre = min_area_rect(pts[:, :2])
    # Turn the short side's direction onto x, the centre onto the origin, the lowest point to z = 0.
    rot = yaw_matrix(-np.rad2deg(angle))
    shift = -(rot @ np.array([centre[0], centre[1], pts[:, 2].min()]))
    placed = [p.moved(rot, shift) for p in prims]
    h = float(pts[:, 2].max() - pts[:, 2].min())
    return ObjectModel(placed, w, l, h)


def footprint_fill(shape: str, params: dict) -> float:
    """The footprint's fill: its area (the union of the parts' outlines seen from above) over the
    area w * l of its least-area rectangle (§2); 1 for a box, pi / 4 for a standing cylinder."""
    obj = build_object(shape, params)
    outlines = [convex_hull(p.points()[:, :2]) for p in obj.primitives]
    return min(1.0, union_area(outlines) / (obj.w * obj.l))


# --- the families ----------------------------------------------------------------------------

def _box_prims(p):
    return [Polytope.box([0, 0, 0], [p["sx"], p["sy"], p["sz"]])]


@family("box", "a rectangular block: books, boxes, cards, bricks", _box_prims)
def _box(w, l, h, rng):
    return {"sx": _r(w), "sy": _r(l), "sz": _r(h)}


def _cyl_prims(p):
    return [Frustum(np.array([0, 0, p["h"] / 2]), EYE, p["r"], p["r"], p["h"] / 2)]


@family("cylinder", "a standing cylinder: tins, jars, coins, pucks", _cyl_prims)
def _cylinder(w, l, h, rng):
    return {"r": _r(rng.choice([w, l]) / 2), "h": _r(h)}


def _lying_prims(p):
    return [Frustum(np.array([0, 0, p["r"]]), lying_matrix(), p["r"], p["r"], p["length"] / 2)]


@family("lying_cylinder", "a cylinder lying on its side: rolling pins, cans, pens", _lying_prims)
def _lying_cylinder(w, l, h, rng):
    d = h  # lying, its diameter is both its height and its footprint's width
    return {"r": _r(d / 2), "length": _r(max(l, d * 1.05))}


def _sphere_prims(p):
    return [Ellipsoid(np.array([0, 0, p["r"]]), EYE, np.full(3, p["r"]))]


@family("sphere", "a ball", _sphere_prims)
def _sphere(w, l, h, rng):
    return {"r": _r(h / 2)}  # a ball is as wide as it is high: keep the height


def _ellipsoid_prims(p):
    return [Ellipsoid(np.array([0, 0, p["c"]]), EYE, np.array([p["a"], p["b"], p["c"]]))]


@family("ellipsoid", "an egg, a pebble, a lemon", _ellipsoid_prims)
def _ellipsoid(w, l, h, rng):
    return {"a": _r(w / 2), "b": _r(l / 2), "c": _r(h / 2)}


def _frustum_prims(p):
    return [Frustum(np.array([0, 0, p["h"] / 2]), EYE, p["r0"], p["r1"], p["h"] / 2)]


@family("plate", "a plate or saucer: a low disc whose rim is wider than its foot", _frustum_prims)
def _plate(w, l, h, rng):
    d = max(rng.choice([w, l]), 4 * h)  # a plate is at least four times wider than high
    r1 = d / 2
    return {"r0": _r(r1 * rng.uniform(0.55, 0.85)), "r1": _r(r1), "h": _r(h)}


@family("bowl", "a bowl or flower pot: wide open top, narrow foot", _frustum_prims)
def _bowl(w, l, h, rng):
    d = float(np.clip(rng.choice([w, l]), h / 1.2, h / 0.15))
    r1 = d / 2
    return {"r0": _r(r1 * rng.uniform(0.45, 0.8)), "r1": _r(r1), "h": _r(h)}


@family("cone", "a cone or funnel standing on its base", _frustum_prims)
def _cone(w, l, h, rng):
    r0 = rng.choice([w, l]) / 2
    return {"r0": _r(r0), "r1": _r(r0 * rng.uniform(0.05, 0.35)), "h": _r(h)}


def _bottle_prims(p):
    r, h, rn = p["r"], p["h"], p["r_neck"]
    hb, hs = p["body"] * h, p["shoulder"] * h
    hn = h - hb - hs
    return [Frustum(np.array([0, 0, hb / 2]), EYE, r, r, hb / 2),
            Frustum(np.array([0, 0, hb + hs / 2]), EYE, r, rn, hs / 2),
            Frustum(np.array([0, 0, hb + hs + hn / 2]), EYE, rn, rn, hn / 2)]


@family("bottle", "a bottle: body, shoulder and neck", _bottle_prims)
def _bottle(w, l, h, rng):
    d = min(rng.choice([w, l]), h / 1.5)  # a bottle is taller than wide
    return {"r": _r(d / 2), "h": _r(h), "r_neck": _r(d / 2 * rng.uniform(0.25, 0.45)),
            "body": _r(rng.uniform(0.5, 0.7)), "shoulder": _r(rng.uniform(0.1, 0.2))}


def _cup_prims(p):
    r, h = p["r"], p["h"]
    body = Frustum(np.array([0, 0, h / 2]), EYE, r, r, h / 2)
    reach, t, z0, z1 = p["handle"], p["thick"], p["z0"] * h, p["z1"] * h
    handle = Polytope.box([r * 0.7, -t / 2, z0], [r + reach, t / 2, z1])
    return [body, handle]


@family("cup", "a mug with a handle (a footprint that is not symmetric)", _cup_prims)
def _cup(w, l, h, rng):
    d = float(np.clip(w, h / 2.5, 2 * h))
    reach = float(np.clip(l - w, 0.15 * d, 0.45 * d))
    return {"r": _r(d / 2), "h": _r(h), "handle": _r(reach),
            "thick": _r(rng.uniform(0.12, 0.25) * d), "z0": _r(rng.uniform(0.15, 0.3)),
            "z1": _r(rng.uniform(0.7, 0.9))}


def _bracket_prims(p):
    a, b, t, h = p["a"], p["b"], p["t"], p["h"]
    return [Polytope.box([0, 0, 0], [a, t, h]), Polytope.box([0, t, 0], [t, b, h])]


@family("bracket", "an L-shaped bracket or angle piece", _bracket_prims)
def _bracket(w, l, h, rng):
    t = min(w, l) * rng.uniform(0.25, 0.5)
    return {"a": _r(w), "b": _r(l), "t": _r(t), "h": _r(h)}


def _prism_prims(p):
    n, r = int(p["sides"]), p["r"]
    # lying_matrix sends local +y to world -z: a triangle's vertex at local -y ends up on top,
    # and a hexagon with vertices on local ±x lies on a flat face.
    a = np.linspace(0, 2 * np.pi, n, endpoint=False) + (-np.pi / 2 if n == 3 else 0.0)
    poly = np.stack([r * np.cos(a), r * np.sin(a)], 1)
    base = Polytope.prism(poly, -p["length"] / 2, p["length"] / 2)
    return [base.moved(lying_matrix(), np.array([0.0, 0.0, 0.0]))]


@family("prism", "a bar with a triangular or hexagonal section, lying on a face", _prism_prims)
def _prism(w, l, h, rng):
    sides = int(rng.choice([3, 6]))
    # Section height from a flat face: 1.5 r for a triangle (vertex up), sqrt(3) r for a hexagon.
    r = h / (1.5 if sides == 3 else np.sqrt(3))
    if r > 0.2 or r < 0.004:
        return None
    return {"sides": sides, "r": _r(r), "length": _r(max(l, 2 * r))}
