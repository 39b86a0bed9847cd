"""What the app and the predict command call: a model loaded once, predictions and explanations.

Views may be uint8 arrays (gray, RGB or RGBA), float arrays in [0, 1], PIL images or anything PIL
can convert; they are turned to 8-bit gray, centre-cropped to a square and resized to the model's
input size, exactly as datasets are read.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from PIL import Image

from .checkpoint import DEFAULT_WEIGHTS, Checkpoint, load_checkpoint
from .model.batch import to_input
from .model.decode import Hypothesis, LSTMStepper, beam_search
from .model.explain import grad_cam
from .model.vocab import decode, encode
from .spec import strategy_name


class InputError(ValueError):
    """Views the model cannot take (none, too many, unreadable); the message says why."""


@dataclass
class Answer:
    """One answer: tokens, its strategy's name (None if not one of §1's), probabilities."""

    tokens: list[str]
    strategy: str | None
    prob: float                  # p(tokens, <eos> | views)
    token_probs: list[float]     # one per token, then the <eos> probability last

    def to_dict(self) -> dict:
        return {"tokens": self.tokens, "strategy": self.strategy, "prob": self.prob,
                "token_probs": self.token_probs}


@dataclass
class Prediction:
    """The n-best answers, the Markov baseline's answer, the pseudo-coloured views and timing."""

    sequences: list[Answer]
    markov: Answer | None
    colored_views: list[np.ndarray]          # (S, S, 3) uint8 each: what the backbone sees
    timing_ms: dict[str, float] = field(default_factory=dict)

    def to_dict(self) -> dict:
        return {"sequences": [s.to_dict() for s in self.sequences],
                "markov": self.markov.to_dict() if self.markov else None,
                "timing_ms": self.timing_ms}


@dataclass
class ViewExplanation:
    """Per view: heat maps in [0, 1] at each view's own size, and its share of the pooled features."""

    tokens: list[str]
    token_index: int | None
    heat: list[np.ndarray]       # (H_v, W_v) float32 each
    share: list[float]           # sums to 1
    timing_ms: float = 0.0


def _to_pil(view: Any) -> Image.Image:
    if isinstance(view, Image.Image):
        return view
    if isinstance(view, (str, os.PathLike)):
        with Image.open(view) as im:
            im.load()
            return im.copy()
    a = np.asarray(view)
    if a.dtype != np.uint8:
        if np.issubdtype(a.dtype, np.floating) and a.size and a.max() <= 1.0:
            a = a * 255.0
        a = np.clip(np.rint(a), 0, 255).astype(np.uint8)
    if a.ndim == 3 and a.shape[2] == 1:
        a = a[:, :, 0]
    try:
        return Image.fromarray(a)
    except (TypeError, ValueError) as exc:
        raise InputError(f"cannot read a view of shape {a.shape}: {exc}") from exc


def to_gray_square(view: Any, size: int) -> tuple[np.ndarray, tuple[int, int]]:
    """Any view -> ((size, size) uint8 gray, original (H, W)); centre-cropped like the datasets."""
    from .data.dataset_io import square_resize, to_gray

    gray = to_gray(_to_pil(view))
    return square_resize(gray, size), gray.shape


def _heat_to_view(heat: torch.Tensor, hw: tuple[int, int]) -> np.ndarray:
    """(S, S) map of the centre square -> (H, W) map of the whole view (zero outside the crop)."""
    h, w = hw
    side = min(h, w)
    top, left = (h - side) // 2, (w - side) // 2
    sq = F.interpolate(heat[None, None], size=(side, side), mode="bilinear", align_corners=False)
    out = np.zeros((h, w), dtype=np.float32)
    out[top:top + side, left:left + side] = sq[0, 0].clamp(0, 1).numpy()
    return out


