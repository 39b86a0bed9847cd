"""Pseudo-colouring and VGG-style backbones (architecture as data plus one builder)."""

from __future__ import annotations

from typing import Union

import torch
from torch import nn

# Compact cfgs: "S<n>" is a stride-2 3x3 conv (a cheap stem at 128 px), ints are 3x3 convs with
# BN + ReLU, "M" is 2x2 max pooling. "compact" maps 128 px to 256 x 8 x 8 in about 10 ms for six
# views on two CPU threads; "tiny" is for tests.
CFGS: dict[str, list[Union[str, int]]] = {
    "compact": ["S32", "M", 64, "M", 128, 128, "M", 256, 256],
    "tiny": ["S8", "M", 16, "M", 16],
}


class PseudoColor(nn.Module):
    """Learned gray -> 3-channel map: 1x1 conv (1 -> hidden), ReLU, 1x1 conv (hidden -> 3).

    The hidden units are hinges relu(x - t_i) at thresholds t_i spread over [0, 1) and the output
    starts as the copy of the t = 0 unit into all three channels (plus a little noise), so a
    pretrained backbone starts from its operating point and training can learn a tone curve.
    """

    def __init__(self, hidden: int = 10, noise: float = 0.01) -> None:
        super().__init__()
        self.expand = nn.Conv2d(1, hidden, 1)
        self.mix = nn.Conv2d(hidden, 3, 1)
        with torch.no_grad():
            self.expand.weight.fill_(1.0)
            self.expand.bias.copy_(-torch.linspace(0.0, 0.9, hidden))
            self.mix.weight.normal_(0.0, noise)
            self.mix.weight[:, 0] += 1.0
            self.mix.bias.zero_()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.mix(torch.relu(self.expand(x)))  # (N, 1, H, W) -> (N, 3, H, W)


class Replicate(nn.Module):
    """Plain channel replication gray -> RGB (the ablation's baseline)."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x.expand(-1, 3, -1, -1)  # (N, 1, H, W) -> (N, 3, H, W)


def make_color(mode: str, hidden: int = 10) -> nn.Module:
    """The input stage for a color mode: "learned", "replicate" or "gray1" (identity)."""
    if mode == "learned":
        return PseudoColor(hidden)
    if mode == "replicate":
        return Replicate()
    return nn.Identity()


def make_layers(cfg: list[Union[str, int]], in_channels: int = 3) -> nn.Sequential:
    """torchvision's ``vgg.make_layers`` with BN, plus a parametric input width and "S<n>" strides."""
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


def build_backbone(name: str, in_channels: int = 3) -> nn.Sequential:
    """A feature extractor (N, in_channels, H, W) -> (N, C, h, w), randomly initialised.

    "vgg11_bn"/"vgg16_bn" are torchvision's ``features`` (no classifier, no downloads); for one input
    channel their first conv is rebuilt with one input plane.
    """
    if name in CFGS:
        features = make_layers(CFGS[name], in_channels)
        for m in features.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
        return features
    from torchvision.models import vgg11_bn, vgg16_bn  # lazy: only the optional path needs it
    features = {"vgg11_bn": vgg11_bn, "vgg16_bn": vgg16_bn}[name](weights=None).features
    if in_channels != 3:
        first = features[0]
        features[0] = nn.Conv2d(in_channels, first.out_channels, 3, padding=1)
    return features


def load_backbone_weights(features: nn.Sequential, state: dict[str, torch.Tensor]) -> list[str]:
    """Load a torchvision VGG state dict (full model or ``features.*`` only) into ``features``.

    A 3-plane first conv is summed over its input planes when the backbone takes one plane (the
    gray image is the mean of identical channels). Returns the keys of ``features`` left untouched;
    raises ValueError when nothing matches or a shape disagrees.
    """
    if any(k.startswith("features.") for k in state):
        state = {k[len("features."):]: v for k, v in state.items() if k.startswith("features.")}
    own = features.state_dict()
    first = next(k for k in own if k.endswith("weight"))
    if first in state and own[first].shape[1] == 1 and state[first].shape[1] == 3:
        state = dict(state, **{first: state[first].sum(dim=1, keepdim=True)})
    bad = [k for k in state if k in own and own[k].shape != state[k].shape]
    if bad or not any(k in own for k in state):
        raise ValueError(f"backbone weights do not fit this backbone (mismatched: {bad[:5]})")
    missing = [k for k in own if k not in state]
    features.load_state_dict({k: state.get(k, v) for k, v in own.items()})
    return missing
