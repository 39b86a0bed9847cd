"""The compiled ray caster (Numba): for each pixel, the nearest surface its ray meets, the
cosine there to the light, the shadow ray towards it (``cast``), and the pixel's brightness
(``shade``). In float64: the planes in one vectorised pass over a view's rays, the object and the
shadows ray by ray.

Only IEEE arithmetic and square roots are used, compiled without fast-math (no reassociation,
no fused multiply-adds), so a ray's result does not depend on the CPU's vector width (compiled
for AVX2 or AVX-512, the same bits); the texture's sines stay in numpy (``render``).

A scene's object is packed once (``pack``) into flat arrays: per primitive its kind, bounding
sphere and parameters, and the polytopes' faces.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba as nb
import numpy as np

from .geometry import EPS, Ellipsoid, Frustum, Polytope, Primitive

FLOOR_Z = -0.75
WALL_HEIGHT, WALL_THICKNESS = 0.15, 0.02
SHADOW_BIAS = 1e-4
ENV_EPS = 1e-7      # the nearest distance a plane is met at
SPHERE_SLACK = 1.0001  # bounding spheres are widened by this factor on r^2 (rounding)

POLYTOPE, ELLIPSOID, FRUSTUM = 0, 1, 2
# Surfaces a ray can meet: the environment's faces, then the object.
TABLE_TOP, TABLE_FRONT, FLOOR, WALL_FRONT, WALL_BACK, WALL_TOP, OBJECT_FACE = range(7)
FACE_NORMALS = np.array([(0, 0, 1), (0, -1, 0), (0, 0, 1), (0, -1, 0), (0, 1, 0), (0, 0, 1),
                         (0, 0, 0)], dtype=np.float64)
JIT = dict(cache=True, nogil=True, error_model="numpy", fastmath=False)
# The entry points are compiled when this module is imported (from the cache after the first
# time), so that the generator's worker processes fork with them ready.
_V, _M = nb.float64[::1], nb.float64[:, ::1]
CAST_SIG = nb.void(_V, _M, _M, _V, _V, nb.boolean, nb.int64[::1], _M, _M, _M, nb.int64[:, ::1],
                   _V, nb.int8[::1], nb.float32[::1], nb.float32[:, ::1])
OBJECT_SIG = nb.void(_M, _M, nb.int64[::1], _M, _M, _M, nb.int64[:, ::1], _V, _V, _M)
ENV_SIG = nb.void(_V, _M, _V, nb.boolean, _V, nb.int8[::1])
SHADE_SIG = nb.void(nb.int8[::1], nb.float32[::1], nb.float32[::1], nb.boolean, nb.float32[::1],
                    nb.float32, nb.float32, nb.float32, nb.float32[::1])


@dataclass(frozen=True)
class PackedObject:
    """An object's primitives as flat arrays for the compiled caster."""

    kinds: np.ndarray    # (P,) int64: POLYTOPE, ELLIPSOID or FRUSTUM
    spheres: np.ndarray  # (P, 4): bounding sphere centre and radius
    params: np.ndarray   # (P, 15): centre, rotation (row-major), then radii or (r0, r1, hz)
    faces: np.ndarray    # (F, 4): the polytopes' outward unit normals and offsets
    spans: np.ndarray    # (P, 2) int64: each polytope's rows of ``faces``
    bound: np.ndarray    # (4,): a sphere around all primitives


