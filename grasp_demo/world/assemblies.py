"""Opt-in shape families for the variety of real objects: unions of parts (crosses, T and L
pieces, stars, handled things, tables and chairs), rings and tori, open trays and boxes, thin
rods, random convex polytopes and extrusions of random polygons.

Their footprints are often wide where their bulk is narrow: the footprint's fill (its area over
w * l, ``shapes.footprint_fill``) runs from about 0.1 to 1. They are drawn only when a set names
them (``generate --families cross,ring,...``), so sets made without ``--families`` keep their
scenes. A family's parameters are the target w, l, h, a variant where it has several, and a
``seed`` from which its random arrangement is drawn, so a manifest's ``params`` rebuild it.
"""

from __future__ import annotations

import numpy as np

from . import parts
from .catalog import _r, family
from .geometry import Ellipsoid, Polytope, hull_polytope, lying_matrix

MIN_PART = 0.003  # the thinnest bar, leg or rod (half a pixel at 128 px)


def _seeded(w, l, h, rng, **extra) -> dict:
    return {"w": _r(w), "l": _r(l), "h": _r(h), "seed": int(rng.integers(2**31)), **extra}


def _setup(p: dict):
    return np.random.default_rng(p["seed"]), p["w"], p["l"], p["h"]


# --- unions of parts ----------------------------------------------------------------------

def _cross_prims(p):
    """Bar A along the length; bar B across it, at its middle (a cross), near an end (a T) or
    at an end with A at a side (an L), possibly skewed (an X); sometimes a third bar (an H)."""
    rng = np.random.default_rng(p["seed"])
    t = rng.uniform(0.12, 0.4)                      # bar width, in units of the short side
    ratio = max(p["l"] / p["w"], 1.0)
    xa = rng.choice([0.0, 0.0, 0.5 - t / 2])        # A in the middle, or at one side
    bars = [parts.bar((xa, -ratio / 2), (xa, ratio / 2), t, 0.0, 1.0)]
    spots = rng.uniform(-1, 1, size=2) * (ratio / 2 - t / 2)
    if rng.random() < 0.35:
        spots[0] = ratio / 2 - t / 2                # at the end: a T, or an L with A at a side
    for y in spots[: 1 + int(rng.random() < 0.35)]:
        skew = np.deg2rad(rng.uniform(-35, 35)) if rng.random() < 0.4 else 0.0
        dx, dy = 0.5 * np.cos(skew), 0.5 * np.sin(skew)
        bars.append(parts.bar((-dx, y - dy), (dx, y + dy), t, 0.0, rng.uniform(0.5, 1.0)))
    return parts.fit(bars, p["w"], p["l"], p["h"])


@family("cross", "2-3 bars crossing or meeting: crosses, T, L, X and H pieces, frames",
        _cross_prims, opt_in=True)
def _cross(w, l, h, rng):
    return _seeded(w, l, h, rng)


def _star_prims(p):
    """A polygonal hub and 3-5 arms of random lengths and widths radiating from it, the arms
    at most as high as the hub (a tripod foot, a caster base, a spinner, a starfish)."""
    rng = np.random.default_rng(p["seed"])
    n = int(rng.integers(3, 6))
    hub = parts.star_polygon(rng, 8, 1.0) * rng.uniform(0.12, 0.3)
    prims = [Polytope.prism(hub, 0.0, 1.0)]
    step = 2 * np.pi / n
    for k in range(n):
        a = step * k + rng.uniform(-0.25, 0.25) * step
        end = rng.uniform(0.55, 1.0) * np.array([np.cos(a), np.sin(a)])
        prims.append(parts.bar((0.0, 0.0), end, rng.uniform(0.1, 0.3), 0.0, rng.uniform(0.3, 1)))
    return parts.fit(prims, p["w"], p["l"], p["h"])


@family("star", "a hub with 3-5 arms: tripod and caster bases, spinners, star shapes",
        _star_prims, opt_in=True)
def _star(w, l, h, rng):
    return _seeded(w, l, h, rng)


