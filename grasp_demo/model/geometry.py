"""Auxiliary targets: the scene quantities the labels depend on (w, l, h, e, g of §4).

The label is a function of these five numbers, so regressing them from the pooled feature gives
the backbone a dense signal from the first step, where the label alone carries a few bits a scene.
Values are log-scaled and standardised over the spec's ranges; g also has a presence bit (wall).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from ..spec import RANGES, K

KEYS = ("w", "l", "h", "e", "g")
N_TARGETS = 6  # log w, log l, log h, log e, wall present, log g
_COLUMN = {"w": 0, "l": 1, "h": 2, "e": 3, "g": 5}  # where each quantity sits in the targets

# The comparisons that §4's rules make, as (quantity, threshold): each is learned as a soft
# binary target sigmoid(log(x / threshold) / PREDICATE_TAU), on every scene whose quantity is
# known, whether or not that comparison decides the scene's label. "h/w" is h against RATIO * w;
# "g" is "no wall within D" (1 where the scene has no wall).
PREDICATES: tuple[tuple[str, float], ...] = (
    ("h", K.H), ("w", K.A), ("h", K.LOW), ("e", K.D), ("g", K.D), ("l", K.SMALL),
    ("h", K.SMALL), ("h", K.TALL), ("h/w", K.RATIO), ("h", 2 * K.A), ("l", K.FLIP_L))
N_PREDICATES = len(PREDICATES)
PREDICATE_TAU = 0.03  # a quantity 10 % (the spec's margin) past its threshold has target 0.96


def _norm(key: str, value: float) -> float:
    lo, hi = (math.log(v) for v in RANGES[key])
    return (math.log(max(value, 1e-6)) - (lo + hi) / 2) / ((hi - lo) / 2)


def _log_value(key: str, z: torch.Tensor) -> torch.Tensor:
    """The inverse of ``_norm`` up to the log: standardised z -> log of the value in metres."""
    lo, hi = (math.log(v) for v in RANGES[key])
    return z * (hi - lo) / 2 + (lo + hi) / 2


def _denorm(key: str, z: torch.Tensor) -> torch.Tensor:
    return torch.exp(_log_value(key, z))


def encode_scene(scene: dict | None) -> tuple[list[float], list[bool]]:
    """A manifest ``scene`` object -> (6 targets, 6 known flags); unknown when keys are missing."""
    if not scene or any(not isinstance(scene.get(k), (int, float)) for k in KEYS[:4]):
        return [0.0] * N_TARGETS, [False] * N_TARGETS
    g = scene.get("g")
    wall = isinstance(g, (int, float))
    vals = [_norm(k, float(scene[k])) for k in KEYS[:4]]
    return vals + [float(wall), _norm("g", float(g)) if wall else 0.0], [True] * 5 + [wall]


def geometry_loss(pred: torch.Tensor, target: torch.Tensor, known: torch.Tensor) -> torch.Tensor:
    """pred, target (B, 6), known (B, 6) bool -> scalar: smooth L1 on the logs, BCE on the wall."""
    reg = [0, 1, 2, 3, 5]
    m = known[:, reg].float()
    l1 = F.smooth_l1_loss(pred[:, reg], target[:, reg], reduction="none", beta=0.1)
    bce = F.binary_cross_entropy_with_logits(pred[:, 4], target[:, 4], reduction="none")
    wall_known = known[:, 4].float()
    size = (l1 * m).sum() / m.sum().clamp(min=1)
    return size + (bce * wall_known).sum() / wall_known.sum().clamp(min=1)


def predicate_targets(target: torch.Tensor, known: torch.Tensor
                      ) -> tuple[torch.Tensor, torch.Tensor]:
    """Geometry targets (B, 6), known (B, 6) -> soft predicate targets (B, P) and known (B, P)."""
    logs = {k: _log_value(k, target[:, c]) for k, c in _COLUMN.items()}
    logs["h/w"] = logs["h"] - logs["w"]
    ok = {k: known[:, c] for k, c in _COLUMN.items()}
    ok["h/w"] = ok["h"] & ok["w"]
    ok["g"] = known[:, 4]  # whether the scene says if it has a wall
    soft = torch.sigmoid(torch.stack([(logs[k] - math.log(t)) / PREDICATE_TAU
                                      for k, t in PREDICATES], dim=1))
    wall = target[:, 4]
    g = PREDICATES.index(("g", K.D))
    soft[:, g] = 1 - wall * (1 - soft[:, g])
    return soft, torch.stack([ok[k] for k, _ in PREDICATES], dim=1)


def predicate_loss(logits: torch.Tensor, target: torch.Tensor, known: torch.Tensor
                   ) -> torch.Tensor:
    """logits (B, P) of the §4 comparisons -> scalar: mean BCE against their soft targets."""
    soft, ok = predicate_targets(target, known)
    bce = F.binary_cross_entropy_with_logits(logits, soft, reduction="none")
    m = ok.float()
    return (bce * m).sum() / m.sum().clamp(min=1)


def decode_geometry(pred: torch.Tensor) -> list[dict]:
    """(B, 6) head output -> [{"w", "l", "h", "e", "g" (None without a wall), "p_wall"}] metres."""
    out = []
    for row in pred:
        d = {k: float(_denorm(k, row[i])) for i, k in enumerate(KEYS[:4])}
        p_wall = float(torch.sigmoid(row[4]))
        d.update(g=float(_denorm("g", row[5])) if p_wall >= 0.5 else None, p_wall=p_wall)
        out.append(d)
    return out