def pack(prims: list[Primitive], bound_centre: np.ndarray, bound_radius: float) -> PackedObject:
    kinds, spheres, params, faces, spans = [], [], [], [], []
    for prim in prims:
        row = np.zeros(15)
        if isinstance(prim, Polytope):
            kind = POLYTOPE
            spans.append((len(faces), len(faces) + len(prim.offsets)))
            faces.extend(np.c_[prim.normals, prim.offsets])
        elif isinstance(prim, Ellipsoid):
            kind = ELLIPSOID
            row[:3], row[3:12], row[12:15] = prim.c, np.ravel(prim.rot), prim.radii
            spans.append((0, 0))
        elif isinstance(prim, Frustum):
            kind = FRUSTUM
            row[:3], row[3:12], row[12:15] = prim.c, np.ravel(prim.rot), (prim.r0, prim.r1,
                                                                          prim.hz)
            spans.append((0, 0))
        else:
            raise TypeError(f"no compiled ray test for {type(prim).__name__}")
        kinds.append(kind)
        spheres.append((*prim.center, prim.radius))
        params.append(row)
    return PackedObject(np.array(kinds, dtype=np.int64), np.array(spheres, dtype=np.float64),
                        np.array(params, dtype=np.float64).reshape(-1, 15),
                        np.array(faces, dtype=np.float64).reshape(-1, 4),
                        np.array(spans, dtype=np.int64).reshape(-1, 2),
                        np.array([*bound_centre, bound_radius], dtype=np.float64))


@nb.njit(**JIT)
def _env_hit(ox, oy, oz, dx, dy, dz, y_edge, thickness, y_wall, want_floor):
    """Nearest environment face along o + t d: (t, face), (inf, -1) for none. The table top and
    the wall are unbounded in x (the table backwards in y too); the floor lies under all.
    Written as selects, not branches, so that loops over rays vectorise."""
    t_top = -oz / dz
    top = (t_top > ENV_EPS) & (oy + t_top * dy >= y_edge)
    t_front = (y_edge - oy) / dy
    z = oz + t_front * dz
    front = (dy > 0) & (t_front > ENV_EPS) & (-thickness <= z) & (z <= 0)
    best = t_top if top else (t_front if front else np.inf)
    face = TABLE_TOP if top else (TABLE_FRONT if front else -1)
    if want_floor:
        t_floor = (FLOOR_Z - oz) / dz
        floor = (face < 0) & (t_floor > ENV_EPS)
        best = t_floor if floor else best
        face = FLOOR if floor else face
    if not np.isnan(y_wall):
        y_back = y_wall + WALL_THICKNESS
        t_side = ((y_wall if dy > 0 else y_back) - oy) / dy
        z = oz + t_side * dz
        side = (dy != 0) & (t_side > ENV_EPS) & (0 <= z) & (z <= WALL_HEIGHT) & (t_side < best)
        best = t_side if side else best
        face = (WALL_FRONT if dy > 0 else WALL_BACK) if side else face
        t_top = (WALL_HEIGHT - oz) / dz
        y = oy + t_top * dy
        on_top = (t_top > ENV_EPS) & (y_wall <= y) & (y <= y_back) & (t_top < best)
        best = t_top if on_top else best
        face = WALL_TOP if on_top else face
    return best, face


@nb.njit(**JIT)
def _near(ox, oy, oz, dx, dy, dz, sphere):
    """Whether the ray passes within the sphere (cx, cy, cz, r) and not wholly behind it."""
    rx, ry, rz, r = sphere[0] - ox, sphere[1] - oy, sphere[2] - oz, sphere[3]
    along = rx * dx + ry * dy + rz * dz
    return along > -r and rx * rx + ry * ry + rz * rz - along * along <= r * r * SPHERE_SLACK


@nb.njit(**JIT)
def _local(x, y, z, p):
    """A vector in the primitive's frame: v @ rot (``p[3:12]``, row-major)."""
    return (x * p[3] + y * p[6] + z * p[9], x * p[4] + y * p[7] + z * p[10],
            x * p[5] + y * p[8] + z * p[11])


# Rays that share an origin (a camera's) or a direction (towards the light) have the terms of
# each primitive's test that depend on that alone computed once (``_fix``), by the functions a
# lone ray uses, so every ray gets the same bits either
# way: per primitive ``fixed`` (P, 5) holds those terms, and ``fixed_faces`` (F,) each polytope
# face's.

