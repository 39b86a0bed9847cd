"""Parts for the assembled families (``assemblies.py``): bars, rods, balls, ring bands and
polygon extrusions built from the renderer's three convex primitives, and a fit that stretches
an assembly of polytopes onto a target footprint and height.

Every part is convex, so the renderer draws a union exactly: a ray's nearest hit over the
parts is the union's surface, and the faces where parts meet lie inside and are never seen.
"""

from __future__ import annotations

import numpy as np

from .geometry import Ellipsoid, Frustum, Polytope, min_area_rect, yaw_matrix

EYE = np.eye(3)
RING_SEGMENTS = 24   # flat ring bands: 24 quads keep the outline within 1 % of the ellipse
TUBE_SEGMENTS = 16   # round ring tubes: 16 rods with a ball at each joint


def bar(a, b, t: float, z0: float, z1: float) -> Polytope:
    """A box of width ``t`` from the point ``a`` to ``b`` (2,) in plan, from z0 to z1."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    u = (b - a) / np.linalg.norm(b - a)
    n = np.array([-u[1], u[0]]) * t / 2          # left of a -> b: the corners run anticlockwise
    return Polytope.prism(np.array([a - n, b - n, b + n, a + n]), z0, z1)


def rod(a, b, r0: float, r1: float | None = None) -> Frustum:
    """A round rod (a frustum when r1 differs) from the point ``a`` to ``b`` (3,)."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    z = (b - a) / np.linalg.norm(b - a)
    up = np.array([0.0, 0.0, 1.0])
    x = np.cross(up, z) if abs(z[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)                           # vertical for a level rod: its rims reach
    rot = np.stack([x, y, z], axis=1)            # its top and bottom exactly
    return Frustum((a + b) / 2, rot, r0, r0 if r1 is None else r1, np.linalg.norm(b - a) / 2)


def ball(c, r: float) -> Ellipsoid:
    return Ellipsoid(np.asarray(c, float), EYE, np.full(3, r))


def disc(r: float, z0: float, z1: float, x: float = 0.0, y: float = 0.0,
         r_top: float | None = None) -> Frustum:
    """A standing cylinder (a frustum when r_top differs) of radius r from z0 to z1."""
    hz = (z1 - z0) / 2
    return Frustum(np.array([x, y, z0 + hz]), EYE, r, r if r_top is None else r_top, hz)


def polyline(points: np.ndarray, r: float) -> list:
    """A bent rod of radius r through (P, 3) points: a rod per segment, a ball at each inner
    joint (the rounded bend) and none at the ends (cut ends, like a wire's)."""
    rods = [rod(a, b, r) for a, b in zip(points[:-1], points[1:])]
    return rods + [ball(p, r) for p in points[1:-1]]


def ellipse(a: float, b: float, n: int) -> np.ndarray:
    """(n, 2) points on the ellipse with semi-axes a (x) and b (y), anticlockwise from +x."""
    t = np.linspace(0, 2 * np.pi, n, endpoint=False)
    return np.stack([a * np.cos(t), b * np.sin(t)], axis=1)


def flat_band(a: float, b: float, inner: float, z0: float, z1: float) -> list[Polytope]:
    """An elliptic ring of rectangular section: outer semi-axes a, b, the inner edge the outer
    one scaled by ``inner`` (0 < inner < 1), as RING_SEGMENTS convex quads between two rays."""
    out = ellipse(a, b, RING_SEGMENTS)
    nxt = np.roll(out, -1, axis=0)
    return [Polytope.prism(np.array([p, q, inner * q, inner * p]), z0, z1)
            for p, q in zip(out, nxt)]


def tube_band(a: float, b: float, r: float) -> list:
    """An elliptic ring of round section (a torus when a == b): its centre line has semi-axes
    a, b at height r; rods of radius r along it, with a ball at every joint."""
    centre = np.c_[ellipse(a, b, TUBE_SEGMENTS), np.full(TUBE_SEGMENTS, r)]
    closed = np.concatenate([centre, centre[:1]])
    return [rod(p, q, r) for p, q in zip(closed[:-1], closed[1:])] + [ball(p, r) for p in centre]


def star_polygon(rng: np.random.Generator, n: int, r_min: float) -> np.ndarray:
    """(n, 2) corners of a random polygon that is star-shaped about the origin: angles evenly
    spaced and jittered, radii from r_min to 1 (a concave outline, convex when r_min is 1)."""
    step = 2 * np.pi / n
    ang = step * np.arange(n) + rng.uniform(-0.3, 0.3, size=n) * step
    return rng.uniform(r_min, 1.0, size=(n, 1)) * np.stack([np.cos(ang), np.sin(ang)], axis=1)


def fan_prisms(poly: np.ndarray, z0: float, z1: float) -> list[Polytope]:
    """A polygon star-shaped about the origin (corners anticlockwise), extruded from z0 to z1,
    as the triangles from the origin to each edge (each convex, together the polygon)."""
    nxt = np.roll(poly, -1, axis=0)
    return [Polytope.prism(np.array([[0.0, 0.0], p, q]), z0, z1) for p, q in zip(poly, nxt)]


def fit(prims: list[Polytope], w: float, l: float, h: float) -> list[Polytope]:
    """Polytopes turned so their footprint rectangle's short side runs along x, and stretched
    along x, y and z to a w x l rectangle and height h (the stretched footprint's own least
    rectangle may be a little smaller; ``build_object`` measures it)."""
    pts = np.concatenate([p.verts for p in prims])
    w0, l0, angle, centre = min_area_rect(pts[:, :2])
    rot = yaw_matrix(-np.rad2deg(angle))
    shift = -(rot @ np.array([centre[0], centre[1], pts[:, 2].min()]))
    scale = np.array([w / w0, l / l0, h / np.ptp(pts[:, 2])])
    return [p.moved(rot, shift).scaled(scale) for p in prims]
