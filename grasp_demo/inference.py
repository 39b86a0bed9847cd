"""What the app and the predict command call: a model loaded once, predictions and explanations.

Views may be uint8 arrays (gray, RGB or RGBA), float arrays in [0, 1], PIL images or anything PIL
can convert; they are turned to 8-bit gray, centre-cropped to a square and resized to the model's
input size, exactly as datasets are read.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from PIL import Image

from .checkpoint import DEFAULT_WEIGHTS, Checkpoint, load_checkpoint
from .model.batch import to_input
from .model.decode import CellTables, Hypothesis, LSTMCellStepper, beam_search
from .model.explain import grad_cam
from .model.frozen import for_inference
from .model.vocab import decode, encode
from .ood import Unusual
from .spec import strategy_name


class InputError(ValueError):
    """Views the model cannot take (none, too many, unreadable); the message says why."""


@dataclass(frozen=True)
class Answer:
    """One answer: tokens, its strategy's name (None if not one of §1's), probabilities."""

    tokens: list[str]
    strategy: str | None
    prob: float                  # p(tokens, <eos> | views)
    token_probs: list[float]     # one per token, then the <eos> probability last

    def to_dict(self) -> dict:
        return {"tokens": self.tokens, "strategy": self.strategy, "prob": self.prob,
                "token_probs": self.token_probs}


@dataclass(frozen=True)
class Prediction:
    """The n-best answers, the Markov baseline's answer, timing and the pseudo-coloured views.

    ``ood`` says how unlike the training world the views are (``grasp_demo.ood``), None when
    the checkpoint holds no OOD statistics; ``version`` is the number the app gave the model
    that answered (``Predictor(version=...)``; None outside the app). ``colored_views``
    ((S, S, 3) uint8 each: what the backbone sees) is drawn on first use: a robot asking for an
    answer does not pay for pictures.
    """

    sequences: list[Answer]
    markov: Answer | None
    timing_ms: dict[str, float] = field(default_factory=dict)
    ood: Unusual | None = None
    version: int | None = None
    inputs: torch.Tensor | None = field(default=None, repr=False,  # (1, V, 1, S, S) model input
                                        compare=False)
    colorize: Callable[[torch.Tensor], list[np.ndarray]] | None = field(default=None, repr=False,
                                                                        compare=False)

    @property
    def best(self) -> Answer:
        return self.sequences[0]

    @property
    def ms(self) -> float:
        """The model's time for this answer (preprocessing and decoding), milliseconds."""
        return float(self.timing_ms.get("total", 0.0))

    @cached_property
    def colored_views(self) -> list[np.ndarray]:
        if self.inputs is None or self.colorize is None:
            return []
        return self.colorize(self.inputs)

    def to_dict(self) -> dict:
        """Plain data; ``unusual`` is None and ``ood`` None when there are no OOD statistics."""
        return {"sequences": [s.to_dict() for s in self.sequences],
                "markov": self.markov.to_dict() if self.markov else None,
                "unusual": self.ood.unusual if self.ood else None,
                "ood": ood_dict(self.ood), "timing_ms": self.timing_ms}


def ood_dict(verdict: Unusual | None) -> dict | None:
    """An OOD verdict as plain data: score, percentile and threshold (None: no statistics)."""
    if verdict is None:
        return None
    return {"score": verdict.score, "percentile": verdict.percentile,
            "threshold": verdict.threshold}


