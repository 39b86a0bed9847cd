"""Numpy ray caster for §2–3: table with its front edge, floor, optional wall, the object, one
directional light with ambient term and cast shadows, faint texture, noise and blur.

``render_views(scene)`` is a pure function of the scene: the same scene gives the same bytes.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from .camera import Camera, ring
from .geometry import Primitive, faceted, yaw_matrix
from .scene import Appearance, Scene
from .shapes import build_object

FLOOR_Z = -0.75
WALL_HEIGHT, WALL_THICKNESS = 0.15, 0.02
SHADOW_BIAS = 1e-4

OBJECT, TABLE, WALL, FLOOR = 0, 1, 2, 3  # surface roles, for albedo and texture


@dataclass
class _Bound:
    center: np.ndarray
    radius: float


def lay_bound(prims: list[Primitive]) -> _Bound:
    """A sphere around all primitives (for culling rays before testing each one)."""
    centre = np.mean([p.center for p in prims], axis=0)
    radius = max(np.linalg.norm(p.center - centre) + p.radius for p in prims)
    return _Bound(centre, float(radius))


@dataclass(frozen=True)
class Layout:
    """The world-frame geometry of a scene; ``bound`` is ``lay_bound(object_prims)``, made once."""

    object_prims: list[Primitive]
    y_edge: float
    y_wall: float | None
    thickness: float
    bound: _Bound | None = None

    def __post_init__(self) -> None:
        if self.bound is None:
            object.__setattr__(self, "bound", lay_bound(self.object_prims))


def object_extents(prims: list[Primitive]) -> tuple[float, float]:
    """(r_front, r_back): the footprint's greatest extents towards -y and +y."""
    pts = np.concatenate([p.points() for p in prims])
    return float(-pts[:, 1].min()), float(pts[:, 1].max())


def layout(scene: Scene, facets: int = 0) -> Layout:
    """The scene's geometry in the world frame; ``facets`` = k draws its curved primitives as
    meshes of k segments (``geometry.faceted``), made in the object's own frame, where its w,
    l and h are measured; the table edge and the wall are placed at the gaps e and g from the
    object drawn, mesh or not."""
    obj = build_object(scene.shape, scene.params)
    rot, zero = yaw_matrix(scene.yaw_deg), np.zeros(3)
    prims = [(faceted(p, facets) if facets else p).moved(rot, zero) for p in obj.primitives]
    r_front, r_back = object_extents(prims)
    y_edge = -(r_front + scene.e)
    y_wall = None if scene.g is None else r_back + scene.g
    return Layout(prims, y_edge, y_wall, scene.appearance.table_thickness)


# Environment faces: (role, outward normal). Planes are handled analytically in structure-of-
# arrays form, where an origin or a direction may be a scalar per component (camera centre, light).
FACES = [(TABLE, (0, 0, 1)), (TABLE, (0, -1, 0)), (FLOOR, (0, 0, 1)),
         (WALL, (0, -1, 0)), (WALL, (0, 1, 0)), (WALL, (0, 0, 1))]
FACE_ROLE = np.array([r for r, _ in FACES] + [OBJECT], dtype=np.int8)
FACE_NORMAL = np.array([n for _, n in FACES] + [(0, 0, 0)], dtype=float)
OBJ_FACE = len(FACES)


def env_hit(o, d, lay: Layout, want_floor: bool = True):
    """Nearest environment face along rays o + t d: (t, face index), ``inf``/-1 for none.

    ``o`` and ``d`` are 3-tuples whose items are arrays or scalars (broadcast together). The
    table top and the wall extend without bound in x and the table backwards in y (the spec asks
    for at least 2 either side and 2 deep); the floor lies under everything.
    """
    with np.errstate(divide="ignore", invalid="ignore"):  # rays parallel to a plane
        return _env_hit(o, d, lay, want_floor)


