"""§4 of the spec: p(strategy | scene), the valid set, the canonical strategy and the margins."""

from __future__ import annotations

from dataclasses import dataclass

from ..spec import STRATEGIES, STRATEGY_ORDER, K, seq_key

# h within 20% of H is always in the margins (§4).
H_BAND = (0.8 * K.H, 1.2 * K.H)


@dataclass(frozen=True)
class Dims:
    """What the label depends on.

    Footprint sides w <= l, height h, edge gap e, wall gap g (None without a wall).
    """

    w: float
    l: float
    h: float
    e: float
    g: float | None = None


def strategy_probs(d: Dims) -> dict[str, float]:
    """p(strategy | scene) as {strategy name: p}, following the rules of §4 in their order."""
    if d.h >= K.H:
        if d.w > K.A:
            return {"EDGE": 1.0} if (d.h < K.LOW and d.e <= K.D) else {"FAIL": 1.0}
        if d.l <= K.SMALL and d.h <= K.SMALL:
            return {"PINCH": 1.0}
        if d.h >= K.TALL and d.h >= K.RATIO * d.w:
            return {"SIDE": 0.8, "TOP": 0.2} if d.h <= 2 * K.A else {"SIDE": 1.0}
        return {"TOP": 1.0}
    # Flat: the fingers cannot get under it.
    weights: dict[str, float] = {}
    if d.e <= K.D:
        weights["EDGE"] = 1.0 / (d.e + 0.05)
    if d.g is not None and d.g <= K.D:
        weights["WALL"] = 1.0 / (d.g + 0.05)
    if d.l >= K.FLIP_L:
        weights["FLIP"] = 2.0
    if not weights:
        return {"FAIL": 1.0}
    total = sum(weights.values())
    return {name: wgt / total for name, wgt in weights.items()}


def valid_sequences(d: Dims) -> dict[str, float]:
    """The valid set as the manifest writes it: {"tok tok ...": p}, in §1 order."""
    p = strategy_probs(d)
    return {seq_key(STRATEGIES[n]): p[n] for n in STRATEGY_ORDER if n in p}


def canonical(d: Dims) -> str:
    """Name of the strategy with the greatest p; a tie goes to the one listed first in §1."""
    p = strategy_probs(d)
    return max((n for n in STRATEGY_ORDER if n in p),
               key=lambda n: (p[n], -STRATEGY_ORDER.index(n)))


def _perturbed(d: Dims, factors: tuple[float, ...] = (0.9, 1.1)):
    """Every scene with one of w, l, h, e, g (where not null) multiplied by one of ``factors``."""
    for name in ("w", "l", "h", "e", "g"):
        value = getattr(d, name)
        if value is None:
            continue
        for f in factors:
            fields = {"w": d.w, "l": d.l, "h": d.h, "e": d.e, "g": d.g, name: value * f}
            w, l = sorted((fields["w"], fields["l"]))  # sort again if they swap
            fields["w"], fields["l"] = w, l
            yield Dims(**fields)


def _label_changes(d: Dims, factors: tuple[float, ...]) -> bool:
    """Whether scaling one of w, l, h, e, g by one of ``factors`` changes the valid set or the
    canonical strategy."""
    base_valid, base_canon = set(strategy_probs(d)), canonical(d)
    return any(set(strategy_probs(q)) != base_valid or canonical(q) != base_canon
               for q in _perturbed(d, factors))


def in_margin(d: Dims) -> bool:
    """True when the scene lies in the margins of §4 (evaluation sets leave it out)."""
    if H_BAND[0] <= d.h <= H_BAND[1]:
        return True
    return _label_changes(d, (0.9, 1.1))


def near_boundary(d: Dims, band: float = 0.3, steps: int = 6) -> bool:
    """True when a change of one of w, l, h, e, g by at most ``band`` (relative) changes the
    label: the scene lies within ``band`` of one of §4's thresholds that decides it.

    The factors 1 +- band * k / steps (k = 1..steps) are tried, so a threshold crossed and
    crossed back within the band (two thresholds close together) is still found.
    """
    factors = tuple(1 + band * k / steps for k in range(-steps, steps + 1) if k)
    return _label_changes(d, factors)
