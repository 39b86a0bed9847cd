"""Scene sampler: shape, dimensions, gaps and appearance within the spec's ranges.

Every scene is a pure function of (seed, index, options), so a dataset can be regenerated, cut
into parts or made by several workers and come out byte-identical.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from ..spec import RANGES, STRATEGY_ORDER, K
from .labeler import Dims, canonical, in_margin, near_boundary, strategy_probs
from .scene import Appearance, Scene
from .shapes import FAMILIES, OPT_IN, build_object, family_of

MAX_TRIES = 400


@dataclass(frozen=True)
class SamplerOptions:
    """balanced: cycle the canonical strategy through the seven (each 1/7 of a set);
    margins: leave out scenes in the §4 margins; families: allowed shape families (None: the
    default ones, ``shapes.FAMILIES``; the opt-in ones only when named); jitter: jitter the
    cameras when rendering (§3); near: the share of scenes drawn again until they lie within
    ``near_band`` (relative) of a threshold that decides their label (``labeler.near_boundary``;
    a training-set option: 0 leaves the sampler as it always was);
    near_strategies: the canonical strategies the near redraw applies to (None: all; a scene of
    another strategy is accepted as drawn); supersample, object_texture, facets: renderer variants
    (``render.render_views``) that leave the scenes as they are and change only their views;
    hard_appearance: every scene's appearance moved to the hardest corner of §3's bounds
    (``hardest_appearance``), its geometry and every random draw left as they were;
    hard_share: the share of scenes whose noise, blur, ambient light and object contrast are
    drawn again from the hard ends of their ranges (``hard_end_appearance``; a training-set
    option: 0 leaves the sampler as it always was, and any share leaves the geometry as drawn)."""

    balanced: bool = False
    margins: bool = False
    families: tuple[str, ...] | None = None
    jitter: bool = False
    near: float = 0.0
    near_band: float = 0.3
    near_strategies: tuple[str, ...] | None = None
    supersample: int = 1
    object_texture: bool = False
    facets: int = 0
    hard_appearance: bool = False
    hard_share: float = 0.0

    def check(self) -> None:
        """Raise ValueError, with a message a user can act on, for a near-threshold share, band
        or strategy list, or a hard-appearance share, out of bounds (the one place both
        ``generate`` and ``train`` check them)."""
        if not 0.0 <= self.near <= 1.0:
            raise ValueError(f"the near-threshold share must be from 0 to 1, got {self.near}")
        if not 0.0 < self.near_band < 1.0:
            raise ValueError(f"the near-threshold band must be above 0 and below 1, got "
                             f"{self.near_band}")
        if not 0.0 <= self.hard_share <= 1.0:
            raise ValueError(f"the hard-appearance share must be from 0 to 1, got "
                             f"{self.hard_share}")
        if self.near_strategies is not None:
            unknown = [s for s in self.near_strategies if s not in STRATEGY_ORDER]
            if unknown or not self.near_strategies:
                raise ValueError(f"unknown near-threshold strateg"
                                 f"{'y' if len(unknown) == 1 else 'ies'} "
                                 f"{', '.join(unknown) or '(none given)'}; choose from: "
                                 f"{', '.join(STRATEGY_ORDER)}")

    def near_applies(self, strategy: str) -> bool:
        """Whether the near redraw applies to a scene of canonical ``strategy``."""
        return self.near_strategies is None or strategy in self.near_strategies

    def family_list(self) -> tuple[str, ...]:
        if self.families is None:
            return tuple(FAMILIES)  # the default draw: the opt-in families only when named
        known = family_names()
        unknown = [f for f in self.families if f not in known]
        if unknown or not self.families:
            raise ValueError(f"unknown shape families {unknown or '(none given)'}; "
                             f"choose from: {', '.join(known)}")
        return tuple(self.families)


def parse_strategies(text: str | None) -> tuple[str, ...] | None:
    """``"top,PINCH"`` -> ("TOP", "PINCH") (upper-cased, order kept, repeats dropped); None (all)
    stays None. ``SamplerOptions.check`` checks the names."""
    if text is None:
        return None
    return tuple(dict.fromkeys(s.strip().upper() for s in text.split(",") if s.strip()))


def family_names() -> list[str]:
    """Every family a set may name: the default ones, then the opt-in ones."""
    return [*FAMILIES, *OPT_IN]


def _logu(rng: np.random.Generator, lo: float, hi: float) -> float:
    return float(np.exp(rng.uniform(np.log(lo), np.log(hi))))


def _gaps(rng, e=(0.02, 0.30), g=(0.02, 0.30), wall_p=0.5):
    gap = rng.uniform(*g) if rng.random() < wall_p else None
    return float(rng.uniform(*e)), None if gap is None else float(gap)


def _target_dims(rng: np.random.Generator, target: str | None):
    """Proposed (w, l, h, e, g) for a target canonical strategy (None: the natural mix)."""
    flat = (0.003, K.H)
    wide = (K.A, 0.35)
    far = (K.D, 0.30)
    near = (0.02, K.D)
    if target is None:
        w, l = sorted((_logu(rng, 0.01, 0.35), _logu(rng, 0.025, 0.35)))
        return (w, l, _logu(rng, 0.003, 0.35), *_gaps(rng))
    if target == "TOP":
        w = _logu(rng, 0.02, K.A)
        return (w, _logu(rng, max(w, 0.025), 0.35), _logu(rng, K.H, 0.35), *_gaps(rng))
    if target == "PINCH":
        l = rng.uniform(0.025, K.SMALL)
        return (rng.uniform(0.01, l), l, rng.uniform(K.H, K.SMALL), *_gaps(rng))
    if target == "SIDE":
        w = _logu(rng, 0.01, K.A)
        h = _logu(rng, max(K.TALL, K.RATIO * w), 0.35)
        return (w, _logu(rng, max(w, 0.025), 0.35), h, *_gaps(rng))
    if target == "EDGE":
        e = rng.uniform(*near)
        if rng.random() < 0.5:  # wide and low
            w = rng.uniform(*wide)
            return (w, rng.uniform(w, 0.35), rng.uniform(K.H, K.LOW), e, _gaps(rng)[1])
        w, l = sorted((_logu(rng, 0.01, 0.35), _logu(rng, 0.025, 0.35)))
        g = rng.uniform(e, 0.30) if rng.random() < 0.5 else None
        return (w, l, _logu(rng, *flat), e, g)
    w, l = sorted((_logu(rng, 0.01, 0.35), _logu(rng, 0.025, 0.35)))
    if target == "WALL":
        g = rng.uniform(*near)
        return (w, l, _logu(rng, *flat), rng.uniform(g, 0.30), g)
    if target == "FLIP":
        l = rng.uniform(K.FLIP_L, 0.35)
        return (min(w, l), l, _logu(rng, *flat), rng.uniform(*far),
                rng.uniform(*far) if rng.random() < 0.5 else None)
    if target == "FAIL":
        kind = rng.integers(3)
        g = rng.uniform(*far) if rng.random() < 0.5 else None
        if kind == 0:
            w = rng.uniform(*wide)
            return (w, rng.uniform(w, 0.35), _logu(rng, K.LOW, 0.35), *_gaps(rng))
        if kind == 1:
            w = rng.uniform(*wide)
            return (w, rng.uniform(w, 0.35), rng.uniform(K.H, K.LOW), rng.uniform(*far), g)
        l = rng.uniform(0.025, K.FLIP_L)
        return (rng.uniform(0.01, l), l, _logu(rng, *flat), rng.uniform(*far), g)
    raise ValueError(f"unknown strategy {target!r}; choose from {', '.join(STRATEGY_ORDER)}")


# §3's ranges of the four factors that make a view hard to read (the most of each is hardest;
# for the object's albedo, the least gap from the table's)
NOISE_SIGMA = (0.0, 0.03)
BLUR_SIGMA = (0.0, 1.0)
AMBIENT = (0.2, 0.5)
ALBEDO_OBJECT = (0.15, 0.95)
MIN_ALBEDO_GAP = 0.15
HARD_ALBEDO_GAP = (MIN_ALBEDO_GAP, 0.25)  # the object's least-contrast draws of hard_share


def sample_appearance(rng: np.random.Generator) -> Appearance:
    """Appearance drawn across the whole of the spec's bounds (§3)."""
    table = rng.uniform(0.35, 0.65)
    while True:
        obj = rng.uniform(*ALBEDO_OBJECT)
        if abs(obj - table) >= MIN_ALBEDO_GAP:
            break
    return Appearance(
        light_elevation_deg=float(rng.uniform(30, 80)),
        light_azimuth_deg=float(rng.uniform(0, 360)),
        ambient=float(rng.uniform(*AMBIENT)), albedo_table=float(table),
        albedo_wall=float(rng.uniform(0.5, 0.9)), albedo_floor=float(rng.uniform(0.05, 0.25)),
        albedo_object=float(obj), albedo_background=float(rng.uniform(0.0, 0.3)),
        shadows=bool(rng.random() < 0.85),
        texture=float(0.0 if rng.random() < 0.4 else rng.uniform(0.0, 0.08)),
        texture_seed=int(rng.integers(2**31)), noise_sigma=float(rng.uniform(*NOISE_SIGMA)),
        blur_sigma=float(rng.uniform(*BLUR_SIGMA)), table_thickness=float(rng.uniform(0.04, 0.06)))


