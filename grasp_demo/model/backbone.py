"""Pseudo-colouring and VGG-style backbones (architecture as data plus one builder)."""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Union

import torch
import torch.nn.functional as F
from torch import nn

# Compact cfgs: "S<n>" is a stride-2 3x3 conv (a cheap stem at 128 px), ints are 3x3 convs with
# BN + ReLU, "M" is 2x2 max pooling. "compact" maps 128 px to 256 x 8 x 8 (receptive field 89 px)
# with about 0.1 GMAC a view, so six views take under 10 ms on two CPU threads and training sees
# about 200 views/s; "deep" adds a second conv at 32 x 32 and at 8 x 8 (receptive field 128 px,
# 0.17 GMAC a view; in bf16 training about as fast as "compact", whose step is bound by memory
# traffic rather than arithmetic); "fine" also has a second conv at 64 x 64, before the first
# pooling (finer detail of small objects, about 0.2 GMAC a view); "tiny" is for tests.
CFGS: dict[str, list[Union[str, int]]] = {
    "compact": ["S32", "M", 64, "M", 128, 128, "M", 256],
    "deep": ["S32", "M", 64, 64, "M", 128, 128, "M", 256, 256],
    "fine": ["S32", 32, "M", 64, 64, "M", 128, 128, "M", 256, 256],
    "tiny": ["S8", "M", 16, "M", 16],
    # "compact" at three quarters and half of its widths, for trading width against steps: the
    # fovea-and-context model trains x1.30 and x1.85 as fast on one thread (x1.54 for the half
    # width on two; docs/experiments.md, "Backbone")
    "compact_w75": ["S24", "M", 48, "M", 96, 96, "M", 192],
    "compact_w50": ["S16", "M", 32, "M", 64, 64, "M", 128],
}


LEVELS = 256  # views are 8-bit gray: the input stage is exact on these levels


class InputStage(nn.Module, ABC):
    """Gray (N, 1, H, W) in [0, 1] -> normalised (N, C, H, W), applied as a 256-entry lookup table.

    The views are 8-bit, so any pointwise gray -> C map is exactly its values on the 256 levels;
    evaluating the map there and indexing is several times cheaper on CPU than running 1x1 convs at
    full resolution, and gradients still reach the map's parameters through the table. Inputs
    between levels (after augmentation) are rounded to the nearest level, as a camera would.
    """

    def __init__(self, mean: tuple[float, ...], std: tuple[float, ...]) -> None:
        super().__init__()
        self.register_buffer("mean", torch.tensor(mean).view(1, -1), persistent=False)
        self.register_buffer("std", torch.tensor(std).view(1, -1), persistent=False)

    @abstractmethod
    def curve(self, levels: torch.Tensor) -> torch.Tensor:
        """The pointwise map on levels (L, 1) -> (L, C), before normalisation."""

    def table(self) -> torch.Tensor:
        levels = torch.linspace(0.0, 1.0, LEVELS, device=self.mean.device).view(LEVELS, 1)
        return (self.curve(levels) - self.mean) / self.std  # (L, C)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        idx = (x[:, 0] * (LEVELS - 1)).round().long().clamp(0, LEVELS - 1)  # (N, H, W)
        return TableLookup.apply(self.table(), idx)  # (N, C, H, W), channels-last


