"""Ray-casting primitives (convex polytopes, ellipsoids, frusta) and footprint geometry.

All primitives work in the world frame on batches of rays: ``hit(o, d)`` takes origins and unit
directions of shape (N, 3) (or one of them (3,), shared) and returns the nearest positive
distance ``t`` (N,) (``inf`` where the ray misses) and the unit outward normal (N, 3) there. The
renderer casts its rays with the compiled caster (``raycast``); these numpy versions are the
reference it is tested against.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np

EPS = 1e-7


def yaw_matrix(deg: float) -> np.ndarray:
    """Rotation about world z, counter-clockwise seen from above."""
    a = np.deg2rad(deg)
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def lying_matrix() -> np.ndarray:
    """Turns a local z axis onto world +y (a cylinder or prism lying along y)."""
    return np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])


class Primitive(ABC):
    """Base: a bounding sphere for culling, a rigid transform, extremal points for extents."""

    center: np.ndarray
    radius: float

    @abstractmethod
    def hit(self, o: np.ndarray, d: np.ndarray, normals: bool = True
            ) -> tuple[np.ndarray, np.ndarray | None]:
        """Nearest positive distance (N,) (inf for a miss) and unit normal (N, 3) of rays;
        ``normals`` False skips the normals (None), for shadow rays, which need only t."""

    @abstractmethod
    def moved(self, rot: np.ndarray, shift: np.ndarray) -> "Primitive":
        """The primitive turned by ``rot`` (3, 3) and then shifted by ``shift`` (3,)."""

    @abstractmethod
    def points(self) -> np.ndarray:
        """(M, 3) points of the surface that include its extremes in x, y, z and its outline."""


@dataclass
class Polytope(Primitive):
    """Convex polytope: the intersection of half-spaces n_k·x <= off_k, with corners ``verts``."""

    normals: np.ndarray  # (K, 3) unit outward normals
    offsets: np.ndarray  # (K,)
    verts: np.ndarray    # (M, 3)

    def __post_init__(self) -> None:
        self.center = self.verts.mean(axis=0)
        self.radius = float(np.linalg.norm(self.verts - self.center, axis=1).max())

    @classmethod
    def box(cls, lo, hi) -> "Polytope":
        lo, hi = np.asarray(lo, float), np.asarray(hi, float)
        eye = np.eye(3)
        normals = np.concatenate([eye, -eye])
        offsets = np.concatenate([hi, -lo])
        corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1])
                            for z in (lo[2], hi[2])])
        return cls(normals, offsets, corners)

    @classmethod
    def prism(cls, polygon: np.ndarray, z0: float, z1: float) -> "Polytope":
        """A right prism over a convex polygon (P, 2) given counter-clockwise, from z0 to z1."""
        edges = np.roll(polygon, -1, axis=0) - polygon
        side = np.stack([edges[:, 1], -edges[:, 0], np.zeros(len(edges))], axis=1)
        side /= np.linalg.norm(side, axis=1, keepdims=True)
        offs = np.einsum("kj,kj->k", side[:, :2], polygon)
        normals = np.concatenate([side, [[0, 0, 1.0], [0, 0, -1.0]]])
        offsets = np.concatenate([offs, [z1, -z0]])
        verts = np.concatenate([np.c_[polygon, np.full(len(polygon), z0)],
                                np.c_[polygon, np.full(len(polygon), z1)]])
        return cls(normals, offsets, verts)

    def moved(self, rot: np.ndarray, shift: np.ndarray) -> "Polytope":
        n = self.normals @ rot.T
        return Polytope(n, self.offsets + n @ shift, self.verts @ rot.T + shift)

    def scaled(self, s: np.ndarray) -> "Polytope":
        """The polytope stretched by the factors ``s`` (3,) along the world axes (x' = s x): a
        normal n turns into n / s, renormalised, with its offset divided by the same length."""
        n = self.normals / s
        k = np.linalg.norm(n, axis=1)
        return Polytope(n / k[:, None], self.offsets / k, self.verts * s)

    def points(self) -> np.ndarray:
        return self.verts

    def hit(self, o, d, normals=True):
        o, d = np.broadcast_arrays(o, d)
        denom = d @ self.normals.T                         # (N, K)
        num = self.offsets[None, :] - o @ self.normals.T  # > 0: inside
        with np.errstate(divide="ignore", invalid="ignore"):
            t = num / denom
        entering = denom < 0
        t_in = np.where(entering, t, -np.inf)
        t_out = np.where(denom > 0, t, np.inf)
        # A ray parallel to a face and outside it misses.
        outside_parallel = ((denom == 0) & (num < 0)).any(axis=1)
        k_in = t_in.argmax(axis=1)
        t_enter = t_in[np.arange(len(t_in)), k_in]
        t_exit = t_out.min(axis=1)
        ok = (t_enter <= t_exit) & (t_enter > EPS) & ~outside_parallel
        return np.where(ok, t_enter, np.inf), self.normals[k_in] if normals else None


@dataclass
class Ellipsoid(Primitive):
    """Ellipsoid with semi-axes ``radii`` along the columns of ``rot``, centred at ``c``."""

    c: np.ndarray
    rot: np.ndarray
    radii: np.ndarray

    def __post_init__(self) -> None:
        self.center = np.asarray(self.c, float)
        self.radius = float(np.max(self.radii))

    def moved(self, rot, shift):
        return Ellipsoid(rot @ self.c + shift, rot @ self.rot, self.radii)

    def points(self) -> np.ndarray:
        a = np.linspace(0, 2 * np.pi, 180, endpoint=False)
        ring = np.stack([np.cos(a), np.sin(a), np.zeros_like(a)], 1)  # equator, exact outline
        poles = np.array([[0, 0, 1.0], [0, 0, -1.0]])
        local = np.concatenate([ring, poles]) * self.radii
        return local @ self.rot.T + self.c

    def hit(self, o, d, normals=True):
        o, d = np.broadcast_arrays(o, d)
        ol = ((o - self.c) @ self.rot) / self.radii
        dl = (d @ self.rot) / self.radii
        a = (dl * dl).sum(1)
        b = 2 * (ol * dl).sum(1)
        c = (ol * ol).sum(1) - 1
        disc = b * b - 4 * a * c
        sq = np.sqrt(np.maximum(disc, 0))
        t0, t1 = (-b - sq) / (2 * a), (-b + sq) / (2 * a)
        t = np.where(t0 > EPS, t0, np.where(t1 > EPS, t1, np.inf))
        t = np.where(disc >= 0, t, np.inf)
        if not normals:
            return t, None
        p = ol + np.where(np.isfinite(t), t, 0)[:, None] * dl
        n = (p / self.radii) @ self.rot.T
        n /= np.linalg.norm(n, axis=1, keepdims=True) + 1e-12
        return t, n


@dataclass
class Frustum(Primitive):
    """Closed truncated cone (a cylinder when r0 == r1) along the local z axis of ``rot``.

    Local z runs from -hz (radius r0) to +hz (radius r1); ``c`` is its centre.
    """

    c: np.ndarray
    rot: np.ndarray
    r0: float
    r1: float
    hz: float

    def __post_init__(self) -> None:
        self.center = np.asarray(self.c, float)
        self.radius = float(np.hypot(max(self.r0, self.r1), self.hz))

    def moved(self, rot, shift):
        return Frustum(rot @ self.c + shift, rot @ self.rot, self.r0, self.r1, self.hz)

    def points(self) -> np.ndarray:
        a = np.linspace(0, 2 * np.pi, 180, endpoint=False)
        rims = [np.stack([r * np.cos(a), r * np.sin(a), np.full_like(a, z)], 1)
                for r, z in ((self.r0, -self.hz), (self.r1, self.hz))]
        return np.concatenate(rims) @ self.rot.T + self.c

    def hit(self, o, d, normals=True):
        o, d = np.broadcast_arrays(o, d)
        ol, dl = (o - self.c) @ self.rot, d @ self.rot
        rm, k = (self.r0 + self.r1) / 2, (self.r1 - self.r0) / (2 * self.hz)
        q = rm + k * ol[:, 2]
        a = dl[:, 0] ** 2 + dl[:, 1] ** 2 - (k * dl[:, 2]) ** 2
        a = np.where(np.abs(a) < 1e-12, 1e-12, a)
        b = 2 * (ol[:, 0] * dl[:, 0] + ol[:, 1] * dl[:, 1] - q * k * dl[:, 2])
        cc = ol[:, 0] ** 2 + ol[:, 1] ** 2 - q * q
        disc = b * b - 4 * a * cc
        sq = np.sqrt(np.maximum(disc, 0))
        best = np.full(len(o), np.inf)
        for root in ((-b - sq) / (2 * a), (-b + sq) / (2 * a)):
            z = ol[:, 2] + root * dl[:, 2]
            ok = (disc >= 0) & (root > EPS) & (np.abs(z) <= self.hz) & (rm + k * z >= 0)
            best = np.where(ok & (root < best), root, best)
        side = np.isfinite(best)
        for zc, rc in ((-self.hz, self.r0), (self.hz, self.r1)):
            with np.errstate(divide="ignore", invalid="ignore"):  # rays parallel to a cap
                tc = (zc - ol[:, 2]) / dl[:, 2]
                px, py = ol[:, 0] + tc * dl[:, 0], ol[:, 1] + tc * dl[:, 1]
            ok = (tc > EPS) & (px * px + py * py <= rc * rc) & (tc < best)
            best = np.where(ok, tc, best)
            side &= ~ok
        if not normals:
            return best, None
        p = ol + np.where(np.isfinite(best), best, 0)[:, None] * dl
        rho = np.hypot(p[:, 0], p[:, 1]) + 1e-12
        n_side = np.stack([p[:, 0] / rho, p[:, 1] / rho, np.full(len(o), -k)], 1)
        n_cap = np.zeros_like(p)
        n_cap[:, 2] = np.sign(p[:, 2])
        n = np.where(side[:, None], n_side, n_cap) @ self.rot.T
        n /= np.linalg.norm(n, axis=1, keepdims=True) + 1e-12
        return best, n


def faceted(prim: Primitive, k: int) -> Primitive:
    """The convex polytope a mesh renderer would draw for a curved primitive: an ellipsoid as a
    latitude-longitude mesh of k segments around and k // 2 from pole to pole, a frustum as k
    segments around (its rims k-gons); boxes and prisms are returned as they are.

    The mesh's vertices lie on the exact surface (as an exporter puts them), so the polytope is
    the hull of those vertices, inside the primitive and short of it by at most 1 - cos(pi / k)
    of a radius between vertices; its faces are flat, so it is flat-shaded. The segments start
    at the surface's extreme point along the frame's x axis, so with k a multiple of 4 an
    object placed per §2 (primitives upright or lying along y, yaw 0) keeps its w, l and h.
    """
    if k < 3:
        raise ValueError(f"a mesh needs at least 3 segments around, got {k}")
    if isinstance(prim, Ellipsoid):
        u = prim.radii * prim.rot[0]  # the extreme point along x, in the unit sphere's frame
        a = np.linspace(0, 2 * np.pi, k, endpoint=False) + np.arctan2(u[1], u[0])
        circle = np.stack([np.cos(a), np.sin(a)], axis=1)  # (k, 2)
        el = np.linspace(-np.pi / 2, np.pi / 2, k // 2 + 1)[1:-1]
        rings = [np.c_[np.cos(e) * circle, np.full(k, np.sin(e))] for e in el]
        unit = np.concatenate(rings + [[[0, 0, 1.0], [0, 0, -1.0]]])
        return hull_polytope((unit * prim.radii) @ prim.rot.T + prim.c)
    if isinstance(prim, Frustum):
        x = prim.rot[0] if np.hypot(*prim.rot[0, :2]) > 1e-6 else prim.rot[2]  # x, else z
        a = np.linspace(0, 2 * np.pi, k, endpoint=False) + np.arctan2(x[1], x[0])
        circle = np.stack([np.cos(a), np.sin(a)], axis=1)
        ends = ((prim.r0, -prim.hz), (prim.r1, prim.hz))
        rims = [np.c_[r * circle, np.full(k, z)] for r, z in ends if r > 0]
        apex = [[[0, 0, z]] for r, z in ends if r <= 0]
        return hull_polytope(np.concatenate(rims + apex) @ prim.rot.T + prim.c)
    return prim


def hull_polytope(verts: np.ndarray) -> Polytope:
    """The convex hull of (M, 3) points as a Polytope (Qhull, via scipy): one half-space per
    distinct facet plane (coplanar triangles merged), the points on the hull as its corners."""
    from scipy.spatial import ConvexHull
    hull = ConvexHull(verts)
    planes = np.unique(np.round(hull.equations, 9), axis=0)  # n . x + c <= 0 inside, |n| = 1
    return Polytope(planes[:, :3], -planes[:, 3], verts[hull.vertices])


def convex_hull(pts: np.ndarray) -> np.ndarray:
    """Counter-clockwise convex hull vertices of (N, 2) points (Qhull, via scipy)."""
    from scipy.spatial import ConvexHull
    return pts[ConvexHull(pts).vertices]


def min_area_rect(pts: np.ndarray) -> tuple[float, float, float, np.ndarray]:
    """Least-area rectangle enclosing (N, 2) points: (short side, long side, angle of the short
    side's direction in radians, centre (2,)). One side of the optimum lies on a hull edge."""
    hull = convex_hull(pts)
    edges = np.roll(hull, -1, axis=0) - hull
    angles = np.arctan2(edges[:, 1], edges[:, 0])
    c, s = np.cos(angles), np.sin(angles)
    u = hull @ np.stack([c, s])          # (H, A): coordinate along each edge direction
    v = hull @ np.stack([-s, c])         # (H, A): coordinate across it
    du, dv = u.max(0) - u.min(0), v.max(0) - v.min(0)
    i = int(np.argmin(du * dv))
    uc, vc = (u[:, i].max() + u[:, i].min()) / 2, (v[:, i].max() + v[:, i].min()) / 2
    centre = uc * np.array([c[i], s[i]]) + vc * np.array([-s[i], c[i]])
    if du[i] <= dv[i]:
        return float(du[i]), float(dv[i]), float(angles[i]), centre
    return float(dv[i]), float(du[i]), float(angles[i] + np.pi / 2), centre


def union_area(polygons: list[np.ndarray], samples: int = 4096) -> float:
    """Area of the union of convex polygons, each (P, 2) counter-clockwise (``convex_hull``).

    Each polygon meets a vertical line in one interval; the union's cross-section at a line is
    the merged length of those intervals, and the area its integral over x by the midpoint rule
    on ``samples`` lines (the cross-section is piecewise linear in x: error ~1e-6 relative)."""
    x_lo = min(float(p[:, 0].min()) for p in polygons)
    x_hi = max(float(p[:, 0].max()) for p in polygons)
    dx = (x_hi - x_lo) / samples
    xs = x_lo + dx * (np.arange(samples) + 0.5)
    lo = np.full((len(polygons), samples), np.inf)
    hi = np.full((len(polygons), samples), -np.inf)
    for i, poly in enumerate(polygons):
        a, b = poly, np.roll(poly, -1, axis=0)
        x0, x1 = np.minimum(a[:, 0], b[:, 0]), np.maximum(a[:, 0], b[:, 0])
        ok = x1 - x0 > 1e-15                                   # vertical edges add nothing
        a, b, x0, x1 = a[ok], b[ok], x0[ok], x1[ok]
        u = (xs[None, :] - a[:, :1]) / (b[:, :1] - a[:, :1])   # (E, N) along each edge
        y = a[:, 1:] + u * (b[:, 1:] - a[:, 1:])
        inside = (xs[None, :] >= x0[:, None]) & (xs[None, :] <= x1[:, None])
        lo[i] = np.where(inside, y, np.inf).min(axis=0)
        hi[i] = np.where(inside, y, -np.inf).max(axis=0)
    order = np.argsort(lo, axis=0)
    lo, hi = np.take_along_axis(lo, order, 0), np.take_along_axis(hi, order, 0)
    reach = np.maximum.accumulate(hi, axis=0)                 # the union's top so far
    start = np.maximum(lo, np.vstack([np.full((1, samples), -np.inf), reach[:-1]]))
    length = np.where(np.isfinite(lo), np.maximum(hi - start, 0.0), 0.0).sum(axis=0)
    return float(length.sum() * dx)
