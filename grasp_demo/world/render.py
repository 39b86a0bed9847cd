"""Numpy ray caster for §2–3: table with its front edge, floor, optional wall, the object, one
directional light with ambient term and cast shadows, faint texture, noise and blur.

``render_views(scene)`` is a pure function of the scene: the same scene gives the same bytes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .camera import Camera, ring
from .geometry import Primitive, faceted, yaw_matrix
from .scene import Appearance, Scene
from .shapes import build_object

FLOOR_Z = -0.75
WALL_HEIGHT, WALL_THICKNESS = 0.15, 0.02
SHADOW_BIAS = 1e-4

OBJECT, TABLE, WALL, FLOOR = 0, 1, 2, 3  # surface roles, for albedo and texture


@dataclass(frozen=True)
class Layout:
    """The world-frame geometry of a scene."""

    object_prims: list[Primitive]
    y_edge: float
    y_wall: float | None
    thickness: float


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
    ox, oy, oz = o
    dx, dy, dz = d
    ye = lay.y_edge
    t = -oz / dz                                   # table top, z = 0, y >= y_edge
    top = (t > 1e-7) & (oy + t * dy >= ye)
    best = np.where(top, t, np.inf)
    face = np.where(top, 0, -1).astype(np.int8)
    t = (ye - oy) / dy                             # front face of the table
    z = oz + t * dz
    hit = ~top & (t > 1e-7) & (dy > 0) & (z <= 0) & (z >= -lay.thickness)
    best, face = np.where(hit, t, best), np.where(hit, 1, face)
    if want_floor:
        t = (FLOOR_Z - oz) / dz                    # the floor meets only what the table misses
        hit = ~np.isfinite(best) & (t > 1e-7)
        best, face = np.where(hit, t, best), np.where(hit, 2, face)
    if lay.y_wall is not None:
        yw, yb = lay.y_wall, lay.y_wall + WALL_THICKNESS
        for k, value, facing in ((3, yw, dy > 0), (4, yb, dy < 0)):
            t = (value - oy) / dy                  # front and back faces of the wall
            z = oz + t * dz
            hit = facing & (t > 1e-7) & (z >= 0) & (z <= WALL_HEIGHT) & (t < best)
            best, face = np.where(hit, t, best), np.where(hit, k, face)
        t = (WALL_HEIGHT - oz) / dz                # its top
        y = oy + t * dy
        hit = (t > 1e-7) & (y >= yw) & (y <= yb) & (t < best)
        best, face = np.where(hit, t, best), np.where(hit, 5, face)
    return best, face


def _near_sphere(o: np.ndarray, d: np.ndarray, prim: Primitive) -> np.ndarray:
    """Rays that pass within the primitive's bounding sphere and not wholly behind it. ``o`` and
    ``d`` are (N, 3) arrays, or one of them a (3,) vector shared by all rays."""
    rel = prim.center - o
    if rel.ndim == 1:            # one origin (a camera), many directions
        along, rel2 = d @ rel, rel @ rel
    elif d.ndim == 1:            # many origins, one direction (the light)
        along, rel2 = rel @ d, np.einsum("ij,ij->i", rel, rel)
    else:
        along, rel2 = np.einsum("ij,ij->i", rel, d), np.einsum("ij,ij->i", rel, rel)
    return (rel2 - along ** 2 <= prim.radius ** 2 * 1.0001) & (along > -prim.radius)


def object_hit(o: np.ndarray, d: np.ndarray, prims: list[Primitive], any_hit: bool = False):
    """Nearest object hit of rays: distance (N,) and normal (N, 3). ``o`` and ``d`` are (N, 3)
    arrays, or one of them a (3,) vector shared by all rays."""
    n = len(d) if d.ndim == 2 else len(o)
    best = np.full(n, np.inf)
    normal = np.zeros((n, 3))
    near = np.nonzero(_near_sphere(o, d, lay_bound(prims)))[0]  # one test for the whole object
    if len(near) == 0:
        return best, normal
    o_n = (o[near] if o.ndim == 2 else np.broadcast_to(o, (len(near), 3))).astype(np.float64)
    d_n = (d[near] if d.ndim == 2 else np.broadcast_to(d, (len(near), 3))).astype(np.float64)
    sub_best = np.full(len(near), np.inf)
    for prim in prims:
        idx = np.nonzero(_near_sphere(o_n, d_n, prim) & ~(any_hit & np.isfinite(sub_best)))[0]
        if len(idx) == 0:
            continue
        t, nrm = prim.hit(o_n[idx], d_n[idx])
        closer = t < sub_best[idx]
        sub_best[idx[closer]] = t[closer]
        normal[near[idx[closer]]] = nrm[closer]
    best[near] = sub_best
    return best, normal


@dataclass
class _Bound:
    center: np.ndarray
    radius: float


def lay_bound(prims: list[Primitive]) -> _Bound:
    """A sphere around all primitives (for culling rays before testing each one)."""
    centre = np.mean([p.center for p in prims], axis=0)
    radius = max(np.linalg.norm(p.center - centre) + p.radius for p in prims)
    return _Bound(centre, float(radius))


def _texture(x: np.ndarray, y: np.ndarray, app: Appearance) -> np.ndarray:
    """A faint multiplicative texture in world x, y: 1 + amplitude * (mean of sinusoids)."""
    rng = np.random.default_rng(app.texture_seed)
    k = rng.normal(size=(3, 2)) * rng.uniform(15, 90, size=(3, 1))
    phase = rng.uniform(0, 2 * np.pi, size=3)
    field = sum(np.sin(float(k[i, 0]) * x + float(k[i, 1]) * y + float(phase[i]))
                for i in range(3)) / 3
    return 1 + app.texture * field


def light_direction(app: Appearance) -> np.ndarray:
    el, az = np.deg2rad(app.light_elevation_deg), np.deg2rad(app.light_azimuth_deg)
    return np.array([np.cos(el) * np.sin(az), -np.cos(el) * np.cos(az), np.sin(el)])


def _near_bound_soa(px, py, pz, direction, bound: "_Bound") -> np.ndarray:
    """Structure-of-arrays bounding-sphere test for rays from many origins in one direction, or
    from one origin (scalars px, py, pz) in many directions (arrays in ``direction``)."""
    rx, ry, rz = bound.center[0] - px, bound.center[1] - py, bound.center[2] - pz
    dx, dy, dz = direction
    along = rx * dx + ry * dy + rz * dz
    return (rx * rx + ry * ry + rz * rz - along * along <= bound.radius ** 2 * 1.0001) & \
        (along > -bound.radius)


def in_shadow(px, py, pz, light: np.ndarray, lay: Layout) -> np.ndarray:
    """True where the ray from surface points (px, py, pz) towards the light meets the object,
    the wall or the table (the floor is below everything and casts nothing)."""
    L = tuple(map(float, light))
    # Step off the surface towards the light, so a surface does not shadow itself.
    px, py, pz = px + SHADOW_BIAS * L[0], py + SHADOW_BIAS * L[1], pz + SHADOW_BIAS * L[2]
    t, _ = env_hit((px, py, pz), L, lay, want_floor=False)
    blocked = np.isfinite(t)
    cand = np.nonzero(~blocked & _near_bound_soa(px, py, pz, L, lay_bound(lay.object_prims)))[0]
    if len(cand):
        origins = np.stack([px[cand], py[cand], pz[cand]], axis=1).astype(np.float64)
        t_obj, _ = object_hit(origins, light, lay.object_prims, any_hit=True)
        blocked[cand[np.isfinite(t_obj)]] = True
    return blocked


def shade(cam: Camera, lay: Layout, app: Appearance, object_texture: bool = False) -> np.ndarray:
    """Brightness in [0, 1] of every pixel of one view (§3 Lambertian model, shadows).

    The faint texture lies on the table, the wall and the floor; ``object_texture`` lays it on
    the object too (a renderer variant: §3 does not say which surfaces may be textured)."""
    dx, dy, dz = cam.rays_soa()  # float32 for the planes; objects are hit in float64
    ox, oy, oz = map(float, cam.centre)
    light = light_direction(app)
    t, face = env_hit((ox, oy, oz), (dx, dy, dz), lay)
    near = np.nonzero(_near_bound_soa(ox, oy, oz, (dx, dy, dz), lay_bound(lay.object_prims)))[0]
    ndotl = np.maximum(0.0, FACE_NORMAL @ light).astype(np.float32)[face]
    if len(near):
        d_near = np.stack([dx[near], dy[near], dz[near]], axis=1).astype(np.float64)
        t_obj, n_obj = object_hit(cam.centre, d_near, lay.object_prims)
        closer = t_obj < t[near]
        obj = near[closer]
        t[obj], face[obj] = t_obj[closer], OBJ_FACE
        ndotl[obj] = np.maximum(0.0, n_obj[closer] @ light)
    hit = face >= 0
    t = np.where(hit, t, 0.0).astype(np.float32)
    px, py, pz = ox + t * dx, oy + t * dy, oz + t * dz
    if app.shadows:
        lit = np.nonzero(ndotl > 0)[0]
        ndotl[lit[in_shadow(px[lit], py[lit], pz[lit], light, lay)]] = 0.0
    role = FACE_ROLE[face]
    albedo = np.array([app.albedo_object, app.albedo_table, app.albedo_wall,
                       app.albedo_floor], dtype=np.float32)[role]
    if app.texture > 0:
        env = np.nonzero(hit if object_texture else hit & (role != OBJECT))[0]
        albedo[env] *= _texture(px[env], py[env] + pz[env], app)
    out = albedo * (app.ambient + (1 - app.ambient) * ndotl)
    out[~hit] = app.albedo_background
    return out.reshape(cam.size, cam.size)


def gaussian_blur(img: np.ndarray, sigma: float) -> np.ndarray:
    """Separable Gaussian blur of (..., H, W) with edge padding."""
    if sigma <= 0:
        return img
    rad = max(1, int(np.ceil(3 * sigma)))
    x = np.arange(-rad, rad + 1)
    k = np.exp(-0.5 * (x / sigma) ** 2)
    k /= k.sum()
    h, w = img.shape[-2:]
    padded = np.pad(img, [(0, 0)] * (img.ndim - 2) + [(0, 0), (rad, rad)], mode="edge")
    img = sum(float(wt) * padded[..., :, i:i + w] for i, wt in enumerate(k))
    padded = np.pad(img, [(0, 0)] * (img.ndim - 2) + [(rad, rad), (0, 0)], mode="edge")
    return sum(float(wt) * padded[..., i:i + h, :] for i, wt in enumerate(k))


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
    img = np.stack([shade(cam, lay, app, object_texture) for cam in cameras])
    if supersample > 1:
        V, k = img.shape[0], supersample
        img = img.reshape(V, size, k, size, k).mean(axis=(2, 4))
    img = gaussian_blur(img, app.blur_sigma)
    if app.noise_sigma > 0:
        img = img + app.noise_sigma * rng.standard_normal(size=img.shape, dtype=np.float32)
    return np.clip(np.round(img * 255), 0, 255).astype(np.uint8)
