"""A labelled scene set held in memory as uint8, and the batches the model trains on."""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from .geometry import N_TARGETS, encode_scene
from .vocab import DEFAULT_VOCAB, pack_targets, scene_targets


@dataclass
class Targets:
    """What a batch is trained towards: target rows (R, T) ``<bos> ... <eos> <pad>*``, the scene
    of each row (R,; default one row a scene) and its weight within its scene (R,; default 1);
    geometry targets (B, 6) and which of them are known (B, 6), when given."""

    tokens: torch.Tensor
    scene_index: torch.Tensor | None = None
    weights: torch.Tensor | None = None
    dims: torch.Tensor | None = None
    dims_known: torch.Tensor | None = None

    def to(self, device) -> "Targets":
        return Targets(*(None if t is None else t.to(device) for t in (
            self.tokens, self.scene_index, self.weights, self.dims, self.dims_known)))


@dataclass
class Batch:
    """views (B, V, 1, S, S) float in [0, 1]; mask (B, V); what they are trained towards."""

    views: torch.Tensor
    mask: torch.Tensor
    targets: Targets | None = None


def to_uint8_views(views: np.ndarray | torch.Tensor, size: int) -> torch.Tensor:
    """(V, H, W) uint8 gray -> (V, size, size) uint8, resized (antialiased bilinear) if needed."""
    x = torch.as_tensor(np.asarray(views))
    if x.ndim != 3 or x.dtype != torch.uint8:
        raise ValueError(f"views must be a (V, H, W) uint8 array, got {tuple(x.shape)} {x.dtype}")
    if x.shape[1:] == (size, size):
        return x
    y = F.interpolate(x[:, None].float(), size=(size, size), mode="bilinear",
                      antialias=True, align_corners=False)[:, 0]
    return y.round().clamp(0, 255).to(torch.uint8)


def to_input(views_u8: torch.Tensor) -> torch.Tensor:
    """(B, V, S, S) uint8 -> (B, V, 1, S, S) float in [0, 1]: what GraspNet reads."""
    return views_u8.unsqueeze(2).float().div_(255.0)


class SceneSet:
    """Scenes with their views (N, Vmax, S, S) uint8 and a (N, Vmax) mask of real views.

    ``labels`` are the drawn labels (None when unlabelled), ``valids`` the valid distributions
    (None when unknown); ``targets`` what each scene is trained on (see ``scene_targets``);
    ``dims`` (N, 6) and ``dims_known`` (N, 6) the geometry targets where the scene is known.
    """

    def __init__(self, views: torch.Tensor, mask: torch.Tensor,
                 labels: Sequence[list[str] | None], valids: Sequence[dict | None],
                 vocab: Sequence[str] = DEFAULT_VOCAB, dims: torch.Tensor | None = None,
                 dims_known: torch.Tensor | None = None) -> None:
        self.views, self.mask = views, mask
        self.labels, self.valids, self.vocab = list(labels), list(valids), tuple(vocab)
        N = views.shape[0]
        self.dims = dims if dims is not None else torch.zeros(N, N_TARGETS)
        self.dims_known = (dims_known if dims_known is not None
                           else torch.zeros(N, N_TARGETS, dtype=torch.bool))

    @classmethod
    def from_items(cls, items: Iterable[tuple], size: int, max_views: int = 12,
                   vocab: Sequence[str] = DEFAULT_VOCAB) -> "SceneSet":
        """From (views (V, H, W) uint8, label, valid[, scene dict]) tuples; views resized to size.

        The optional manifest ``scene`` object supplies the geometry targets (w, l, h, e, g).
        """
        views, labels, valids, dims, known = [], [], [], [], []
        for item in items:
            v, label, valid = item[:3]
            d, k = encode_scene(item[3] if len(item) > 3 else None)
            dims.append(d)
            known.append(k)
            v = to_uint8_views(v, size)
            if not 1 <= v.shape[0] <= max_views:
                raise ValueError(f"a scene has {v.shape[0]} views; 1..{max_views} are accepted")
            views.append(v)
            labels.append(list(label) if label else None)
            valids.append(dict(valid) if valid else None)
        if not views:
            raise ValueError("no scenes")
        V = max(v.shape[0] for v in views)
        out = torch.zeros(len(views), V, size, size, dtype=torch.uint8)
        mask = torch.zeros(len(views), V, dtype=torch.bool)
        for i, v in enumerate(views):
            out[i, :v.shape[0]] = v
            mask[i, :v.shape[0]] = True
        return cls(out, mask, labels, valids, vocab, torch.tensor(dims, dtype=torch.float32),
                   torch.tensor(known, dtype=torch.bool))

    def __len__(self) -> int:
        return self.views.shape[0]

    @property
    def labelled(self) -> bool:
        return all(lab is not None or val is not None for lab, val in zip(self.labels, self.valids))

    def subset(self, index: Sequence[int]) -> "SceneSet":
        ix = torch.as_tensor(list(index), dtype=torch.long)
        return SceneSet(self.views[ix], self.mask[ix], [self.labels[i] for i in ix.tolist()],
                        [self.valids[i] for i in ix.tolist()], self.vocab, self.dims[ix],
                        self.dims_known[ix])

    def first_views(self, k: int) -> "SceneSet":
        """The same scenes with only their first k views."""
        return SceneSet(self.views[:, :k], self.mask[:, :k], self.labels, self.valids, self.vocab,
                        self.dims, self.dims_known)

    def batch(self, index: torch.Tensor, targets: bool = True) -> Batch:
        """A batch of the scenes at ``index`` (B,)."""
        ix = index.tolist()
        views = to_input(self.views[index])  # (B, V, 1, S, S)
        mask = self.mask[index]  # (B, V)
        if not targets:
            return Batch(views, mask)
        tokens, scene_index, weights = pack_targets(
            [scene_targets(self.labels[i], self.valids[i]) for i in ix], self.vocab)
        return Batch(views, mask, Targets(tokens, scene_index, weights, self.dims[index],
                                          self.dims_known[index]))

    def label_batch(self, index: torch.Tensor) -> Batch:
        """Like ``batch`` but with each scene's drawn label only (for the §5 NLL)."""
        ix = index.tolist()
        tokens, scene_index, weights = pack_targets(
            [scene_targets(self.labels[i], None) for i in ix], self.vocab)
        return Batch(to_input(self.views[index]), self.mask[index],
                     Targets(tokens, scene_index, weights))

    def all_targets(self) -> list[list[tuple[tuple[str, ...], float]]]:
        return [scene_targets(lab, val) for lab, val in zip(self.labels, self.valids)]