def _handled_prims(p):
    """A body (a pan, a spoon's bowl, a brush's block) at one end of the length and a long thin
    handle from it to the other end, level or rising."""
    rng, w, l, h = _setup(p)
    d = min(w, l / 1.3)                             # the body's width; the handle makes up l
    yb = -l / 2 + d / 2
    th = float(np.clip(rng.uniform(0.1, 0.3) * d, MIN_PART, h))
    kind = p["kind"]
    if kind == "pan":
        body = parts.disc(d / 2 * rng.uniform(0.7, 0.95), 0.0, h, y=yb, r_top=d / 2)
        z0 = z1 = rng.uniform(0.5, 1.0) * (h - th) + th / 2
    elif kind == "spoon":
        body = Ellipsoid(np.array([0, yb, h / 2]), parts.EYE, np.array([d / 2, d / 2, h / 2]))
        z0, z1 = th / 2, rng.uniform(0.0, 1.0) * (h - th) + th / 2
    else:                                           # a brush or a scraper: a block
        body = Polytope.box([-d / 2, yb - d / 2, 0.0], [d / 2, yb + d / 2, h])
        z0 = z1 = th / 2 + rng.uniform(0, 1) * (h - th)
    end = th / 2 * rng.uniform(0.7, 1.0)           # the grip tapers to a rounded end
    tip = (0.0, l / 2 - end, z1)
    return [body, parts.rod((0, yb + 0.3 * d, z0), tip, th / 2, end), parts.ball(tip, end)]


@family("handled", "a body with a long handle: pans, spoons, ladles, brushes, scrapers",
        _handled_prims, opt_in=True)
def _handled(w, l, h, rng):
    return _seeded(w, l, h, rng, kind=str(rng.choice(["pan", "spoon", "brush"])))


def _furniture_prims(p):
    """A top on legs: a table (4 legs), a stool (round, 3 legs), a bench (2 panels) or a chair
    (a seat on 4 legs and a back standing on its rear edge)."""
    rng, w, l, h = _setup(p)
    kind = p["kind"]
    seat = h * rng.uniform(0.45, 0.6) if kind == "chair" else h
    tt = seat * rng.uniform(0.08, 0.2)              # the top's thickness
    s = max(MIN_PART, min(w, l) * rng.uniform(0.06, 0.15))  # the legs' side
    if kind == "stool":
        r = l / 2
        legs = [parts.disc(s / 2, 0.0, seat - tt, *(0.75 * r * np.array([np.cos(a), np.sin(a)])))
                for a in np.deg2rad([90, 210, 330]) + rng.uniform(0, 2 * np.pi)]
        return [parts.disc(r, seat - tt, seat)] + legs
    top = Polytope.box([-w / 2, -l / 2, seat - tt], [w / 2, l / 2, seat])
    inset = rng.uniform(0.0, 0.12)
    if kind == "bench":
        y = l / 2 - s / 2 - inset * l
        return [top] + [Polytope.box([-w / 2, sy * y - s / 2, 0],
                                     [w / 2, sy * y + s / 2, seat - tt]) for sy in (-1, 1)]
    cx, cy = w / 2 - s / 2 - inset * w, l / 2 - s / 2 - inset * l
    legs = [Polytope.box([sx * cx - s / 2, sy * cy - s / 2, 0], [sx * cx + s / 2, sy * cy + s / 2,
                                                                 seat - tt])
            for sx in (-1, 1) for sy in (-1, 1)]
    prims = [top] + legs
    if kind == "chair":                             # the back along a short side
        prims.append(Polytope.box([-w / 2, l / 2 - s, seat], [w / 2, l / 2, h]))
    return prims


@family("furniture", "a top on legs: tables, stools, benches, chairs (hollow underneath)",
        _furniture_prims, opt_in=True)
def _furniture(w, l, h, rng):
    kind = str(rng.choice(["table", "stool", "bench", "chair"]))
    return _seeded(w, l, h, rng, kind=kind)


# --- rings, trays, rods -------------------------------------------------------------------

