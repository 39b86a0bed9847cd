"""Auxiliary targets: the scene quantities the labels depend on (w, l, h, e, g of §4).

The label is a function of these five numbers, so regressing them from the pooled feature gives
the backbone a dense signal from the first step, where the label alone carries a few bits a scene.
Values are log-scaled and standardised over the spec's ranges; g also has a presence bit (wall).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from ..spec import RANGES

KEYS = ("w", "l", "h", "e", "g")
N_TARGETS = 6  # log w, log l, log h, log e, wall present, log g


def _norm(key: str, value: float) -> float:
    lo, hi = (math.log(v) for v in RANGES[key])
    return (math.log(max(value, 1e-6)) - (lo + hi) / 2) / ((hi - lo) / 2)


def _denorm(key: str, z: torch.Tensor) -> torch.Tensor:
    lo, hi = (math.log(v) for v in RANGES[key])
    return torch.exp(z * (hi - lo) / 2 + (lo + hi) / 2)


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
    return (l1 * m).sum() / m.sum().clamp(min=1) + (bce * wall_known).sum() / wall_known.sum().clamp(
        min=1)


def decode_geometry(pred: torch.Tensor) -> list[dict]:
    """(B, 6) head output -> [{"w", "l", "h", "e", "g" (None without a wall), "p_wall"}] metres."""
    out = []
    for row in pred:
        d = {k: float(_denorm(k, row[i])) for i, k in enumerate(KEYS[:4])}
        p_wall = float(torch.sigmoid(row[4]))
        d.update(g=float(_denorm("g", row[5])) if p_wall >= 0.5 else None, p_wall=p_wall)
        out.append(d)
    return out