class Predictor:
    """A checkpoint loaded once; ``predict`` and ``explain`` for one object's views.

    ``mirror`` (default on) encodes the views together with their mirror images and averages the
    two features (``GraspNet.encode``): the same answer for a view set and its mirror image, and
    on the test sets a few errors fewer (docs/model.md). ``explain`` explains that same model.
    """

    def __init__(self, weights: str | os.PathLike | Checkpoint = DEFAULT_WEIGHTS,
                 markov: str | os.PathLike | None = None, mirror: bool = True) -> None:
        self.mirror = mirror
        self.ckpt = weights if isinstance(weights, Checkpoint) else load_checkpoint(weights)
        self.model = self.ckpt.model.eval()
        self.size = self.ckpt.config.image_size
        self.vocab = self.ckpt.vocab
        self.markov = self.ckpt.markov()
        if markov is not None:
            from .evaluate import load_markov
            self.markov = load_markov(Path(markov))

    def prepare(self, views: list[Any]) -> tuple[torch.Tensor, list[tuple[int, int]]]:
        """Views -> ((1, V, 1, S, S) float input, original sizes)."""
        if not 1 <= len(views) <= self.ckpt.config.max_views:
            raise InputError(f"give 1 to {self.ckpt.config.max_views} views, got {len(views)}")
        grays, sizes = zip(*(to_gray_square(v, self.size) for v in views))
        x = to_input(torch.from_numpy(np.stack(grays))[None])  # (1, V, 1, S, S)
        return x, list(sizes)

    def _answer(self, h: Hypothesis, vocab) -> Answer:
        tokens = decode(h.ids, vocab)
        return Answer(tokens, strategy_name(tokens), float(np.exp(h.logprob)),
                         [float(np.exp(lp)) for lp in h.token_logprobs])

    @torch.inference_mode()
    def predict(self, views: list[Any], beam: int = 3, n_best: int = 3) -> Prediction:
        """The n_best sequences by probability (beam search of width ``beam``; 1 = greedy)."""
        t0 = time.perf_counter()
        x, _ = self.prepare(views)
        t1 = time.perf_counter()
        mask = torch.ones(x.shape[:2], dtype=torch.bool)
        feat = self.model.encode(x, mask, mirror=self.mirror)  # (1, E)
        hyps = beam_search(LSTMStepper(self.model.decoder, feat), 1, beam=beam, n_best=n_best)[0]
        t2 = time.perf_counter()
        markov = None
        if self.markov is not None:
            mh = beam_search(self.markov.stepper(), 1, beam=beam, n_best=1)[0][0]
            markov = self._answer(mh, self.markov.vocab)
        colored = self.colorize(x)
        t3 = time.perf_counter()
        return Prediction([self._answer(h, self.vocab) for h in hyps], markov, colored,
                          {"preprocess": 1e3 * (t1 - t0), "model": 1e3 * (t2 - t1),
                           "total": 1e3 * (t3 - t0)})

    @torch.inference_mode()
    def colorize(self, x: torch.Tensor) -> list[np.ndarray]:
        """(1, V, 1, S, S) -> the input stage's output per view as (S, S, 3) uint8 RGB.

        Each channel's curve is stretched to 0..255 over the 256 gray levels for display.
        """
        stage = self.model.color
        levels = torch.linspace(0, 1, 256).view(256, 1)
        curve = stage.curve(levels)  # (256, C)
        lo, hi = curve.min(dim=0).values, curve.max(dim=0).values
        lut = ((curve - lo) / (hi - lo).clamp(min=1e-6) * 255).round().clamp(0, 255)
        lut = lut.to(torch.uint8).expand(-1, 3) if lut.shape[1] == 1 else lut.to(torch.uint8)
        idx = (x[0, :, 0] * 255).round().long()  # (V, S, S)
        return [lut[idx[v]].numpy() for v in range(idx.shape[0])]

    def explain(self, views: list[Any], tokens: list[str] | None = None,
                token_index: int | None = None) -> ViewExplanation:
        """Grad-CAM per view for ``tokens`` (default: the best beam-3 answer) or one of its tokens.

        ``token_index`` 0..len(tokens)-1 picks a primitive, len(tokens) the <eos> decision.
        """
        t0 = time.perf_counter()
        x, sizes = self.prepare(views)
        if tokens is None:
            with torch.inference_mode():
                feat = self.model.encode(x, torch.ones(x.shape[:2], dtype=torch.bool),
                                         mirror=self.mirror)
                best = beam_search(LSTMStepper(self.model.decoder, feat), 1, beam=3, n_best=1)
            tokens = decode(best[0][0].ids, self.vocab)
        if token_index is not None and not 0 <= token_index <= len(tokens):
            raise InputError(f"token_index must be from 0 to {len(tokens)}, got {token_index}")
        try:
            ids = torch.tensor(encode(tokens, self.vocab))
        except ValueError as exc:
            raise InputError(str(exc)) from None
        e = grad_cam(self.model, x, ids, token_index, mirror=self.mirror)
        heat = [_heat_to_view(e.heat[v], sizes[v]) for v in range(len(sizes))]
        return ViewExplanation(list(tokens), token_index, heat, e.share.tolist(),
                               1e3 * (time.perf_counter() - t0))