def hardest_appearance(app: Appearance) -> Appearance:
    """``app`` at the hardest corner of §3's appearance bounds: the most noise (sigma 0.03) and
    blur (1 px), the most ambient light (0.5, the flattest shading) and the object's albedo the
    least that §3 allows from the table's (0.15), on the side it was drawn; the light, shadows,
    texture and the other albedos stay as drawn."""
    return _with_hard(app, NOISE_SIGMA[1], BLUR_SIGMA[1], AMBIENT[1], MIN_ALBEDO_GAP)


def hard_end_appearance(app: Appearance, rng: np.random.Generator) -> Appearance:
    """``app`` with the four factors ``hardest_appearance`` sets drawn again from the hard
    quarter of their ranges instead: noise sigma U(0.0225, 0.03), blur U(0.75, 1) px, ambient
    U(0.425, 0.5), and the object's albedo U(0.15, 0.25) from the table's."""
    return _with_hard(app, *(float(rng.uniform(*_hard_quarter(r)))
                             for r in (NOISE_SIGMA, BLUR_SIGMA, AMBIENT)),
                      float(rng.uniform(*HARD_ALBEDO_GAP)))


def _hard_quarter(bounds: tuple[float, float]) -> tuple[float, float]:
    lo, hi = bounds
    return hi - 0.25 * (hi - lo), hi


