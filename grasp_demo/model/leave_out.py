"""Each view's effect on each token: how much log p(token) drops when that view is left out.

With max pooling this is cheap and exact: the views' feature maps are computed once, and each
leave-one-out scene is only a different mask for the pool, the head and the decoder.
"""

from __future__ import annotations

import torch

from .net import GraspNet, mirror_mean, with_mirror
from .vocab import constrain


@torch.inference_mode()
def token_logprobs(model: GraspNet, views: torch.Tensor, tokens: torch.Tensor,
                   mirror: bool = False) -> torch.Tensor:
    """log p of every output token with all views, then with each view left out.

    Args:
        views: (1, V, 1, H, W) float in [0, 1], one scene, every view real.
        tokens: (T,) ids ``<bos> t1 .. tn <eos>``.
        mirror: score ``GraspNet.encode(..., mirror=True)`` (the view left out of both copies).
    Returns:
        (V + 1, T - 1): row 0 with every view, row 1 + k without view k; column j is output
        token j (the last is ``<eos>``), under the decoding constraints every decoder uses.
        With one view only row 0 exists (a scene needs a view).
    """
    _, V = views.shape[:2]
    mask = torch.ones(1, V, dtype=torch.bool)
    keep = torch.ones(V + 1 if V > 1 else 1, V, dtype=torch.bool)  # (S, V) one row per scene
    if V > 1:
        keep[1:] = ~torch.eye(V, dtype=torch.bool)
    S = keep.shape[0]
    if mirror:
        views, mask = with_mirror(views, mask)  # (2, V, ...): the scene, then its mirror image
    maps = model.view_features(views, mask)  # (copies, V, C, h, w) each
    copies = maps[0].shape[0]
    # (copies * S, V, C, h, w): every variant of copy 0, then of copy 1 (mirror_mean's order)
    grown = tuple(m.repeat_interleave(S, dim=0) for m in maps)
    feat = model.embed_maps(grown, keep.repeat(copies, 1))  # (copies * S, E)
    feat = mirror_mean(feat) if mirror else feat  # (S, E)
    logits = model.decoder(feat, tokens[None, :-1].expand(S, -1))  # (S, T-1, Vocab)
    logp = torch.log_softmax(constrain(logits), dim=-1)
    return logp.gather(2, tokens[1:].expand(S, -1)[..., None]).squeeze(2)  # (S, T-1)


def view_effects(logp: torch.Tensor, token_index: int | None = None) -> torch.Tensor | None:
    """(V,) drop in log p when each view is left out, for one output token or (None) the whole
    sequence; positive: the view supported it. None with a single view (nothing to leave out)."""
    if logp.shape[0] < 2:
        return None
    lp = logp.sum(dim=1) if token_index is None else logp[:, token_index]  # (V + 1,)
    return lp[0] - lp[1:]
