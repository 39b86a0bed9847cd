"""The renderer of §2–3: table with its front edge, floor, optional wall, the object, one
directional light with ambient term and cast shadows, faint texture, noise and blur.

The compiled caster (``raycast``) finds what each pixel's ray meets, its cosine to the light and
its shadow; the albedos and the texture are laid on here in numpy, and the compiled sensor
(``sensor``) blurs, adds the noise and quantises. ``render_views(scene)`` is a pure function of
the scene: the same scene gives the same bytes.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property, lru_cache

import numpy as np

from . import raycast
from .camera import Camera, pixel_grid, ring
from .geometry import Primitive, faceted, yaw_matrix
from .raycast import PackedObject
from .scene import Appearance, Scene
from .sensor import expose
from .shapes import build_object

# The albedo of each surface the caster reports (its faces, then the object).
OBJECT, TABLE, WALL, FLOOR = 0, 1, 2, 3
FACE_ROLE = np.array([TABLE, TABLE, FLOOR, WALL, WALL, WALL, OBJECT], dtype=np.intp)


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

    @cached_property
    def packed(self) -> PackedObject:
        """The object as the compiled caster takes it."""
        return raycast.pack(self.object_prims, self.bound.center, self.bound.radius)

    @cached_property
    def env(self) -> np.ndarray:
        """(y_edge, table thickness, y_wall or nan) for the compiled caster."""
        return np.array([self.y_edge, self.thickness,
                         np.nan if self.y_wall is None else self.y_wall])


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


def env_hit(origin: np.ndarray, dirs: np.ndarray, lay: Layout, want_floor: bool = True
            ) -> tuple[np.ndarray, np.ndarray]:
    """Nearest environment face along rays from ``origin`` (3,) with directions ``dirs``
    (N, 3): distance (N,) and face (N,) int8, ``inf`` and -1 for none."""
    dirs = np.array(dirs, dtype=np.float64, order="C")  # a writable copy, as the caster takes
    t, face = np.empty(len(dirs)), np.empty(len(dirs), dtype=np.int8)
    raycast.nearest_env(np.array(origin, dtype=np.float64), dirs, lay.env, want_floor, t, face)
    return t, face


def object_hit(o: np.ndarray, d: np.ndarray, prims: list[Primitive]
               ) -> tuple[np.ndarray, np.ndarray]:
    """Nearest object hit of rays: distance (N,) (``inf``: none) and unit normal (N, 3). ``o``
    and ``d`` are (N, 3) arrays, or one of them a (3,) vector shared by all rays."""
    o, d = (np.asarray(x, dtype=np.float64) for x in (o, d))
    n = max(len(x) if x.ndim == 2 else 1 for x in (o, d))
    o, d = (np.broadcast_to(x, (n, 3)).copy() for x in (o, d))
    bound = lay_bound(prims)
    packed = raycast.pack(prims, bound.center, bound.radius)
    t, normal = np.empty(n), np.empty((n, 3))
    raycast.nearest_object(o, d, packed.kinds, packed.spheres, packed.params, packed.faces,
                           packed.spans, packed.bound, t, normal)
    return t, normal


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


def cast_view(cam: Camera, lay: Layout, light: np.ndarray, shadows: bool
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One camera's rays through the compiled caster: per pixel (row-major) the surface met
    (int8, ``raycast``'s faces, -1 for none), max(0, n . light) with 0 in shadow (float32), and
    the point met (3, S*S) float32 (the camera's centre for none)."""
    n, obj = cam.size * cam.size, lay.packed
    face, ndotl = np.empty(n, dtype=np.int8), np.empty(n, dtype=np.float32)
    point = np.empty((3, n), dtype=np.float32)
    raycast.cast(np.asarray(cam.centre, dtype=np.float64), cam.basis,
                 pixel_grid(cam.size, cam.vfov_deg), lay.env, light, shadows, obj.kinds,
                 obj.spheres, obj.params, obj.faces, obj.spans, obj.bound, face, ndotl, point)
    return face, ndotl, point


def shade_views(cams: list[Camera], lay: Layout, app: Appearance,
                object_texture: bool = False) -> np.ndarray:
    """Brightness in [0, 1] of every pixel of each view of one scene, (V, S, S) float32 (§3
    Lambertian model, shadows).

    The faint texture lies on the table, the wall and the floor; ``object_texture`` lays it on
    the object too (a renderer variant: §3 does not say which surfaces may be textured)."""
    light = light_direction(app)
    size = cams[0].size
    if any(cam.size != size for cam in cams):
        raise ValueError(f"the views of one scene share a size, got {[c.size for c in cams]}")
    roles = np.array([app.albedo_object, app.albedo_table, app.albedo_wall, app.albedo_floor],
                     dtype=np.float32)[FACE_ROLE]
    out = np.empty((len(cams), size, size), dtype=np.float32)
    for k, cam in enumerate(cams):
        face, ndotl, point = cast_view(cam, lay, light, bool(app.shadows))
        texture = (_texture(point[0], point[1] + point[2], app) if app.texture > 0
                   else np.empty(0, dtype=np.float32))
        raycast.shade(face, ndotl, texture, object_texture, roles, np.float32(1 - app.ambient),
                      np.float32(app.ambient), np.float32(app.albedo_background),
                      out[k].reshape(-1))
    return out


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
    img = shade_views(cameras, lay, app, object_texture)
    if supersample > 1:
        V, k = img.shape[0], supersample
        img = img.reshape(V, size, k, size, k).mean(axis=(2, 4))
    noise = None
    if app.noise_sigma > 0:
        noise = rng.standard_normal(size=img.shape, dtype=np.float32)
    return expose(img, app.blur_sigma, noise, app.noise_sigma)