def _with_hard(app: Appearance, noise: float, blur: float, ambient: float, gap: float
               ) -> Appearance:
    """``app`` with these noise, blur and ambient light, and the object's albedo ``gap`` from the
    table's, on the side it was drawn where that stays within §3's range (else on the other)."""
    side = 1.0 if app.albedo_object >= app.albedo_table else -1.0
    obj = app.albedo_table + side * gap
    if not ALBEDO_OBJECT[0] <= obj <= ALBEDO_OBJECT[1]:
        obj = app.albedo_table - side * gap
    return replace(app, noise_sigma=noise, blur_sigma=blur, ambient=ambient,
                   albedo_object=round(obj, 6))


def _within_ranges(d: Dims) -> bool:
    vals = {"w": d.w, "l": d.l, "h": d.h, "e": d.e, "g": d.g}
    return all(v is None or lo <= v <= hi for k, (lo, hi) in RANGES.items()
               for v in [vals[k]])


def sample_scene(seed: int, index: int, options: SamplerOptions = SamplerOptions()) -> Scene:
    """Scene number ``index`` of the set with ``seed``; deterministic in (seed, index, options)."""
    families = options.family_list()
    target = STRATEGY_ORDER[index % len(STRATEGY_ORDER)] if options.balanced else None
    rng = np.random.default_rng([seed, index])
    # drawn only when asked for, so sets made without ``near`` keep their scenes
    near = options.near > 0 and rng.random() < options.near
    for _ in range(MAX_TRIES):
        w, l, h, e, g = _target_dims(rng, target)
        name = families[int(rng.integers(len(families)))]
        params = family_of(name).params(float(w), float(l), float(h), rng)
        if params is None:
            continue
        obj = build_object(name, params)
        dims = Dims(w=round(obj.w, 6), l=round(obj.l, 6), h=round(obj.h, 6),
                    e=round(float(e), 6), g=None if g is None else round(float(g), 6))
        if not _within_ranges(dims) or not strategy_probs(dims):
            continue
        if target is not None and canonical(dims) != target:
            continue
        if options.margins and in_margin(dims):
            continue
        if (near and options.near_applies(canonical(dims))
                and not near_boundary(dims, options.near_band)):
            continue
        yaw = round(float(rng.uniform(0, 360)), 4)
        app = sample_appearance(rng)
        # drawn last and only when asked for, so the geometry never depends on it
        if options.hard_share > 0 and rng.random() < options.hard_share:
            app = hard_end_appearance(app, rng)
        return Scene(shape=name, params=params, w=dims.w, l=dims.l, h=dims.h, yaw_deg=yaw,
                     e=dims.e, g=dims.g,
                     seed=int(np.random.SeedSequence([seed, index]).generate_state(1)[0]),
                     appearance=hardest_appearance(app) if options.hard_appearance else app)
    what = f"strategy {target}" if target else "a scene"
    what += f" within {options.near_band:g} of a threshold" if near else ""
    raise ValueError(f"could not sample {what} within the spec's ranges from families "
                     f"{', '.join(families)} in {MAX_TRIES} tries; add families or drop --balanced")