def _env_hit(o, d, lay: Layout, want_floor: bool):
    # Faces are tested in order, each taking the rays it meets nearer than the best so far. Where
    # a direction component is one scalar (the light), a face turned away from it is skipped: its
    # test would be false for every ray.
    ox, oy, oz = o
    dx, dy, dz = d
    ye = lay.y_edge
    t = -oz / dz                                   # table top, z = 0, y >= y_edge
    top = t > 1e-7
    top &= oy + t * dy >= ye
    best = np.where(top, t, np.inf)
    face = top.astype(np.int8)
    face -= 1
    if not _away(dy, positive=True):
        t = (ye - oy) / dy                         # front face of the table
        z = oz + t * dz
        hit = t > 1e-7
        hit &= dy > 0
        hit &= z <= 0
        hit &= z >= -lay.thickness
        hit &= ~top
        np.copyto(best, t, where=hit)
        np.copyto(face, 1, where=hit)
    if want_floor:
        t = (FLOOR_Z - oz) / dz                    # the floor meets only what the table misses
        hit = t > 1e-7
        hit &= ~np.isfinite(best)
        np.copyto(best, t, where=hit)
        np.copyto(face, 2, where=hit)
    if lay.y_wall is not None:
        yw, yb = lay.y_wall, lay.y_wall + WALL_THICKNESS
        for k, value, positive in ((3, yw, True), (4, yb, False)):
            if _away(dy, positive):
                continue
            t = (value - oy) / dy                  # front and back faces of the wall
            z = oz + t * dz
            hit = t > 1e-7
            hit &= dy > 0 if positive else dy < 0
            hit &= z >= 0
            hit &= z <= WALL_HEIGHT
            hit &= t < best
            np.copyto(best, t, where=hit)
            np.copyto(face, k, where=hit)
        t = (WALL_HEIGHT - oz) / dz                # its top
        y = oy + t * dy
        hit = t > 1e-7
        hit &= y >= yw
        hit &= y <= yb
        hit &= t < best
        np.copyto(best, t, where=hit)
        np.copyto(face, 5, where=hit)
    return best, face


def _away(component, positive: bool) -> bool:
    """Whether a direction component is one scalar (the light) that is not > 0 (``positive``)
    or not < 0: a face that needs it so is met by no ray. Arrays (camera rays) are not tested."""
    if np.ndim(component) != 0:
        return False
    return not (component > 0 if positive else component < 0)


def _near_sphere(o: np.ndarray, d: np.ndarray, prim) -> np.ndarray:
    """Rays that pass within the primitive's bounding sphere and not wholly behind it. ``o`` and
    ``d`` are (N, 3) arrays, or one of them a (3,) vector shared by all rays; (N, 3) origins
    broadcast from one vector (stride 0) are one camera's, whose |rel|^2 is one number."""
    rel = prim.center - o
    if rel.ndim == 1:            # one origin (a camera), many directions
        along, rel2 = d @ rel, rel @ rel
    elif d.ndim == 1:            # many origins, one direction (the light)
        along, rel2 = rel @ d, np.einsum("ij,ij->i", rel, rel)
    else:
        along = np.einsum("ij,ij->i", rel, d)
        if len(o) > 1 and o.strides[0] == 0:
            # one camera's rays: einsum sums each row on its own, so two equal rows give the
            # bits of N, and |rel|^2 is one number
            rel2 = np.einsum("ij,ij->i", rel[:2], rel[:2])[:1]
        else:
            rel2 = np.einsum("ij,ij->i", rel, rel)
    return (rel2 - along ** 2 <= prim.radius ** 2 * 1.0001) & (along > -prim.radius)


def object_hit(o: np.ndarray, d: np.ndarray, prims: list[Primitive], any_hit: bool = False,
               bound: _Bound | None = None, normals: bool = True):
    """Nearest object hit of rays: distance (N,) and normal (N, 3). ``o`` and ``d`` are (N, 3)
    arrays, or one of them a (3,) vector shared by all rays. ``bound`` is ``lay_bound(prims)``
    where the caller has it; ``normals`` False gives None for the normals (not computed)."""
    return object_hits([(o, d)], prims, any_hit, bound, normals)[0]