@nb.njit(**JIT)
def _origin_terms(kind, p, ox, oy, oz):
    """An ellipsoid's or a frustum's terms of the ray's origin alone: the local origin (over the
    semi-axes for an ellipsoid), then c (ellipsoid) or q and the constant term (frustum)."""
    ax, ay, az = _local(ox - p[0], oy - p[1], oz - p[2], p)
    if kind == ELLIPSOID:
        ax, ay, az = ax / p[12], ay / p[13], az / p[14]
        return ax, ay, az, ax * ax + ay * ay + az * az - 1, 0.0
    rm, k = (p[12] + p[13]) / 2, (p[13] - p[12]) / (2 * p[14])
    q = rm + k * az
    return ax, ay, az, q, ax * ax + ay * ay - q * q


@nb.njit(**JIT)
def _direction_terms(kind, p, dx, dy, dz):
    """Its terms of the ray's direction alone: the local direction (over the semi-axes for an
    ellipsoid), then the quadratic's leading coefficient."""
    bx, by, bz = _local(dx, dy, dz, p)
    if kind == ELLIPSOID:
        bx, by, bz = bx / p[12], by / p[13], bz / p[14]
        return bx, by, bz, bx * bx + by * by + bz * bz
    k = (p[13] - p[12]) / (2 * p[14])
    a = bx * bx + by * by - (k * bz) * (k * bz)
    return bx, by, bz, 1e-12 if abs(a) < 1e-12 else a


@nb.njit(**JIT)
def _face_origin_term(face, ox, oy, oz):
    """A polytope face's offset less n . o: > 0 inside."""
    return face[3] - (ox * face[0] + oy * face[1] + oz * face[2])


@nb.njit(**JIT)
def _face_direction_term(face, dx, dy, dz):
    return dx * face[0] + dy * face[1] + dz * face[2]


@nb.njit(**JIT)
def _fix(x, y, z, is_origin, kinds, params, faces, spans, fixed, fixed_faces):
    """The terms of the shared origin (``is_origin``) or direction (x, y, z), per primitive."""
    for i in range(len(kinds)):
        if kinds[i] == POLYTOPE:
            for k in range(spans[i, 0], spans[i, 1]):
                fixed_faces[k] = (_face_origin_term(faces[k], x, y, z) if is_origin
                                  else _face_direction_term(faces[k], x, y, z))
        elif is_origin:
            fixed[i, 0], fixed[i, 1], fixed[i, 2], fixed[i, 3], fixed[i, 4] = _origin_terms(
                kinds[i], params[i], x, y, z)
        else:
            fixed[i, 0], fixed[i, 1], fixed[i, 2], fixed[i, 3] = _direction_terms(
                kinds[i], params[i], x, y, z)


@nb.njit(**JIT)
def _polytope(ox, oy, oz, dx, dy, dz, faces, lo, hi, fixed_faces, origin_fixed):
    """Slab test: (t, the entering face's row), (inf, -1) for a miss."""
    t_in, t_out, k_in = -np.inf, np.inf, -1
    for k in range(lo, hi):
        if origin_fixed:
            num, den = fixed_faces[k], _face_direction_term(faces[k], dx, dy, dz)
        else:
            num, den = _face_origin_term(faces[k], ox, oy, oz), fixed_faces[k]
        if den < 0:
            t = num / den
            if t > t_in:
                t_in, k_in = t, k
        elif den > 0:
            t = num / den
            if t < t_out:
                t_out = t
        elif num < 0:       # parallel to a face and outside it
            return np.inf, -1
        if t_in > t_out:
            return np.inf, -1
    if k_in >= 0 and t_in > EPS:
        return t_in, k_in
    return np.inf, -1