def _ring_axes(p, rng) -> tuple[float, float]:
    """Outer semi-axes: an ellipse of w x l, or a circle of w or of l."""
    w, l = p["w"], p["l"]
    if p["round"]:
        d = w if rng.random() < 0.5 else l
        return d / 2, d / 2
    return w / 2, l / 2


def _ring_prims(p):
    """A band around an ellipse or a circle: of rectangular section (washers, tape, bangles,
    tubes when high) or round (tori: rubber rings, hoops); band widths from 8 to 50 %."""
    rng = np.random.default_rng(p["seed"])
    a, b = _ring_axes(p, rng)
    band = rng.uniform(0.08, 0.5)                   # of the smaller semi-axis
    r = p["h"] / 2
    if p["section"] == "round" and r < band * min(a, b):
        return parts.tube_band(a - r, b - r, r)
    return parts.flat_band(a, b, 1 - band, 0.0, p["h"])


@family("ring", "a ring or torus: washers, tape rolls, bangles, hoops, pipe sections",
        _ring_prims, opt_in=True)
def _ring(w, l, h, rng):
    return _seeded(w, l, h, rng, round=bool(rng.random() < 0.5),
                   section=str(rng.choice(["flat", "round"])))


def _tray_prims(p):
    """A base and walls as high as the object: a tray when low, an open box or a bin when
    high; rectangular (sometimes missing its front wall: a scoop, a drawer) or round."""
    rng, w, l, h = _setup(p)
    tb = max(MIN_PART / 2, h * rng.uniform(0.08, 0.25))   # the base's thickness
    tw = max(MIN_PART, min(w, l) * rng.uniform(0.03, 0.1))  # the walls'
    if p["round"]:
        r = (w if rng.random() < 0.5 else l) / 2
        return [parts.disc(r, 0.0, tb)] + parts.flat_band(r, r, 1 - tw / r, tb, h)
    walls = [Polytope.box([-w / 2, -l / 2, 0], [w / 2, l / 2, tb]),
             Polytope.box([-w / 2, -l / 2, tb], [-w / 2 + tw, l / 2, h]),
             Polytope.box([w / 2 - tw, -l / 2, tb], [w / 2, l / 2, h]),
             Polytope.box([-w / 2 + tw, l / 2 - tw, tb], [w / 2 - tw, l / 2, h])]
    if rng.random() < 0.75:
        walls.append(Polytope.box([-w / 2 + tw, -l / 2, tb], [w / 2 - tw, -l / 2 + tw, h]))
    return walls


@family("tray", "an open tray, box, bin or scoop: a base and thin walls, rectangular or round",
        _tray_prims, opt_in=True)
def _tray(w, l, h, rng):
    return _seeded(w, l, h, rng, round=bool(rng.random() < 0.3))


def _rod_points(kind: str, a: float, b: float, z: float) -> np.ndarray:
    """The bends of a wire of a kind within [-a, a] x [-b, b], at height z."""
    pts = {"straight": [(0, -b), (0, b)], "l": [(-a, -b), (-a, b), (a, b)],
           "v": [(-a, b), (0, -b), (a, b)], "u": [(-a, b), (-a, -b), (a, -b), (a, b)],
           "z": [(-a, b), (a, b), (-a, -b), (a, -b)]}[kind]
    return np.array([(x, y, z) for x, y in pts], float)


def _rod_prims(p):
    """A thin rod: lying straight or bent (an L key, a V, a U hairpin, a Z), as thick as the
    object is high; or, when high, standing on a disc foot with an arm at the top (a lamp, a
    stand, a towel holder)."""
    rng, w, l, h = _setup(p)
    if p["kind"] != "stand":
        r = h / 2
        kind = p["kind"] if w > h * 1.05 else "straight"
        return parts.polyline(_rod_points(kind, max(w / 2 - r, 0), l / 2 - r, r), r)
    tb = h * rng.uniform(0.03, 0.1)                 # the foot's thickness
    rp = max(MIN_PART / 2, w * rng.uniform(0.04, 0.12))
    yp = -l / 2 + w / 2                             # the pole at the foot's centre
    prims = [parts.disc(w / 2, 0.0, tb, y=yp)]
    if l - w > 4 * rp:                              # an arm along the length at the top
        top = (0.0, yp, h - rp)
        prims += [parts.rod((0, yp, tb), top, rp), parts.ball(top, rp),
                  parts.rod(top, (0.0, l / 2, h - rp), rp)]
    else:
        prims.append(parts.rod((0, yp, tb), (0, yp, h), rp))
    return prims


