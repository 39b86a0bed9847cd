"""A GraspNet copy for inference only: BatchNorm folded into the convs, weights channels-last,
the input stage's 256-entry table computed once.

The same function as the eval-mode model up to float rounding (the folded conv sums the same
terms in another order; the encoder's features differ by about 1e-6 relative), for a little
over half the encoder time on two CPU threads (``benchmarks/bench_predict.py``):

- an eval-mode BatchNorm is an affine map per channel, so it folds into the conv before it
  (``torch.nn.utils.fusion.fuse_conv_bn_eval``): one pass over each map fewer;
- the input stage's lookup gives channels-last maps; with NCHW weights oneDNN converts every
  conv weight to channels-last on every call, so the copy stores them that way once;
- the input stage's table is a function of its parameters alone: made once, not per call.

Nothing here trains: the copy is in eval mode, its parameters need no gradient, and the
original model (for Grad-CAM, retraining) is left as it was.
"""

from __future__ import annotations

import copy

import torch
from torch import nn
from torch.nn.utils.fusion import fuse_conv_bn_eval

from .backbone import InputStage


class FrozenStage(InputStage):
    """An input stage whose table was made once from another stage (same lookup, same output)."""

    def __init__(self, stage: InputStage) -> None:
        super().__init__(tuple(stage.mean.flatten().tolist()), tuple(stage.std.flatten().tolist()))
        self.stage = stage
        with torch.no_grad():
            self.register_buffer("lut", stage.table().detach().clone(), persistent=False)

    def curve(self, levels: torch.Tensor) -> torch.Tensor:
        return self.stage.curve(levels)

    def table(self) -> torch.Tensor:
        return self.lut  # (L, C)


def fold_batchnorm(features: nn.Sequential) -> nn.Sequential:
    """Conv -> BatchNorm pairs of an eval-mode feature stack replaced by one conv with a bias."""
    out: list[nn.Module] = []
    mods = list(features)
    k = 0
    while k < len(mods):
        m = mods[k]
        if (type(m) is nn.Conv2d and k + 1 < len(mods)  # not PatchConv: it has no bias
                and isinstance(mods[k + 1], nn.BatchNorm2d)):
            out.append(fuse_conv_bn_eval(m, mods[k + 1]))
            k += 2
        else:
            out.append(m)
            k += 1
    return nn.Sequential(*out)


@torch.no_grad()
def for_inference(model: nn.Module) -> nn.Module:
    """An eval-mode copy of a GraspNet with folded BatchNorm, channels-last weights and a fixed
    input table; ``model`` itself is not changed."""
    frozen = copy.deepcopy(model).eval()
    for name in ("backbone", "fovea", "middle"):
        features = getattr(frozen, name, None)
        if isinstance(features, nn.Sequential):
            setattr(frozen, name, fold_batchnorm(features))
    frozen.color = FrozenStage(frozen.color)
    frozen.requires_grad_(False)
    return frozen.to(memory_format=torch.channels_last)