@dataclass
class ViewExplanation:
    """Per view: heat maps in [0, 1] at the view's own size, and its share of the pooled
    features."""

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
    """Any view -> ((size, size) uint8 gray, original (H, W)); centre-cropped like the datasets.
    A (size, size) uint8 array (the API's and the app's decoded views) is already that."""
    from .data.dataset_io import square_resize, to_gray

    if isinstance(view, np.ndarray) and view.dtype == np.uint8 and view.shape == (size, size):
        return view, view.shape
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
    ``version`` (the app's number for this model) is carried on every Prediction.
    """

    def __init__(self, weights: str | os.PathLike | Checkpoint = DEFAULT_WEIGHTS,
                 markov: str | os.PathLike | None = None, mirror: bool = True,
                 version: int | None = None) -> None:
        self.mirror = mirror
        self.version = version
        self.ckpt = weights if isinstance(weights, Checkpoint) else load_checkpoint(weights)
        self.model = self.ckpt.model.eval()
        self.size = self.ckpt.config.image_size
        self.vocab = self.ckpt.vocab
        self.markov = self.ckpt.markov()
        self.ood = self.ckpt.ood  # OODStats or None; read (and checked) once
        if markov is not None:
            from .training.evaluate import load_markov
            self.markov = load_markov(Path(markov))
        # Made once: the model is fixed for the Predictor's life (a new version = a new Predictor)
        self.net = for_inference(self.model)  # predict's copy; explain differentiates the model
        self._cell = CellTables.of(self.model.decoder)
        self._lut = self._color_table()
        self._markov_answers: dict[int, tuple[Any, Answer]] = {}  # beam -> (model, its answer)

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

    def _decode(self, x: torch.Tensor, mask: torch.Tensor, beam: int, n_best: int
                ) -> tuple[list[list[Hypothesis]], list[Unusual | None]]:
        """(B, V, 1, S, S) views and their (B, V) mask -> the n-best hypotheses per scene and
        each scene's OOD verdict, both from one encoder pass."""
        if self.ood is None:
            feat = self.net.encode(x, mask, mirror=self.mirror)  # (B, E), one pass with mirrors
        else:  # the same pass, also keeping the maps the OOD score reads
            feat, taps = self.net.encode_taps(x, mask, self.ood.taps, mirror=self.mirror)
        stepper = LSTMCellStepper(self.net.decoder, feat, self._cell)
        hyps = beam_search(stepper, x.shape[0], beam=beam, n_best=n_best)
        return hyps, self.ood.assess(taps, mask) if self.ood else [None] * x.shape[0]

    def _markov_answer(self, beam: int) -> Answer | None:
        """The image-blind baseline's answer: the same for every view set, so decoded once."""
        if self.markov is None:
            return None
        model, answer = self._markov_answers.get(beam, (None, None))
        if model is not self.markov:  # first call, or the baseline was replaced
            mh = beam_search(self.markov.stepper(), 1, beam=beam, n_best=1)[0][0]
            answer = self._answer(mh, self.markov.vocab)
            self._markov_answers[beam] = (self.markov, answer)
        return Answer(list(answer.tokens), answer.strategy, answer.prob, list(answer.token_probs))

    @torch.inference_mode()
    def predict(self, views: list[Any], beam: int = 3, n_best: int = 3) -> Prediction:
        """The n_best sequences by probability (beam search of width ``beam``; 1 = greedy)."""
        t0 = time.perf_counter()
        x, _ = self.prepare(views)
        t1 = time.perf_counter()
        hyps, ood = self._decode(x, torch.ones(x.shape[:2], dtype=torch.bool), beam, n_best)
        t2 = time.perf_counter()
        answers = [self._answer(h, self.vocab) for h in hyps[0]]
        markov = self._markov_answer(beam)
        t3 = time.perf_counter()
        return Prediction(answers, markov, {"preprocess": 1e3 * (t1 - t0),
                                            "model": 1e3 * (t2 - t1), "total": 1e3 * (t3 - t0)},
                          ood=ood[0], version=self.version, inputs=x, colorize=self.colorize)

    @torch.inference_mode()
    def predict_many(self, view_sets: list[list[Any]], beam: int = 3, n_best: int = 3
                     ) -> list[Prediction]:
        """``predict`` for several scenes in one encoder pass and one beam search (padded views
        masked out); the answers equal ``predict``'s scene by scene up to float rounding."""
        t0 = time.perf_counter()
        inputs = [self.prepare(v)[0] for v in view_sets]  # (1, V_i, 1, S, S) each
        B, V = len(inputs), max(x.shape[1] for x in inputs)
        x = inputs[0].new_zeros(B, V, *inputs[0].shape[2:])
        mask = torch.zeros(B, V, dtype=torch.bool)
        for b, xi in enumerate(inputs):
            x[b, :xi.shape[1]], mask[b, :xi.shape[1]] = xi[0], True
        t1 = time.perf_counter()
        hyps, ood = self._decode(x, mask, beam, n_best)
        t2 = time.perf_counter()
        answers = [([self._answer(h, self.vocab) for h in hs], self._markov_answer(beam))
                   for hs in hyps]
        timing = {"preprocess": 1e3 * (t1 - t0) / B, "model": 1e3 * (t2 - t1) / B,
                  "total": 1e3 * (time.perf_counter() - t0) / B}
        return [Prediction(seqs, markov, dict(timing), ood=verdict, version=self.version,
                           inputs=xi, colorize=self.colorize)
                for xi, (seqs, markov), verdict in zip(inputs, answers, ood)]

    @torch.no_grad()
    def _color_table(self) -> torch.Tensor:
        """(256, 3) uint8: the input stage's curve per gray level, each channel stretched to
        0..255 over the 256 levels for display."""
        levels = torch.linspace(0, 1, 256).view(256, 1)
        curve = self.model.color.curve(levels)  # (256, C)
        lo, hi = curve.min(dim=0).values, curve.max(dim=0).values
        lut = ((curve - lo) / (hi - lo).clamp(min=1e-6) * 255).round().clamp(0, 255)
        return lut.to(torch.uint8).expand(-1, 3) if lut.shape[1] == 1 else lut.to(torch.uint8)

    @torch.inference_mode()
    def colorize(self, x: torch.Tensor) -> list[np.ndarray]:
        """(1, V, 1, S, S) -> the input stage's output per view as (S, S, 3) uint8 RGB."""
        idx = (x[0, :, 0] * 255).round().long()  # (V, S, S)
        return [self._lut[idx[v]].numpy() for v in range(idx.shape[0])]

    def explain(self, views: list[Any], tokens: list[str] | None = None,
                token_index: int | None = None) -> ViewExplanation:
        """Grad-CAM per view for ``tokens`` (default: the best beam-3 answer) or one of its tokens.

        ``token_index`` 0..len(tokens)-1 picks a primitive, len(tokens) the <eos> decision.
        """
        t0 = time.perf_counter()
        x, sizes = self.prepare(views)
        if tokens is None:
            with torch.inference_mode():
                best, _ = self._decode(x, torch.ones(x.shape[:2], dtype=torch.bool), 3, 1)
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
