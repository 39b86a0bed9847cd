"""§3 cameras: the ring of V pinhole views around the object, and optional jitter."""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

LOOK_AT = np.array([0.0, 0.0, 0.04])
RADIUS = 0.60
ELEVATION_DEG = 45.0
VFOV_DEG = 60.0
# Jitter bounds (§3), drawn for each view on its own.
JITTER_AZ_EL_DEG = 5.0
JITTER_R = 0.05
JITTER_T = 0.02


@dataclass(frozen=True)
class Camera:
    centre: np.ndarray   # (3,)
    forward: np.ndarray  # (3,) unit, towards the look-at point
    right: np.ndarray    # (3,) unit, image +u (columns grow)
    up: np.ndarray       # (3,) unit, image -v (rows grow downwards)
    size: int
    vfov_deg: float = VFOV_DEG

    @property
    def focal_px(self) -> float:
        return (self.size / 2) / np.tan(np.deg2rad(self.vfov_deg) / 2)

    @property
    def basis(self) -> np.ndarray:
        """(3, 3): rows forward, right and down (-up), the axes of ``pixel_grid``."""
        return np.stack([self.forward, self.right, -self.up])

    def rays(self) -> np.ndarray:
        """Unit directions (S*S, 3) float64 through pixel centres, row-major from the top-left."""
        a, u, v = pixel_grid(self.size, self.vfov_deg)
        out = np.empty((len(a), 3))
        for k, (f, r, dn) in enumerate(self.basis.T):
            # f a + r u + dn v, elementwise and left to right (a BLAS product's bits vary by
            # CPU), as the compiled caster computes them
            out[:, k] = float(f) * a + float(r) * u + float(dn) * v
        return out

    def project(self, pts: np.ndarray) -> np.ndarray:
        """Pixel coordinates (N, 2) as (column, row) of world points (N, 3), continuous, with
        pixel centres at integer + 0.5."""
        rel = pts - self.centre
        z = rel @ self.forward
        u = (rel @ self.right) / z * self.focal_px + self.size / 2
        v = -(rel @ self.up) / z * self.focal_px + self.size / 2
        return np.stack([u, v], axis=1)


@lru_cache(maxsize=16)
def pixel_grid(size: int, vfov_deg: float) -> np.ndarray:
    """(3, S*S): per pixel, row-major, the unit ray's components along forward, right and
    down (-up) in camera axes. Cached: not to be modified."""
    coords = (np.arange(size) + 0.5 - size / 2) / ((size / 2) / np.tan(np.deg2rad(vfov_deg) / 2))
    u, v = np.meshgrid(coords, coords)  # u: columns, v: rows (downwards)
    inv = 1 / np.sqrt(1 + u * u + v * v)
    return np.stack([x.reshape(-1) for x in (inv, u * inv, v * inv)])


def nominal_azimuths(n_views: int) -> list[float]:
    """phi_k = 360 k / V (§3), counted from the -y axis towards +x."""
    return [360.0 * k / n_views for k in range(n_views)]


def look_at_camera(azimuth_deg: float, size: int, elevation_deg: float = ELEVATION_DEG,
                   radius: float = RADIUS, target: np.ndarray = LOOK_AT) -> Camera:
    phi, el = np.deg2rad(azimuth_deg), np.deg2rad(elevation_deg)
    offset = np.array([np.cos(el) * np.sin(phi), -np.cos(el) * np.cos(phi), np.sin(el)])
    centre = target + radius * offset
    forward = (target - centre) / np.linalg.norm(target - centre)
    right = _cross(forward, (0.0, 0.0, 1.0))
    right /= np.linalg.norm(right)
    up = _cross(right, forward)
    return Camera(centre, forward, right, up, size)


def _cross(a, b) -> np.ndarray:
    """``np.cross`` of two 3-vectors, by the same products and differences, without its
    overhead (tens of microseconds a call)."""
    a0, a1, a2 = map(float, a)
    b0, b1, b2 = map(float, b)
    return np.array([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0])


def ring(n_views: int, size: int, rng: np.random.Generator | None = None) -> list[Camera]:
    """The V cameras of §3; with ``rng``, each view jittered on its own within the spec's bounds."""
    if not 1 <= n_views <= 12:
        raise ValueError(f"views must be 1..12, got {n_views}")
    cams = []
    for az in nominal_azimuths(n_views):
        if rng is None:
            cams.append(look_at_camera(az, size))
            continue
        j = rng.uniform(-1, 1, size=6)
        cams.append(look_at_camera(az + JITTER_AZ_EL_DEG * j[0], size,
                                   ELEVATION_DEG + JITTER_AZ_EL_DEG * j[1],
                                   RADIUS + JITTER_R * j[2], LOOK_AT + JITTER_T * j[3:]))
    return cams