@nb.njit(**JIT)
def _to_world(nx, ny, nz, p):
    """A local normal turned into the world frame (rot @ n) and made unit."""
    wx = p[3] * nx + p[4] * ny + p[5] * nz
    wy = p[6] * nx + p[7] * ny + p[8] * nz
    wz = p[9] * nx + p[10] * ny + p[11] * nz
    norm = np.sqrt(wx * wx + wy * wy + wz * wz) + 1e-12
    return wx / norm, wy / norm, wz / norm


@nb.njit(**JIT)
def _ellipsoid(ox, oy, oz, dx, dy, dz, p, f, origin_fixed, normals):
    """The ellipsoid's semi-axes are ``p[12:15]`` along the columns of its rotation."""
    if origin_fixed:
        ax, ay, az, c = f[0], f[1], f[2], f[3]
        bx, by, bz, a = _direction_terms(ELLIPSOID, p, dx, dy, dz)
    else:
        bx, by, bz, a = f[0], f[1], f[2], f[3]
        ax, ay, az, c, _ = _origin_terms(ELLIPSOID, p, ox, oy, oz)
    b = 2 * (ax * bx + ay * by + az * bz)
    disc = b * b - 4 * a * c
    if disc < 0:
        return np.inf, 0.0, 0.0, 0.0
    sq = np.sqrt(disc)
    t = (-b - sq) / (2 * a)
    if not t > EPS:
        t = (-b + sq) / (2 * a)
        if not t > EPS:
            return np.inf, 0.0, 0.0, 0.0
    if not normals:
        return t, 0.0, 0.0, 0.0
    nx, ny, nz = _to_world((ax + t * bx) / p[12], (ay + t * by) / p[13], (az + t * bz) / p[14],
                           p)
    return t, nx, ny, nz


@nb.njit(**JIT)
def _frustum(ox, oy, oz, dx, dy, dz, p, f, origin_fixed, normals):
    """A closed truncated cone along local z, radius r0 at -hz and r1 at +hz (``p[12:15]``)."""
    r0, r1, hz = p[12], p[13], p[14]
    rm, k = (r0 + r1) / 2, (r1 - r0) / (2 * hz)
    if origin_fixed:
        ax, ay, az, q, cc = f[0], f[1], f[2], f[3], f[4]
        bx, by, bz, a = _direction_terms(FRUSTUM, p, dx, dy, dz)
    else:
        bx, by, bz, a = f[0], f[1], f[2], f[3]
        ax, ay, az, q, cc = _origin_terms(FRUSTUM, p, ox, oy, oz)
    b = 2 * (ax * bx + ay * by - q * k * bz)
    disc = b * b - 4 * a * cc
    best, side = np.inf, False
    if disc >= 0:
        sq = np.sqrt(disc)
        for root in ((-b - sq) / (2 * a), (-b + sq) / (2 * a)):
            z = az + root * bz
            if root > EPS and abs(z) <= hz and rm + k * z >= 0 and root < best:
                best, side = root, True
    for zc, rc in ((-hz, r0), (hz, r1)):
        tc = (zc - az) / bz
        px, py = ax + tc * bx, ay + tc * by
        if tc > EPS and px * px + py * py <= rc * rc and tc < best:
            best, side = tc, False
    if not normals or best == np.inf:
        return best, 0.0, 0.0, 0.0
    px, py, pz = ax + best * bx, ay + best * by, az + best * bz
    if side:
        rho = np.sqrt(px * px + py * py) + 1e-12
        nx, ny, nz = _to_world(px / rho, py / rho, -k, p)
    else:
        nx, ny, nz = _to_world(0.0, 0.0, np.sign(pz), p)
    return best, nx, ny, nz