def object_hits(bundles: list[tuple[np.ndarray, np.ndarray]], prims: list[Primitive],
                any_hit: bool = False, bound: _Bound | None = None, normals: bool = True):
    """``object_hit`` of several ray bundles (o, d) at once (a scene's views), to the bit: each
    bundle meets the object's sphere on its own, as ``object_hit`` does, and the primitives then
    take the rays of all bundles together, except that a bundle with one ray alone for a
    primitive is given to it alone (a one-row product goes another way than a row of many; every
    other step computes each ray on its own). Returns [(t, normal)] per bundle."""
    bound = lay_bound(prims) if bound is None else bound
    sizes, nears = [], []
    for o, d in bundles:
        sizes.append(len(d) if d.ndim == 2 else len(o))
        nears.append(np.nonzero(_near_sphere(o, d, bound))[0])
    counts = [len(near) for near in nears]
    total = sum(counts)
    sub_best = np.full(total, np.inf)
    sub_normal = np.zeros((total, 3)) if normals else None
    if total:
        o_1, d_1, o_n, d_n = _bundle_rows(bundles, nears)
        group = np.repeat(np.arange(len(bundles)), counts) if len(bundles) > 1 else None
        _prims_hit(o_1, d_1, o_n, d_n, group, prims, any_hit, sub_best, sub_normal)
    out, start = [], 0
    for n, near in zip(sizes, nears):
        best = np.full(n, np.inf)
        normal = np.zeros((n, 3)) if normals else None
        if len(near):
            best[near] = sub_best[start:start + len(near)]
            if normals:
                normal[near] = sub_normal[start:start + len(near)]
        out.append((best, normal))
        start += len(near)
    return out


def _bundle_rows(bundles, nears):
    """The near rays of all bundles as float64 (M, 3) origins and directions for the primitives.
    A vector that every ray shares (one bundle's camera centre, or one light for all) comes back
    alone as well (o_1 / d_1), for the primitives to compute with once (``geometry._once``); the
    directions are always rows (for the sphere tests' einsum, in the layout it always had)."""
    live = [(o, d, near) for (o, d), near in zip(bundles, nears) if len(near)]
    o_1 = d_1 = None
    if len(live) == 1 and live[0][0].ndim == 1:
        o_1 = live[0][0].astype(np.float64, copy=False)
    if all(d.ndim == 1 for _, d, _ in live) and all(
            np.array_equal(d, live[0][1]) for _, d, _ in live):
        d_1 = live[0][1].astype(np.float64, copy=False)

    def rows(x, near):
        if x.ndim == 2:
            return x[near].astype(np.float64, copy=False)
        return np.broadcast_to(x.astype(np.float64, copy=False), (len(near), 3))

    if o_1 is not None:
        o_n = np.broadcast_to(o_1, (len(live[0][2]), 3))
    else:
        o_n = np.concatenate([rows(o, near) for o, _, near in live])
    d_n = np.concatenate([rows(d, near) for _, d, near in live])
    return o_1, d_1, o_n, d_n


def _prims_hit(o_1, d_1, o_n, d_n, group, prims, any_hit, sub_best, sub_normal) -> None:
    """The primitives' nearest hits of rays (o_n, d_n), into ``sub_best`` and ``sub_normal``
    (None: no normals); ``group`` gives each ray's bundle (None: one bundle)."""
    normals = sub_normal is not None
    m = len(d_n)
    pool = np.arange(m)  # the rays still to test (any_hit: those not yet blocked)
    for prim in prims:
        if any_hit and len(pool) < m:
            close = _near_sphere(o_n[pool] if o_1 is None else o_n[:len(pool)], d_n[pool],
                                 prim)
        else:
            close = _near_sphere(o_n, d_n, prim)
        idx = pool[close] if len(pool) < m else np.nonzero(close)[0]
        for sel in _chunks(_by_row_count(idx, group)):
            o_i = o_n[sel] if o_1 is None else np.broadcast_to(o_1, (len(sel), 3))
            d_i = d_n[sel] if d_1 is None else np.broadcast_to(d_1, (len(sel), 3))
            t, nrm = prim.hit(o_i, d_i, normals)
            closer = t < sub_best[sel]
            won = sel[closer]
            sub_best[won] = t[closer]
            if normals:
                sub_normal[won] = nrm[closer]
        if any_hit:
            pool = pool[~np.isfinite(sub_best[pool])]
            if len(pool) == 0:
                break


CHUNK = 4096  # rays a primitive takes at once: larger temporaries fall out of the cache


