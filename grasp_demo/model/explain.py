"""Why the model said what it said: Grad-CAM through the view pool, and each view's share."""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

from .net import GraspNet, mirror_mean, with_mirror


@dataclass
class Explanation:
    """heat (V, H, W) in [0, 1], one map per view at the input size; share (V,) sums to 1."""

    heat: torch.Tensor
    share: torch.Tensor
    score: float


def grad_cam(model: GraspNet, views: torch.Tensor, tokens: torch.Tensor,
             token_index: int | None = None, mirror: bool = False) -> Explanation:
    """Grad-CAM per view for one scene's sequence, or for one of its tokens.

    Args:
        views: (1, V, 1, H, W) float in [0, 1] (one scene, every view real).
        tokens: (T,) ids ``<bos> t1 .. tn <eos>``; the explained score is the sum of the chosen
            tokens' logits (the class score of Grad-CAM, pre-softmax so it does not saturate), or
            the logit of output ``token_index`` (0 = first primitive; n = <eos>) alone.
        mirror: explain ``GraspNet.encode(..., mirror=True)``: the feature is the mean of the views'
            and their mirror images', and each view's map is the sum of its own map and the
            mirrored-back map of its mirror image (its share the mean of the two shares).
    Returns:
        An Explanation. The gradient reaches a view only through the pooled elements it won (max
        pooling), so a view that won nothing has an all-zero map. Maps share one scale (divided by
        the largest value over all views), so they compare across views. With a fovea each
        stream's map is taken as score per input pixel (a cell's Grad-CAM value over the pixels
        the cell covers) and the fovea's is added over the crop it reads.
    """
    _, V, _, H, W = views.shape
    copies = 2 if mirror else 1  # the scene, then its mirror image
    mask = torch.ones(1, V, dtype=torch.bool)
    if mirror:
        views, mask = with_mirror(views, mask)
    was_training = model.training
    model.eval()
    try:
        with torch.enable_grad():
            maps = tuple(m.detach().requires_grad_(True)
                         for m in model.view_features(views, mask))  # (copies, V, C, h, w) each
            feat = model.embed_maps(maps, mask)  # (copies, E)
            feat = mirror_mean(feat) if mirror else feat  # (1, E)
            logits = model.decoder(feat, tokens[None, :-1])[0]  # (T-1, Vocab)
            chosen = logits.gather(1, tokens[1:, None]).squeeze(1)  # (T-1,)
            score = chosen.sum() if token_index is None else chosen[token_index]
            grads = torch.autograd.grad(score, maps)  # (1, V, C, h, w) each
        heat = views.new_zeros(copies, V, H, W)
        for m, grad, (o, side) in zip(maps, grads, model.windows(H)):
            alpha = grad.mean(dim=(3, 4), keepdim=True)  # (copies, V, C, 1, 1)
            cam = torch.relu((alpha * m.detach()).sum(dim=2))  # (copies, V, h, w)
            cam = cam * (cam.shape[2] * cam.shape[3] / side ** 2)  # per input pixel
            cam = F.interpolate(cam, size=(side, side), mode="bilinear", align_corners=False)
            heat[..., o:o + side, o:o + side] += cam
        if mirror:
            heat = heat[:1] + heat[1:].flip(-1)  # the windows are centred, so they mirror too
        heat = heat[0]
        top = heat.max()
        heat = heat / top if top > 0 else heat  # (V, H, W) in [0, 1]
        every = torch.cat([m.detach().flatten(2) for m in maps], dim=2)  # (copies, V, K)
        share = model.pool.share(every[..., None, None], mask).mean(dim=0)  # (V,)
    finally:
        model.train(was_training)
    return Explanation(heat=heat.clamp(0, 1), share=share, score=float(score.detach()))