@family("rod", "thin rods: pens, sticks, bent wires and keys lying; stands with an arm",
        _rod_prims, opt_in=True)
def _rod(w, l, h, rng):
    if h > 0.04 or (h > 0.025 and rng.random() < 0.5):
        return _seeded(w, l, h, rng, kind="stand")
    return _seeded(w, l, h, rng, kind=str(rng.choice(["straight", "l", "v", "u", "z"])))


# --- solids -------------------------------------------------------------------------------

def _resting_turn(pts: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A rotation that puts a random face of the points' hull on which they would rest (the
    mean of its corners over the face) face down."""
    from scipy.spatial import ConvexHull
    hull = ConvexHull(pts)
    c = pts[hull.vertices].mean(axis=0)
    stable = []
    for simplex, eq in zip(hull.simplices, hull.equations):
        tri, n = pts[simplex], eq[:3]
        q = c - (c @ n + eq[3]) * n                 # the mean dropped onto the face's plane
        m = np.stack([tri[1] - tri[0], tri[2] - tri[0]], axis=1)
        uv = np.linalg.lstsq(m, q - tri[0], rcond=None)[0]
        if uv.min() >= 0 and uv.sum() <= 1:
            stable.append(n)
    n = stable[int(rng.integers(len(stable)))] if stable else hull.equations[0, :3]
    v, cos = np.cross(n, [0, 0, -1.0]), float(n @ [0, 0, -1.0])
    k = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + k + k @ k / (1 + cos) if cos > -1 + 1e-9 else np.diag([1.0, -1, -1])


def _polytope_prims(p):
    """The hull of 5-24 random points (from a stretched Gaussian or a cube), resting on a face
    it could rest on: pebbles, crystals, chunks, wedges, cut gems."""
    rng = np.random.default_rng(p["seed"])
    n = int(rng.integers(5, 25))
    if rng.random() < 0.5:
        pts = rng.normal(size=(n, 3)) * rng.uniform(0.5, 1.5, size=3)
    else:
        pts = rng.uniform(-1, 1, size=(n, 3))
    pts = pts @ _resting_turn(pts, rng).T
    return parts.fit([hull_polytope(pts)], p["w"], p["l"], p["h"])


@family("polytope", "a random convex polytope resting on a face: chunks, crystals, wedges",
        _polytope_prims, opt_in=True)
def _polytope(w, l, h, rng):
    return _seeded(w, l, h, rng)


def _extrusion_prims(p):
    """A random polygon (5-12 corners, star-shaped, often concave; a gear when its corners
    alternate) extruded: standing (a cut-out, a cookie cutter, a plate of that outline) or
    lying along its length (a profile bar: a rail, a channel)."""
    rng = np.random.default_rng(p["seed"])
    n = int(rng.integers(5, 13))
    poly = parts.star_polygon(rng, n, rng.uniform(0.25, 1.0))
    if rng.random() < 0.2:                          # a gear: every other corner pulled in
        poly[1::2] *= rng.uniform(0.5, 0.85)
    prims = parts.fan_prisms(poly, -1.0, 1.0)
    if p["lying"]:
        prims = [q.moved(lying_matrix(), np.zeros(3)) for q in prims]
    return parts.fit(prims, p["w"], p["l"], p["h"])


@family("extrusion", "a random polygon extruded, standing (cut-outs) or lying (profile bars)",
        _extrusion_prims, opt_in=True)
def _extrusion(w, l, h, rng):
    return _seeded(w, l, h, rng, lying=bool(rng.random() < 0.3))