def _chunks(sets: list[np.ndarray]) -> list[np.ndarray]:
    """The index sets cut into pieces of about CHUNK rays, none of them a single ray where the
    set had more (each ray of a product of two or more rows gets the same bits)."""
    out = []
    for sel in sets:
        if len(sel) <= CHUNK + 1:
            out.append(sel)
            continue
        cuts = list(range(CHUNK, len(sel), CHUNK))
        if len(sel) - cuts[-1] == 1:
            cuts.pop()  # the last ray joins the piece before it
        out.extend(np.split(sel, cuts))
    return out


def _by_row_count(idx: np.ndarray, group: np.ndarray | None) -> list[np.ndarray]:
    """``idx`` as the index sets to hit at once: all of them, but where ``group`` is given, a
    bundle with a single ray in ``idx`` has it in a set of its own."""
    if len(idx) == 0:
        return []
    if group is None:
        return [idx]
    g = group[idx]
    lone = np.bincount(g)[g] == 1
    if not lone.any():
        return [idx]
    sets = [idx[~lone]] if not lone.all() else []
    return sets + [idx[i:i + 1] for i in np.nonzero(lone)[0]]


@lru_cache(maxsize=64)
def _texture_waves(seed: int) -> tuple[tuple[float, float, float], ...]:
    """The texture's three plane waves (kx, ky, phase), drawn from ``texture_seed``."""
    rng = np.random.default_rng(seed)
    k = rng.normal(size=(3, 2)) * rng.uniform(15, 90, size=(3, 1))
    phase = rng.uniform(0, 2 * np.pi, size=3)
    return tuple((float(k[i, 0]), float(k[i, 1]), float(phase[i])) for i in range(3))


def _texture(x: np.ndarray, y: np.ndarray, app: Appearance) -> np.ndarray:
    """A faint multiplicative texture in world x, y: 1 + amplitude * (mean of sinusoids)."""
    field = None
    for kx, ky, phase in _texture_waves(app.texture_seed):
        arg = kx * x
        arg += ky * y
        arg += phase
        wave = np.sin(arg)
        if field is None:
            field = wave
        else:
            field += wave
    field /= 3
    field *= app.texture
    field += 1
    return field


def light_direction(app: Appearance) -> np.ndarray:
    el, az = np.deg2rad(app.light_elevation_deg), np.deg2rad(app.light_azimuth_deg)
    return np.array([np.cos(el) * np.sin(az), -np.cos(el) * np.cos(az), np.sin(el)])


def _near_bound_soa(px, py, pz, direction, bound: "_Bound") -> np.ndarray:
    """Structure-of-arrays bounding-sphere test for rays from many origins in one direction, or
    from one origin (scalars px, py, pz) in many directions (arrays in ``direction``)."""
    rx, ry, rz = bound.center[0] - px, bound.center[1] - py, bound.center[2] - pz
    dx, dy, dz = direction
    limit = bound.radius ** 2 * 1.0001
    along = rx * dx
    along += ry * dy
    along += rz * dz
    ahead = along > -bound.radius
    if np.ndim(rx) == 0:         # one origin: |rel|^2 is one number
        rel2 = rx * rx + ry * ry + rz * rz
        along *= along
        np.subtract(rel2, along, out=along)
        out = along <= limit
    else:
        rx *= rx
        ry *= ry
        rx += ry
        rz *= rz
        rx += rz
        along *= along
        rx -= along
        out = rx <= limit
    out &= ahead
    return out


def in_shadow_sets(points: list[tuple], light: np.ndarray, lay: Layout) -> list[np.ndarray]:
    """For each set of surface points (px, py, pz) (a scene's views): True where the ray
    towards the light meets the object, the wall or the table (the floor is below everything and
    casts nothing). The plane and sphere tests run set by set (arrays that stay in cache), the
    object's for all sets at once (``object_hits``, one bundle per set)."""
    L = tuple(map(float, light))
    out, cands, bundles = [], [], []
    for px, py, pz in points:
        # Step off the surface towards the light, so a surface does not shadow itself.
        px, py, pz = px + SHADOW_BIAS * L[0], py + SHADOW_BIAS * L[1], pz + SHADOW_BIAS * L[2]
        t, _ = env_hit((px, py, pz), L, lay, want_floor=False)
        blocked = np.isfinite(t)
        free = _near_bound_soa(px, py, pz, L, lay.bound)
        free &= ~blocked
        cand = np.nonzero(free)[0]
        if len(cand):
            origins = np.empty((len(cand), 3))
            origins[:, 0], origins[:, 1], origins[:, 2] = px[cand], py[cand], pz[cand]
            bundles.append((origins, light))
            cands.append((blocked, cand))
        out.append(blocked)
    if bundles:
        hits = object_hits(bundles, lay.object_prims, any_hit=True, bound=lay.bound,
                           normals=False)
        for (blocked, cand), (t_obj, _) in zip(cands, hits):
            blocked[cand[np.isfinite(t_obj)]] = True
    return out