@nb.njit(**JIT)
def _object_hit(ox, oy, oz, dx, dy, dz, kinds, spheres, params, faces, spans, fixed,
                fixed_faces, origin_fixed, any_hit):
    """Nearest hit of the object (t, normal); ``any_hit`` returns at the first hit found.
    ``fixed`` and ``fixed_faces`` are ``_fix``'s of this ray's origin (``origin_fixed``) or
    direction."""
    best, bx, by, bz = np.inf, 0.0, 0.0, 0.0
    normals = not any_hit
    for i in range(len(kinds)):
        if not _near(ox, oy, oz, dx, dy, dz, spheres[i]):
            continue
        kind = kinds[i]
        if kind == POLYTOPE:
            t, row = _polytope(ox, oy, oz, dx, dy, dz, faces, spans[i, 0], spans[i, 1],
                               fixed_faces, origin_fixed)
            if t < best:
                best, bx, by, bz = t, faces[row, 0], faces[row, 1], faces[row, 2]
        else:
            if kind == ELLIPSOID:
                t, nx, ny, nz = _ellipsoid(ox, oy, oz, dx, dy, dz, params[i], fixed[i],
                                           origin_fixed, normals)
            else:
                t, nx, ny, nz = _frustum(ox, oy, oz, dx, dy, dz, params[i], fixed[i],
                                         origin_fixed, normals)
            if t < best:
                best, bx, by, bz = t, nx, ny, nz
        if any_hit and best < np.inf:
            break
    return best, bx, by, bz


@nb.njit(CAST_SIG, **JIT)
def cast(origin, basis, grid, env, light, shadows, kinds, spheres, params, faces, spans, bound,
         face_out, ndotl_out, point_out):
    """Cast a camera's rays from ``origin`` (3,): pixel j's direction is ``grid[:, j]`` (its
    components along forward, right and down) in the camera's axes ``basis`` (3, 3), rows
    forward, right, down. Writes each ray's surface (``face_out``, -1 for none),
    max(0, n . light), 0 in shadow (``ndotl_out``), and the point met (``point_out`` (3, N);
    the origin for none). ``env`` is (y_edge, thickness, y_wall, nan for no wall)."""
    ox, oy, oz = origin[0], origin[1], origin[2]
    lx, ly, lz = light[0], light[1], light[2]
    y_edge, thickness, y_wall = env[0], env[1], env[2]
    n_prims = len(kinds)
    cam_fixed, cam_faces = np.zeros((n_prims, 5)), np.zeros(len(faces))
    sun_fixed, sun_faces = np.zeros((n_prims, 5)), np.zeros(len(faces))
    _fix(ox, oy, oz, True, kinds, params, faces, spans, cam_fixed, cam_faces)
    _fix(lx, ly, lz, False, kinds, params, faces, spans, sun_fixed, sun_faces)
    n = grid.shape[1]
    dirs, t_at = np.empty((3, n)), np.empty(n)
    for j in range(n):  # the directions and the planes, vectorised
        a, u, v = grid[0, j], grid[1, j], grid[2, j]
        dx = basis[0, 0] * a + basis[1, 0] * u + basis[2, 0] * v  # f a + r u + dn v
        dy = basis[0, 1] * a + basis[1, 1] * u + basis[2, 1] * v
        dz = basis[0, 2] * a + basis[1, 2] * u + basis[2, 2] * v
        dirs[0, j], dirs[1, j], dirs[2, j] = dx, dy, dz
        t_at[j], face_out[j] = _env_hit(ox, oy, oz, dx, dy, dz, y_edge, thickness, y_wall, True)
    for j in range(n):  # the object, shading and shadows, ray by ray
        dx, dy, dz = dirs[0, j], dirs[1, j], dirs[2, j]
        t, face = t_at[j], face_out[j]
        ndotl = 0.0
        if _near(ox, oy, oz, dx, dy, dz, bound):
            t_obj, nx, ny, nz = _object_hit(ox, oy, oz, dx, dy, dz, kinds, spheres, params,
                                            faces, spans, cam_fixed, cam_faces, True, False)
            if t_obj < t:
                t, face = t_obj, OBJECT_FACE
                face_out[j] = face
                ndotl = max(0.0, nx * lx + ny * ly + nz * lz)
        if face < 0:
            ndotl_out[j] = 0.0
            point_out[0, j], point_out[1, j], point_out[2, j] = ox, oy, oz
            continue
        if face != OBJECT_FACE:
            normal = FACE_NORMALS[face]
            ndotl = max(0.0, normal[0] * lx + normal[1] * ly + normal[2] * lz)
        px, py, pz = ox + t * dx, oy + t * dy, oz + t * dz
        if shadows and ndotl > 0:
            # step off the surface towards the light, so that it does not shadow itself
            sx, sy, sz = px + SHADOW_BIAS * lx, py + SHADOW_BIAS * ly, pz + SHADOW_BIAS * lz
            t_env, _ = _env_hit(sx, sy, sz, lx, ly, lz, y_edge, thickness, y_wall, False)
            if t_env < np.inf:
                ndotl = 0.0
            elif _near(sx, sy, sz, lx, ly, lz, bound):
                t_obj, _, _, _ = _object_hit(sx, sy, sz, lx, ly, lz, kinds, spheres, params,
                                             faces, spans, sun_fixed, sun_faces, False, True)
                if t_obj < np.inf:
                    ndotl = 0.0
        ndotl_out[j] = ndotl
        point_out[0, j], point_out[1, j], point_out[2, j] = px, py, pz