class TableLookup(torch.autograd.Function):
    """out[n, c, y, x] = table[idx[n, y, x], c], with a histogram for the table's gradient.

    The forward is ``F.embedding`` (its (N, H, W, C) result, seen as (N, C, H, W), is already in
    the channels-last layout the backbone keeps). Autograd's backward of an indexing op is an
    accumulating scatter of every pixel into 256 rows, which on CPU serialises on the collisions;
    the gradient of each table entry is just the sum of the output gradient over the pixels at that
    level, which ``torch.bincount`` with weights computes in one linear pass per channel (the
    whole bf16 training step got 1.22x faster, ``benchmarks/bench_train.py``; docs/model.md).
    """

    @staticmethod
    def forward(ctx, table: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
        ctx.save_for_backward(idx)
        ctx.levels = table.shape[0]
        return F.embedding(idx, table).permute(0, 3, 1, 2)

    @staticmethod
    def backward(ctx, grad: torch.Tensor) -> tuple[torch.Tensor, None]:
        (idx,) = ctx.saved_tensors
        flat = idx.reshape(-1)
        g = grad.permute(0, 2, 3, 1).reshape(-1, grad.shape[1])  # (pixels, C)
        cols = [torch.bincount(flat, weights=g[:, c], minlength=ctx.levels)
                for c in range(g.shape[1])]
        return torch.stack(cols, dim=1).to(grad.dtype), None  # bincount gives f64 for bf16


class PseudoColor(InputStage):
    """Learned gray -> 3 channels: 1x1 conv (1 -> hidden), ReLU, 1x1 conv (hidden -> 3).

    The hidden units are hinges relu(x - t_i) at thresholds t_i spread over [0, 1) and the output
    starts as the copy of the t = 0 unit into all three channels (plus a little noise), so a
    pretrained backbone starts from its operating point and training can learn a tone curve.
    """

    def __init__(self, mean: tuple[float, ...], std: tuple[float, ...], hidden: int = 10,
                 noise: float = 0.01) -> None:
        super().__init__(mean, std)
        self.expand = nn.Conv2d(1, hidden, 1)
        self.mix = nn.Conv2d(hidden, 3, 1)
        with torch.no_grad():
            self.expand.weight.fill_(1.0)
            self.expand.bias.copy_(-torch.linspace(0.0, 0.9, hidden))
            self.mix.weight.normal_(0.0, noise)
            self.mix.weight[:, 0] += 1.0
            self.mix.bias.zero_()

    def curve(self, levels: torch.Tensor) -> torch.Tensor:
        x = levels.view(-1, 1, 1, 1)  # (L, 1, 1, 1): the 1x1 convs on every level at once
        return self.mix(torch.relu(self.expand(x))).flatten(1)  # (L, 3)


class Replicate(InputStage):
    """Plain channel replication gray -> the backbone's C channels (3, or 1 for "gray1")."""

    def curve(self, levels: torch.Tensor) -> torch.Tensor:
        return levels.expand(-1, self.mean.shape[1])  # (L, C)


def make_color(mode: str, mean: tuple[float, ...], std: tuple[float, ...],
               hidden: int = 10) -> InputStage:
    """The input stage for a color mode: "learned", "replicate" or "gray1" (1-channel input)."""
    if mode == "learned":
        return PseudoColor(mean, std, hidden)
    return Replicate(mean, std)


def make_layers(cfg: list[Union[str, int]], in_channels: int = 3) -> nn.Sequential:
    """torchvision's ``vgg.make_layers`` with BN, a parametric input width and "S<n>" strides."""
    layers: list[nn.Module] = []
    c = in_channels
    for v in cfg:
        if v == "M":
            layers.append(nn.MaxPool2d(kernel_size=2, stride=2))
            continue
        stride = 2 if isinstance(v, str) else 1
        out = int(v[1:]) if isinstance(v, str) else int(v)
        layers += [nn.Conv2d(c, out, 3, stride=stride, padding=1, bias=False),
                   nn.BatchNorm2d(out), nn.ReLU(inplace=True)]
        c = out
    return nn.Sequential(*layers)


def out_channels(features: nn.Sequential) -> int:
    """Channels of the last conv in a feature stack."""
    return [m for m in features.modules() if isinstance(m, nn.Conv2d)][-1].out_channels


def stride_free(cfg: list[Union[str, int]]) -> list[Union[str, int]]:
    """The cfg with its "S<n>" stride-2 convs made stride 1: twice the resolution at every stage."""
    return [int(v[1:]) if isinstance(v, str) and v.startswith("S") else v for v in cfg]


class PatchConv(nn.Conv2d):
    """A P x P conv with stride P (non-overlapping patches, no padding), computed as one matrix
    product over the patches: the same function and parameters as ``nn.Conv2d``, but oneDNN's
    backward of a large-stride conv on CPU took about 110 ms of a 680 ms training step, and the
    patches' reshape and the product take a few."""

    def __init__(self, in_channels: int, out_channels: int, patch: int) -> None:
        super().__init__(in_channels, out_channels, patch, stride=patch, bias=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        N, C, H, W = x.shape
        p = self.kernel_size[0]
        h, w = H // p, W // p
        x = x[..., :h * p, :w * p].permute(0, 2, 3, 1)  # (N, H, W, C); free when channels-last
        x = x.reshape(N, h, p, w, p, C).permute(0, 1, 3, 2, 4, 5).reshape(N, h, w, p * p * C)
        weight = self.weight.permute(0, 2, 3, 1).reshape(self.out_channels, -1)  # (out, p p C)
        return F.linear(x, weight).permute(0, 3, 1, 2)  # (N, out, h, w), channels-last


def patch_stem(cfg: list[Union[str, int]], in_channels: int, patch: int) -> nn.Sequential:
    """The compact cfg with its stride-2 stem "S<n>" replaced by a patchify stem: a ``patch`` x
    ``patch`` conv with stride ``patch`` (non-overlapping patches, as the stems of ViT and
    ConvNeXt), BN and ReLU, then the rest of the cfg.

    On a view ``patch / 2`` times the context size it gives the stem's map size, so the layers
    after it cost what they cost on the resized view; but every output reads the full-resolution
    pixels of its patch through learned filters, where a resize to the context size averages
    them away first.
    """
    head = cfg[0]
    if not (isinstance(head, str) and head.startswith("S")):
        raise ValueError(f"a patch stem replaces a stride-2 stem 'S<n>'; this cfg starts {head!r}")
    out = int(head[1:])
    stem = [PatchConv(in_channels, out, patch), nn.BatchNorm2d(out),
            nn.ReLU(inplace=True)]
    return nn.Sequential(*stem, *make_layers(cfg[1:], out))


def build_backbone(name: str, in_channels: int = 3, full_resolution: bool = False,
                   patch: int = 0) -> nn.Sequential:
    """A feature extractor (N, in_channels, H, W) -> (N, C, h, w), randomly initialised.

    "vgg11_bn"/"vgg16_bn" are torchvision's ``features`` (no classifier, no downloads); for one
    input channel their first conv is rebuilt with one input plane. ``full_resolution`` builds a
    compact cfg without its stem's stride (``stride_free``), as the fovea stream uses; ``patch`` =
    P builds it with a P x P, stride-P patchify stem instead of its stride-2 one (``patch_stem``).
    """
    if name in CFGS:
        if full_resolution and patch:
            raise ValueError("full_resolution and patch are exclusive: both replace the stem")
        if patch:
            features = patch_stem(CFGS[name], in_channels, patch)
        else:
            features = make_layers(stride_free(CFGS[name]) if full_resolution else CFGS[name],
                                   in_channels)
        for m in features.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
        return features
    if full_resolution or patch:
        raise ValueError(f"backbone {name!r} has no stride-free or patch-stem variant; use one of "
                         f"{sorted(CFGS)}")
    from torchvision.models import vgg11_bn, vgg16_bn  # lazy: only the optional path needs it
    features = {"vgg11_bn": vgg11_bn, "vgg16_bn": vgg16_bn}[name](weights=None).features
    if in_channels != 3:
        first = features[0]
        features[0] = nn.Conv2d(in_channels, first.out_channels, 3, padding=1)
    return features


Taps = tuple[tuple[int, int], ...]  # (ReLU index in the stack, grid side) a tapped map


def tapped_forward(features: nn.Sequential, x: torch.Tensor, taps: Taps
                   ) -> tuple[torch.Tensor, list[torch.Tensor]]:
    """``features(x)``, and the maps after its ReLUs number ``taps[i][0]`` (counted from 0, so
    the same in a stack whose BatchNorm was folded away) average-pooled to ``taps[i][1]``
    squared cells: (N, C, h, w) and one (N, C g g) a tap, in the order of ``taps``."""
    want = {k: g for k, g in taps}
    found: dict[int, torch.Tensor] = {}
    n = 0
    for m in features:
        x = m(x)
        if isinstance(m, nn.ReLU):
            if n in want:
                found[n] = F.adaptive_avg_pool2d(x, want[n]).flatten(1)
            n += 1
    missing = [k for k in want if k not in found]
    if missing:
        raise ValueError(f"the feature stack has {n} ReLUs; no tap {missing}")
    return x, [found[k] for k, _ in taps]


def coordinate_planes(x: torch.Tensor) -> torch.Tensor:
    """x (N, C, H, W) -> (N, C + 2, H, W): the column and row coordinates in [-1, 1] appended.

    CoordConv (Liu et al., 2018): convolutions are translation-equivariant, so without these a
    feature cannot tell where in the view it fires, and where the table's edge or the wall lies
    relative to the centred object is what e and g are.
    """
    N, _, H, W = x.shape
    ys = torch.linspace(-1.0, 1.0, H, device=x.device, dtype=x.dtype).view(1, 1, H, 1)
    xs = torch.linspace(-1.0, 1.0, W, device=x.device, dtype=x.dtype).view(1, 1, 1, W)
    return torch.cat([x, xs.expand(N, 1, H, W), ys.expand(N, 1, H, W)], dim=1)


def load_backbone_weights(features: nn.Sequential, state: dict[str, torch.Tensor],
                          extra_planes: int = 0) -> list[str]:
    """Load a torchvision VGG state dict (full model or ``features.*`` only) into ``features``.

    A 3-plane first conv is summed over its input planes when the backbone takes one colour plane
    (the gray image is the mean of identical channels); ``extra_planes`` input planes after the
    colour ones (coordinates) get zero weights, so the loaded network computes what it did.
    Returns the keys of ``features`` left untouched; raises ValueError when nothing matches or a
    shape disagrees.
    """
    if any(k.startswith("features.") for k in state):
        state = {k[len("features."):]: v for k, v in state.items() if k.startswith("features.")}
    own = features.state_dict()
    first = next(k for k in own if k.endswith("weight"))
    if first in state and state[first].dim() == 4:
        w = state[first]
        if own[first].shape[1] - extra_planes == 1 and w.shape[1] == 3:
            w = w.sum(dim=1, keepdim=True)
        if extra_planes:
            w = torch.cat([w, w.new_zeros(w.shape[0], extra_planes, *w.shape[2:])], dim=1)
        state = dict(state, **{first: w})
    bad = [k for k in state if k in own and own[k].shape != state[k].shape]
    if bad or not any(k in own for k in state):
        raise ValueError(f"backbone weights do not fit this backbone (mismatched: {bad[:5]})")
    missing = [k for k in own if k not in state]
    features.load_state_dict({k: state.get(k, v) for k, v in own.items()})
    return missing
