"""GraspNet: pseudo-colouring -> shared VGG-style backbone -> view pooling -> LSTM decoder."""

from __future__ import annotations

from functools import cache

import torch
import torch.nn.functional as F
from torch import nn

from .backbone import (
    Taps,
    build_backbone,
    coordinate_planes,
    make_color,
    out_channels,
    tapped_forward,
)
from .batch import Targets
from .config import GraspNetConfig
from .geometry import N_PREDICATES, N_TARGETS, geometry_loss, predicate_loss
from .pooling import ViewPool
from .vocab import PAD_ID, constrain


@cache
def _cpu_has_bf16_lstm() -> bool:
    """Whether oneDNN can run the LSTM in bf16 on this CPU (it needs AVX-512 or AMX).

    PyTorch has no public query for this; a build without the private op answers False (fp32).
    """
    query = getattr(torch.ops.mkldnn, "_is_mkldnn_bf16_supported", None)
    return bool(query()) if query is not None else False


class Decoder(nn.Module):
    """An LSTM over token embeddings, seeded by the image feature (Show and Tell).

    With ``merge`` the image feature is also projected and added to every LSTM output before the
    vocabulary layer (the "merge" architecture): seeded alone, the LSTM needs hundreds of steps
    to start using the image, which a CPU budget cannot spare (see docs/model.md).
    """

    def __init__(self, config: GraspNetConfig) -> None:
        super().__init__()
        E, Hd = config.embed_dim, config.hidden_dim
        self.seed_mode = config.seed_mode
        self.embed = nn.Embedding(len(config.vocab), E, padding_idx=PAD_ID)
        self.lstm = nn.LSTM(E, Hd, batch_first=True)
        with torch.no_grad():  # forget-gate bias 1: the seed survives the first steps
            self.lstm.bias_ih_l0[Hd:2 * Hd].fill_(1.0)
            self.lstm.bias_hh_l0[Hd:2 * Hd].zero_()
        if self.seed_mode == "state":
            self.init_h = nn.Linear(E, Hd)
            self.init_c = nn.Linear(E, Hd)
        self.merge = nn.Linear(E, Hd) if config.merge else None
        self.drop = nn.Dropout(config.dropout)
        self.out = nn.Linear(Hd, len(config.vocab))

    def _lstm(self, x: torch.Tensor, state: tuple[torch.Tensor, ...] | None = None):
        """The LSTM; in fp32 under CPU autocast where oneDNN has no bf16 LSTM (no AVX-512 or AMX),
        which would otherwise fail with "could not create a primitive descriptor"."""
        if x.device.type == "cpu" and torch.is_autocast_enabled("cpu") and not _cpu_has_bf16_lstm():
            with torch.autocast("cpu", enabled=False):
                hc = None if state is None else tuple(s.float() for s in state)
                return self.lstm(x.float(), hc)
        return self.lstm(x, state)

    def seed(self, feat: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """Decoder state after seeing the image: feat (N, E) -> (h, c[, m]).

        h, c are (1, N, Hd); m (1, N, Hd) is the merge term, present when ``merge`` is on (it is
        carried in the state so beam search reorders it with h and c).
        """
        if self.seed_mode == "state":
            state = (torch.tanh(self.init_h(feat)).unsqueeze(0), self.init_c(feat).unsqueeze(0))
        else:
            _, state = self._lstm(feat.unsqueeze(1))  # the image is the LSTM's first input
        if self.merge is not None:
            state = (*state, self.merge(feat).unsqueeze(0))
        return state

    def _logits(self, out: torch.Tensor, state: tuple[torch.Tensor, ...]) -> torch.Tensor:
        """LSTM outputs (N, T, Hd) -> unconstrained logits (N, T, V)."""
        if len(state) == 3:
            out = out + state[2].transpose(0, 1)  # (N, 1, Hd) broadcast over T
        return self.out(self.drop(out))

    def forward(self, feat: torch.Tensor, inputs: torch.Tensor) -> torch.Tensor:
        """Teacher forcing: feat (N, E), inputs (N, T) ids from <bos> -> logits (N, T, V)."""
        state = self.seed(feat)
        out, _ = self._lstm(self.embed(inputs), state[:2])  # (N, T, Hd)
        return constrain(self._logits(out, state))  # (N, T, V), disallowed tokens at -inf

    def step(self, prev: torch.Tensor, state: tuple[torch.Tensor, ...], t: int
             ) -> tuple[torch.Tensor, tuple[torch.Tensor, ...]]:
        """One decoding step: prev (N,) ids -> log-probs (N, V) of output step t, new state."""
        out, hc = self._lstm(self.embed(prev).unsqueeze(1), state[:2])  # (N, 1, Hd)
        state = (*hc, *state[2:])
        logits = constrain(self._logits(out, state)[:, 0], step=t)  # (N, V)
        return F.log_softmax(logits, dim=-1), state


class Head(nn.Module):
    """Pooled maps, one (B, C, h, w) per stream -> image feature (B, E).

    Each map is average-pooled to a coarse G x G layout; with ``head_max`` the spatial maximum of
    every channel is appended (whether a feature fires anywhere, however small the region: a
    small object fills a fraction of one cell and an average dilutes it). The streams' vectors
    are concatenated; then linear, ReLU, dropout.
    """

    def __init__(self, channels: int, config: GraspNetConfig, streams: int = 1) -> None:
        super().__init__()
        g = config.head_grid
        self.grid = nn.AdaptiveAvgPool2d(g)
        self.max = nn.AdaptiveMaxPool2d(1) if config.head_max else None
        n_in = streams * channels * (g * g + (1 if config.head_max else 0))
        self.proj = nn.Sequential(nn.Linear(n_in, config.embed_dim), nn.ReLU(inplace=True),
                                  nn.Dropout(config.dropout))

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        # checkpoints written before this class held the head as one Sequential ("head.2.*")
        for k in ("weight", "bias"):
            if f"{prefix}2.{k}" in state_dict:
                state_dict[f"{prefix}proj.0.{k}"] = state_dict.pop(f"{prefix}2.{k}")
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    def forward(self, maps: tuple[torch.Tensor, ...]) -> torch.Tensor:
        parts = []
        for x in maps:
            parts.append(self.grid(x).flatten(1))
            if self.max is not None:
                parts.append(self.max(x).flatten(1))
        return self.proj(torch.cat(parts, dim=1))


class GraspNet(nn.Module):
    """Reads 1..12 gray views of one object and writes its grasp strategy as tokens.

    Views are float in [0, 1], shape (B, V, 1, H, W), with a (B, V) bool mask of real views.

    With ``config.fovea`` = F each view is read by two streams, pooled over views each on its
    own: the backbone reads the whole view (resized to ``config.context_size`` if set) and a
    second backbone of the same cfg without its stem's stride reads the centred F x F crop at
    full resolution. The object stands at the point every camera looks at (§3, up to the
    jitter), so the crop holds it at twice the resolution the stem would leave, where the rules'
    thresholds on small objects (5 cm is about 9 px) are decided; the whole view keeps the
    table's edge and the wall.
    """

    def __init__(self, config: GraspNetConfig) -> None:
        super().__init__()
        self.config = config
        pre = config.preprocessing()
        self.color = make_color(config.color, tuple(pre["mean"]), tuple(pre["std"]),
                                config.color_hidden)
        self.backbone = build_backbone(config.backbone, config.in_channels, patch=config.patch)
        self.fovea = (build_backbone(config.backbone, config.in_channels, full_resolution=True)
                      if config.fovea else None)
        self.middle = (build_backbone(config.backbone, config.in_channels)
                       if config.middle else None)
        self.pool = ViewPool(config.pool)
        self.head = Head(out_channels(self.backbone), config, len(self.streams()))
        self.decoder = Decoder(config)
        # Auxiliary head: the scene's w, l, h, e, g from the pooled feature (training signal only).
        self.geometry = nn.Linear(config.embed_dim, N_TARGETS) if config.aux_weight > 0 else None
        # And one for the comparisons of §4's rules (h >= H, w > A, ...), also training only.
        self.predicates = (nn.Linear(config.embed_dim, N_PREDICATES)
                           if config.predicate_weight > 0 else None)
        if config.freeze_backbone:
            self.backbone.requires_grad_(False)

    def train(self, mode: bool = True) -> "GraspNet":
        super().train(mode)
        if self.config.freeze_backbone:
            self.backbone.eval()  # frozen means frozen BatchNorm statistics too
        return self

    def streams(self) -> list[tuple[nn.Sequential, int, bool]]:
        """(backbone, crop side or 0 for the whole view, resized to context_size?) per stream, in
        the order of their maps: the whole view, then the fovea, then the middle crop. With a
        patch stem the whole view is read at full resolution: its stem does the downsizing."""
        out = [(self.backbone, 0, not self.config.patch)]
        if self.fovea is not None:
            out.append((self.fovea, self.config.fovea, False))
        if self.middle is not None:
            out.append((self.middle, self.config.middle, True))
        return out

    def windows(self, size: int) -> list[tuple[int, int]]:
        """The square each stream reads of an S = ``size`` view: (offset, side) in input pixels."""
        return [((size - side) // 2, side) if side else (0, size) for _, side, _ in self.streams()]

    def view_features(self, views: torch.Tensor | None, mask: torch.Tensor,
                      streams: tuple[torch.Tensor, ...] | None = None
                      ) -> tuple[torch.Tensor, ...]:
        """Each stream's maps of the real views: (B, V, 1, H, W) -> one (B, V, C, h, w) a stream
        (the whole view, then the fovea and the middle crop if any), zeros where padded.

        Only real views go through the backbones, so padding never touches BatchNorm statistics.
        ``streams``, what ``stream_inputs`` makes of the real views (training's augmentation can
        perturb them there, where they are small: ``augment.augment_streams``), replaces
        ``views``.
        """
        return self._view_maps(views, mask, streams)[0]

    def _view_maps(self, views: torch.Tensor | None, mask: torch.Tensor,
                   streams: tuple[torch.Tensor, ...] | None = None, taps: Taps = ()
                   ) -> tuple[tuple[torch.Tensor, ...], list[torch.Tensor]]:
        """``view_features``, and the whole-view stream's maps at ``taps`` (``tapped``): one
        (B, V, C g g) a tap, zeros where padded."""
        B, V = mask.shape
        dense = bool(mask.all())  # no padding: reshapes instead of a gather and a scatter
        if streams is None:
            streams = self.stream_inputs(views.flatten(0, 1) if dense else views[mask])
        # The pseudo-colouring is a per-pixel function of the gray value, so colouring the
        # crop equals cropping the coloured view, and only the resize order changes the
        # model: with resize_first it colours the resized view, never the full-resolution one.
        feats, tapped = [], []
        for k, ((net, _, _), t) in enumerate(zip(self.streams(), streams)):
            t = self.color(t) if self.config.resize_first else t
            if k == 0 and taps:
                f, tapped = tapped_forward(net, t, taps)
            else:
                f = net(t)
            feats.append(f)  # (N, C, h, w)
        if dense:
            return (tuple(f.unflatten(0, (B, V)) for f in feats),
                    [t.unflatten(0, (B, V)) for t in tapped])
        out = []
        for f in feats + tapped:
            full = f.new_zeros((B, V) + f.shape[1:])
            full[mask] = f
            out.append(full)
        return tuple(out[:len(feats)]), out[len(feats):]  # (B, V, C, h, w) each; taps

    def stream_inputs(self, x: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """What each stream reads of the views x (N, 1, H, W): its window (``windows``), resized
        to ``context_size`` where the stream is; gray in [0, 1] with ``resize_first``, else
        pseudo-coloured (and with coordinate planes if ``coords``)."""
        if not self.config.resize_first:
            x = self.color(x)  # (N, 3 or 1, H, W), normalised
            if self.config.coords:
                x = coordinate_planes(x)  # (N, +2, H, W)
        size, out = self.config.context_size, []
        for (_, _, resized), (o, side) in zip(self.streams(), self.windows(x.shape[-1])):
            t = x[..., o:o + side, o:o + side]
            if resized and size and size != side:
                t = F.interpolate(t, size=(size, size), mode="bilinear", antialias=True,
                                  align_corners=False)
            out.append(t)
        return tuple(out)

    def stream_windows(self, size: int) -> list[tuple[int, int, int]]:
        """(offset, side, read side) a stream: the square it reads of an S = ``size`` view, and
        the side it is resized to (the side itself where it is not)."""
        c = self.config.context_size
        return [(o, side, c if resized and c else side)
                for (_, _, resized), (o, side) in zip(self.streams(), self.windows(size))]

    def embed_maps(self, maps: tuple[torch.Tensor, ...], mask: torch.Tensor) -> torch.Tensor:
        """Pooled image feature: each stream's maps (B, V, C, h, w) -> (B, E)."""
        return self.head(tuple(self.pool(m, mask) for m in maps))

    def encode(self, views: torch.Tensor | None, mask: torch.Tensor, mirror: bool = False,
               streams: tuple[torch.Tensor, ...] | None = None) -> torch.Tensor:
        """views (B, V, 1, H, W), mask (B, V) -> image feature (B, E).

        ``mirror`` averages the feature with that of the views mirrored left-right (one pass over
        2B scenes). A mirrored view is a view of the scene mirrored in x = 0, which has the same
        w, l, h, e and g and so the same label (§4; training mirrors views for that reason), so
        the average is a free two-member ensemble, and the answer is exactly the same for a view
        set and its mirror image. ``streams``: see ``view_features`` (not with ``mirror``).
        """
        if not mirror:
            return self.embed_maps(self.view_features(views, mask, streams), mask)
        if streams is not None:
            raise ValueError("mirror averaging reads the views, not stream inputs")
        views, mask = with_mirror(views, mask)
        return mirror_mean(self.embed_maps(self.view_features(views, mask), mask))

    def encode_taps(self, views: torch.Tensor, mask: torch.Tensor, taps: Taps,
                    mirror: bool = False) -> tuple[torch.Tensor, list[torch.Tensor]]:
        """``encode`` that also returns, from the same pass, the whole-view stream's maps after
        its ReLUs at ``taps`` ((ReLU index, grid) each), average-pooled to a grid x grid layout:
        one (B, V, C grid grid) a tap, of the views as given (not their mirror images)."""
        if not mirror:
            maps, tapped = self._view_maps(views, mask, taps=taps)
            return self.embed_maps(maps, mask), tapped
        B = views.shape[0]
        views, mask2 = with_mirror(views, mask)
        maps, tapped = self._view_maps(views, mask2, taps=taps)
        return mirror_mean(self.embed_maps(maps, mask2)), [t[:B] for t in tapped]

    def forward(self, views: torch.Tensor | None, mask: torch.Tensor,
                targets: Targets | None = None,
                streams: tuple[torch.Tensor, ...] | None = None
                ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Teacher-forced logits and the loss, or without ``targets`` the pooled feature.

        Args:
            views: (B, V, 1, H, W) float in [0, 1]; mask: (B, V) bool.
            targets: the rows to teacher-force (``Targets``: tokens (R, T), R == B unless
                ``scene_index`` says otherwise; weights; geometry targets).
            streams: the real views' stream inputs in place of ``views`` (``view_features``).
        Returns:
            with targets: logits (R, T-1, V) predicting tokens[:, 1:] and the loss = sum over
            rows of weight x sequence NLL (nats, padding ignored), divided by B: the expected
            NLL per scene; plus aux_weight x the geometry loss and predicate_weight x the
            predicate loss when geometry targets are given, and with ``view_aux_weight`` those
            of every view read alone. Without: the (B, E) pooled feature and None.
        """
        if targets is None:
            return self.embed_maps(self.view_features(views, mask, streams), mask), None
        tokens, scene_index, weights = targets.tokens, targets.scene_index, targets.weights
        dims, dims_known = targets.dims, targets.dims_known
        B = mask.shape[0]
        maps = self.view_features(views, mask, streams)
        img = self.embed_maps(maps, mask)  # (B, E)
        feat = img[scene_index] if scene_index is not None else img  # (R, E)
        logits = self.decoder(feat, tokens[:, :-1])  # (R, T-1, V)
        nll = sequence_nll(logits, tokens[:, 1:])  # (R,)
        if weights is not None:
            nll = nll * weights
        loss = nll.sum() / B
        if dims is not None:
            loss = self.add_aux_losses(loss, img, dims, dims_known)
            if self.config.view_aux_weight > 0:
                # every real view alone, as a 1-view scene: the pool of one view is its map
                single = self.head(tuple(m[mask] for m in maps))  # (N, E)
                of = mask.nonzero()[:, 0]  # the scene of each real view
                loss = self.add_aux_losses(loss, single, dims[of], dims_known[of],
                                           self.config.view_aux_weight)
        return logits, loss

    def add_aux_losses(self, loss: torch.Tensor, feat: torch.Tensor, dims: torch.Tensor,
                       dims_known: torch.Tensor, scale: float = 1.0) -> torch.Tensor:
        """``loss`` plus the auxiliary heads' losses on features (N, E) against geometry targets
        (N, 6) and which are known, each at its weight times ``scale``."""
        if self.geometry is not None:
            loss = loss + (scale * self.config.aux_weight) * geometry_loss(
                self.geometry(feat), dims, dims_known)
        if self.predicates is not None:
            loss = loss + (scale * self.config.predicate_weight) * predicate_loss(
                self.predicates(feat), dims, dims_known)
        return loss


def with_mirror(views: torch.Tensor, mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """B scenes -> 2B: the scenes, then their views mirrored left-right (same masks)."""
    return torch.cat([views, views.flip(-1)]), torch.cat([mask, mask])


def mirror_mean(feat: torch.Tensor) -> torch.Tensor:
    """(2B, E) features of B scenes then of their mirror images -> their mean (B, E)."""
    return 0.5 * (feat[: feat.shape[0] // 2] + feat[feat.shape[0] // 2:])


def sequence_nll(logits: torch.Tensor, targets: torch.Tensor) -> torch.Tensor:
    """Per-row NLL in nats: logits (R, T, V), targets (R, T) with <pad> ignored -> (R,)."""
    R, T, V = logits.shape
    tok = F.cross_entropy(logits.reshape(R * T, V), targets.reshape(R * T),
                          ignore_index=PAD_ID, reduction="none")
    return tok.view(R, T).sum(dim=1)