def _by_face(values: np.ndarray) -> np.ndarray:
    """A per-face table (OBJ_FACE + 1 values) indexed by ``face.view(np.uint8)``: entry 255,
    a miss (face -1), holds the last value, as ``values[-1]`` gave."""
    out = np.zeros(256, dtype=values.dtype)
    out[:len(values)] = values
    out[255] = values[-1]
    return out


class _View:
    """One camera's rays and what they meet: the planes first, then the object."""

    def __init__(self, cam: Camera, lay: Layout, light: np.ndarray) -> None:
        self.cam = cam
        self.d = cam.rays_soa()  # float32 for the planes; objects are hit in float64
        self.o = tuple(map(float, cam.centre))
        self.t, self.face = env_hit(self.o, self.d, lay)
        # the sphere test runs in float64 (the bound's centre is): cast the directions once
        d64 = tuple(c.astype(np.float64) for c in self.d)
        self.near = np.nonzero(_near_bound_soa(*self.o, d64, lay.bound))[0]
        self.face_index = self.face.view(np.uint8)  # faces 0 .. OBJ_FACE; a miss (-1): 255
        self.ndotl = np.take(_by_face(np.maximum(0.0, FACE_NORMAL @ light).astype(np.float32)),
                             self.face_index)
        self.d_near = np.empty((len(self.near), 3))
        for k in range(3):
            self.d_near[:, k] = d64[k][self.near]

    def take_object(self, t_obj: np.ndarray, n_obj: np.ndarray, light: np.ndarray) -> None:
        """The object's hits of the near rays, where nearer than the planes."""
        near = self.near
        closer = t_obj < self.t[near]
        obj = near[closer]
        self.t[obj], self.face[obj] = t_obj[closer], OBJ_FACE
        self.ndotl[obj] = np.maximum(0.0, n_obj[closer] @ light)

    def points(self) -> None:
        """The surface points the rays meet (the camera's centre where they meet nothing)."""
        self.hit = self.face >= 0
        self.miss = ~self.hit
        t = self.t.astype(np.float32, copy=False)
        np.copyto(t, 0.0, where=self.miss)
        (ox, oy, oz), (dx, dy, dz) = self.o, self.d
        self.p = (ox + t * dx, oy + t * dy, oz + t * dz)

    def brightness(self, app: Appearance, object_texture: bool) -> np.ndarray:
        px, py, pz = self.p
        albedo = np.take(_by_face(np.array([app.albedo_object, app.albedo_table,
                                            app.albedo_wall, app.albedo_floor],
                                           dtype=np.float32)[FACE_ROLE]), self.face_index)
        if app.texture > 0:
            # computed for every pixel and applied where textured: each pixel's value is the
            # same (elementwise, numpy's float32 sin included), without gathering them
            env = self.hit if object_texture else self.face_index < OBJ_FACE
            np.multiply(albedo, _texture(px, py + pz, app), out=albedo, where=env)
        out = self.ndotl
        out *= 1 - app.ambient
        out += app.ambient
        out *= albedo
        np.copyto(out, app.albedo_background, where=self.miss)
        return out.reshape(self.cam.size, self.cam.size)


