"""Configuration of the grasp-strategy captioner, as data."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields

from .backbone import CFGS
from .vocab import DEFAULT_VOCAB

BACKBONES = (*CFGS, "vgg11_bn", "vgg16_bn")  # the compact cfgs, then torchvision's
COLOR_MODES = ("learned", "replicate", "gray1")
POOL_MODES = ("max", "mean")
SEED_MODES = ("input", "state")
CONTEXT_STEMS = ("resize", "patch")

# ImageNet statistics: the pseudo-coloured image is normalised with them so a pretrained VGG sees
# inputs at its operating point; the 1-channel variant uses their channel mean.
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


class ConfigError(ValueError):
    """A configuration value outside its valid choices."""


@dataclass
class GraspNetConfig:
    """Everything that defines a GraspNet; saved in every checkpoint and run folder."""

    backbone: str = "compact"        # one of BACKBONES
    color: str = "learned"           # pseudo-colouring: one of COLOR_MODES
    color_hidden: int = 10           # hidden channels of the 1x1 pseudo-colouring net
    image_size: int = 128            # views are resized to this square size
    pool: str = "max"                # view pooling: one of POOL_MODES
    head_grid: int = 2               # pooled map -> head_grid x head_grid average pool -> vector
    head_max: bool = False           # also the spatial max of each channel of the pooled map
    coords: bool = False             # append x, y coordinate planes to the backbone's input
    fovea: int = 0                   # side (px) of a centred crop read at full resolution (0: off)
    context_size: int = 0            # side the whole view is resized to for the backbone (0: S)
    resize_first: bool = False       # resize the gray view to context_size, then pseudo-colour it
    middle: int = 0                  # side (px) of a centred crop resized to context_size for a
                                     # third backbone (0: off)
    context_stem: str = "resize"     # how the whole view reaches context_size: "resize" it, or
                                     # "patch": a patchify stem reads it at full resolution
    embed_dim: int = 128             # token embedding and image feature size
    hidden_dim: int = 256            # LSTM hidden size
    seed_mode: str = "input"         # "input": Show and Tell; "state": image sets (h0, c0)
    merge: bool = True               # also add the image feature to every LSTM output
    dropout: float = 0.1
    freeze_backbone: bool = False
    max_views: int = 12
    aux_weight: float = 0.5          # weight of the auxiliary geometry loss (0: no geometry head)
    predicate_weight: float = 0.0    # weight of the auxiliary loss on §4's comparisons (0: none)
    view_aux_weight: float = 0.0     # the two auxiliary losses also on every view read alone
                                     # (as a 1-view scene), times this weight (0: pooled only)
    vocab: tuple[str, ...] = field(default_factory=lambda: DEFAULT_VOCAB)

    def __post_init__(self) -> None:
        self.vocab = tuple(self.vocab)
        for name, choices in (("backbone", BACKBONES), ("color", COLOR_MODES),
                              ("pool", POOL_MODES), ("seed_mode", SEED_MODES),
                              ("context_stem", CONTEXT_STEMS)):
            if getattr(self, name) not in choices:
                raise ConfigError(f"{name}={getattr(self, name)!r}; choose one of {choices}")
        if not 0 <= self.dropout < 1:
            raise ConfigError(f"dropout={self.dropout}: choose a probability in [0, 1)")
        if self.fovea:
            if self.backbone not in CFGS:
                raise ConfigError(f"fovea needs a compact backbone, one of {tuple(CFGS)}; "
                                  f"got {self.backbone!r}")
            if not 16 <= self.fovea <= self.image_size:
                raise ConfigError(f"fovea={self.fovea}: choose 16..image_size "
                                  f"({self.image_size}) px, or 0 for off")
        if self.context_size and not 16 <= self.context_size <= self.image_size:
            raise ConfigError(f"context_size={self.context_size}: choose 16..image_size "
                              f"({self.image_size}) px, or 0 for image_size")
        if self.middle and not (self.context_size and
                                self.context_size < self.middle <= self.image_size):
            raise ConfigError(f"middle={self.middle}: the middle crop is resized to context_size, "
                              f"so set context_size and choose middle in context_size+1.."
                              f"image_size ({self.context_size or 'unset'}, {self.image_size}), "
                              f"or 0 for off")
        if self.context_stem == "patch":
            if (self.backbone not in CFGS or not self.context_size
                    or self.context_size >= self.image_size
                    or self.image_size % self.context_size):
                raise ConfigError(f"context_stem='patch' needs a compact backbone and a "
                                  f"context_size that divides image_size ({self.image_size}) "
                                  f"and is smaller; got backbone={self.backbone!r}, "
                                  f"context_size={self.context_size}")
        if self.resize_first and self.coords:
            raise ConfigError("resize_first and coords cannot be combined: the coordinate "
                              "planes are laid over the full-resolution view")
        if self.view_aux_weight < 0 or (self.view_aux_weight > 0 and self.aux_weight <= 0
                                        and self.predicate_weight <= 0):
            raise ConfigError(f"view_aux_weight={self.view_aux_weight}: it weighs the auxiliary "
                              f"losses on single views, so it needs aux_weight or "
                              f"predicate_weight above 0, and must not be negative")
        if self.vocab[:3] != DEFAULT_VOCAB[:3]:
            raise ConfigError(f"the vocabulary must start with {DEFAULT_VOCAB[:3]}")

    @property
    def color_channels(self) -> int:
        return 1 if self.color == "gray1" else 3

    @property
    def patch(self) -> int:
        """Side of the context stream's patchify stem (0: none): the stride-2 stem on the view
        resized to context_size, folded into one stride, so the maps after it keep their size."""
        if self.context_stem != "patch":
            return 0
        return 2 * self.image_size // self.context_size

    @property
    def in_channels(self) -> int:
        """The backbone's input planes: the colour planes, then the coordinates if any."""
        return self.color_channels + (2 if self.coords else 0)

    def preprocessing(self) -> dict:
        """How raw views become model input; stored in checkpoints for the app and the CLIs."""
        if self.color == "gray1":
            mean, std = [sum(IMAGENET_MEAN) / 3], [sum(IMAGENET_STD) / 3]
        else:
            mean, std = list(IMAGENET_MEAN), list(IMAGENET_STD)
        return {"image_size": self.image_size, "input": "8-bit gray, resized bilinear, / 255",
                "mean": mean, "std": std}

    def to_dict(self) -> dict:
        d = asdict(self)
        d["vocab"] = list(self.vocab)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "GraspNetConfig":
        known = {f.name for f in fields(cls)}
        d = {"aux_weight": 0.0, "merge": False, "head_max": False, "coords": False,
             **d}  # saved before these
        return cls(**{k: v for k, v in d.items() if k in known})
