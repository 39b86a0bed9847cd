"""A scene: one object on the table, its table edge and optional wall, and how it looks."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

from .labeler import Dims
from .shapes import OPT_IN, footprint_fill


@dataclass(frozen=True)
class Appearance:
    """The spec's *free* appearance parameters (§3), all drawn within its bounds."""

    light_elevation_deg: float = 55.0   # 30..80
    light_azimuth_deg: float = 30.0     # any
    ambient: float = 0.3                # ka, 0.2..0.5
    albedo_table: float = 0.5           # 0.35..0.65
    albedo_wall: float = 0.7            # 0.5..0.9
    albedo_floor: float = 0.15          # 0.05..0.25
    albedo_object: float = 0.85         # 0.15..0.95, at least 0.15 away from the table's
    albedo_background: float = 0.1      # where a ray meets nothing (free: the spec says nothing)
    shadows: bool = True
    texture: float = 0.0                # amplitude of a faint multiplicative texture, 0..0.08
    texture_seed: int = 0
    noise_sigma: float = 0.0            # Gaussian noise, fraction of full scale, <= 0.03
    blur_sigma: float = 0.0             # Gaussian blur in pixels, <= 1
    table_thickness: float = 0.05       # 0.04..0.06 (§2)


@dataclass(frozen=True)
class Scene:
    """Everything that makes one scene; ``render_views`` turns it into images deterministically.

    ``params`` are the shape family's own parameters (see ``shapes.py``); w, l, h are derived from
    them exactly. ``e`` and ``g`` are the edge and wall gaps of §2 (``g`` None: no wall).
    """

    shape: str
    params: dict
    w: float
    l: float
    h: float
    yaw_deg: float
    e: float
    g: float | None
    seed: int
    appearance: Appearance = field(default_factory=Appearance)

    @property
    def dims(self) -> Dims:
        return Dims(w=self.w, l=self.l, h=self.h, e=self.e, g=self.g)

    def to_manifest(self) -> dict:
        """The manifest's ``scene`` object (§6): required keys first, then the free extras. An
        opt-in family's scene also holds its footprint ``fill`` (``shapes.footprint_fill``, which
        gives it for any scene); the default families' manifests stay as they always were."""
        out = {"shape": self.shape, "w": round(self.w, 6), "l": round(self.l, 6),
               "h": round(self.h, 6), "yaw_deg": round(self.yaw_deg, 4),
               "e": round(self.e, 6), "g": None if self.g is None else round(self.g, 6),
               "seed": self.seed}
        if self.shape in OPT_IN:
            out["fill"] = round(footprint_fill(self.shape, self.params), 4)
        return {**out, "params": self.params, "appearance": asdict(self.appearance)}