def shade_views(cams: list[Camera], lay: Layout, app: Appearance,
                object_texture: bool = False) -> list[np.ndarray]:
    """Brightness in [0, 1] of every pixel of each view of one scene (§3 Lambertian model,
    shadows); the object's hits and the shadows of all views are cast together (``object_hits``,
    ``in_shadow_sets``), each view's pixels the same bits as alone.

    The faint texture lies on the table, the wall and the floor; ``object_texture`` lays it on
    the object too (a renderer variant: §3 does not say which surfaces may be textured)."""
    light = light_direction(app)
    views = [_View(cam, lay, light) for cam in cams]
    with_near = [v for v in views if len(v.near)]
    if with_near:
        hits = object_hits([(v.cam.centre, v.d_near) for v in with_near], lay.object_prims,
                           bound=lay.bound)
        for v, (t_obj, n_obj) in zip(with_near, hits):
            v.take_object(t_obj, n_obj, light)
    for v in views:
        v.points()
    if app.shadows:
        lits = [np.nonzero(v.ndotl > 0)[0] for v in views]
        shadowed = in_shadow_sets([tuple(c[lit] for c in v.p) for v, lit in zip(views, lits)],
                                  light, lay)
        for v, lit, blocked in zip(views, lits, shadowed):
            v.ndotl[lit[blocked]] = 0.0
    return [v.brightness(app, object_texture) for v in views]


def gaussian_blur(img: np.ndarray, sigma: float) -> np.ndarray:
    """Separable Gaussian blur of (..., H, W) with edge padding (a new array; ``img`` is kept).

    Each pass adds the weighted taps in order, the sum of ``weight * shifted image`` from the
    first tap to the last, accumulated in place."""
    if sigma <= 0:
        return img
    rad = max(1, int(np.ceil(3 * sigma)))
    x = np.arange(-rad, rad + 1)
    k = np.exp(-0.5 * (x / sigma) ** 2)
    k /= k.sum()
    weights = [float(wt) for wt in k]
    lead = [(0, 0)] * (img.ndim - 2)
    img = _taps(np.pad(img, lead + [(0, 0), (rad, rad)], mode="edge"), weights, axis=-1)
    return _taps(np.pad(img, lead + [(rad, rad), (0, 0)], mode="edge"), weights, axis=-2)


def _taps(padded: np.ndarray, weights: list[float], axis: int) -> np.ndarray:
    n = padded.shape[axis] - len(weights) + 1
    window = (lambda i: padded[..., i:i + n]) if axis == -1 else (lambda i: padded[..., i:i + n, :])
    acc = weights[0] * window(0)
    term = np.empty_like(acc)
    for i, wt in enumerate(weights[1:], start=1):
        np.multiply(window(i), wt, out=term)
        acc += term
    return acc


def render_views(scene: Scene, n_views: int = 6, size: int = 128, jitter: bool = False,
                 cameras: list[Camera] | None = None, supersample: int = 1,
                 object_texture: bool = False, facets: int = 0) -> np.ndarray:
    """Render the scene's V views as 8-bit grayscale, shape (V, S, S).

    Jitter, noise and texture are drawn from ``scene.seed``, so the output is deterministic.
    Two renderer variants, for measuring how a model copes with renderers other than the one it
    was trained on (both off by default, both within §3): ``supersample`` = k casts k x k rays a
    pixel and averages them (antialiased edges, as most rasterisers and path tracers give; the
    cameras and their jitter are the same, blur and noise are applied after), and
    ``object_texture`` lays the scene's faint texture on the object as well; ``facets`` = k
    draws the curved surfaces as flat-shaded meshes of k segments around, as a mesh renderer
    with a coarse tessellation would (0: exact surfaces; the scene and its label are the same).
    """
    if size < 1:
        raise ValueError(f"size must be positive, got {size}")
    if supersample < 1 or (supersample > 1 and cameras is not None):
        raise ValueError(f"supersample must be a positive integer, and 1 with explicit cameras; "
                         f"got {supersample}")
    rng = np.random.default_rng([scene.seed, 2])
    if cameras is None:
        cameras = ring(n_views, size * supersample, rng if jitter else None)
    lay = layout(scene, facets)
    app = scene.appearance
    img = np.stack(shade_views(cameras, lay, app, object_texture))
    if supersample > 1:
        V, k = img.shape[0], supersample
        img = img.reshape(V, size, k, size, k).mean(axis=(2, 4))
    img = gaussian_blur(img, app.blur_sigma)  # a new array from here on: updated in place
    if app.noise_sigma > 0:
        noise = rng.standard_normal(size=img.shape, dtype=np.float32)
        noise *= app.noise_sigma
        img += noise
    img *= 255
    np.round(img, out=img)
    np.clip(img, 0, 255, out=img)
    return img.astype(np.uint8)
