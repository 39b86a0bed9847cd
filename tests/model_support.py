"""Helpers of the model tests: a tiny config and synthetic scenes whose label shows in the image."""

from __future__ import annotations

import numpy as np
import torch

from grasp_demo.model import GraspNet, GraspNetConfig
from grasp_demo.model.batch import SceneSet
from grasp_demo.spec import STRATEGIES, seq_key

NAMES = ("TOP", "EDGE", "SIDE", "WALL")


def tiny_config(**kw) -> GraspNetConfig:
    base = dict(backbone="tiny", image_size=32, embed_dim=16, hidden_dim=32, dropout=0.0)
    return GraspNetConfig(**{**base, **kw})


def tiny_net(seed: int = 0, **kw) -> GraspNet:
    torch.manual_seed(seed)
    return GraspNet(tiny_config(**kw))


def synthetic_scenes(n: int, seed: int = 0, size: int = 32, views: int = 3) -> SceneSet:
    """Dark noisy views with a bright bar whose row encodes the strategy; EDGE scenes carry a
    two-sequence valid set (EDGE 0.75, FLIP 0.25)."""
    rng = np.random.default_rng(seed)
    items = []
    for i in range(n):
        c = i % len(NAMES)
        v = (rng.random((views, size, size)) * 50).astype(np.uint8)
        row = 2 + c * (size // len(NAMES))
        v[:, row:row + 4, size // 4: 3 * size // 4] = 230
        name = NAMES[c]
        valid = {seq_key(STRATEGIES[name]): 1.0}
        if name == "EDGE":
            valid = {seq_key(STRATEGIES["EDGE"]): 0.75, seq_key(STRATEGIES["FLIP"]): 0.25}
        items.append((v, list(STRATEGIES[name]), valid))
    return SceneSet.from_items(items, size)