@nb.njit(OBJECT_SIG, **JIT)
def nearest_object(origins, dirs, kinds, spheres, params, faces, spans, bound, t_out,
                   normal_out):
    """The object's nearest hit of rays (origins and directions (N, 3)): t (inf: none) and the
    unit outward normal there."""
    fixed, fixed_faces = np.zeros((len(kinds), 5)), np.zeros(len(faces))
    for j in range(dirs.shape[0]):
        ox, oy, oz = origins[j, 0], origins[j, 1], origins[j, 2]
        dx, dy, dz = dirs[j, 0], dirs[j, 1], dirs[j, 2]
        t, nx, ny, nz = np.inf, 0.0, 0.0, 0.0
        if _near(ox, oy, oz, dx, dy, dz, bound):
            _fix(ox, oy, oz, True, kinds, params, faces, spans, fixed, fixed_faces)
            t, nx, ny, nz = _object_hit(ox, oy, oz, dx, dy, dz, kinds, spheres, params, faces,
                                        spans, fixed, fixed_faces, True, False)
        t_out[j] = t
        normal_out[j, 0], normal_out[j, 1], normal_out[j, 2] = nx, ny, nz


@nb.njit(ENV_SIG, **JIT)
def nearest_env(origin, dirs, env, want_floor, t_out, face_out):
    """The environment's nearest face along rays from ``origin`` (3,): t and face (-1: none)."""
    for j in range(dirs.shape[0]):
        t_out[j], face_out[j] = _env_hit(origin[0], origin[1], origin[2], dirs[j, 0],
                                         dirs[j, 1], dirs[j, 2], env[0], env[1], env[2],
                                         want_floor)


@nb.njit(SHADE_SIG, **JIT)
def shade(face, ndotl, texture, object_texture, albedo, one_minus_ambient, ambient, background,
          out):
    """§3's Lambertian brightness of each pixel, in float32 as numpy's steps computed it:
    albedo[face] (times ``texture`` where it lies: on the planes, and on the object too with
    ``object_texture``; an empty ``texture`` for none), times (ambient + (1 - ambient) ndotl);
    ``background`` where the ray met nothing. ``albedo`` has one entry a face, the object's
    last."""
    textured = len(texture) > 0
    for j in range(len(face)):
        f = face[j]
        if f < 0:
            out[j] = background
            continue
        a = albedo[f]
        if textured and (object_texture or f != OBJECT_FACE):
            a = a * texture[j]
        out[j] = (ndotl[j] * one_minus_ambient + ambient) * a
