"""The model as the app uses it: loaded once per version, swapped under a lock on promotion.

A thin adapter over the model package's public pieces (``load_checkpoint``, ``beam_search``,
``grad_cam``, the Markov baseline): views in as 8-bit gray arrays, plain Python data out.
"""

from __future__ import annotations

import json
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from ..checkpoint import Checkpoint, load_checkpoint
from ..model.batch import to_input, to_uint8_views
from ..model.decode import LSTMStepper, beam_search
from ..model.explain import grad_cam
from ..model.markov import MarkovModel
from ..model.vocab import EOS_ID, decode, encode
from .images import common_size

MAX_BEAM = 8

# save_checkpoint stores torch.__version__, a TorchVersion (a str subclass) that
# torch.load(weights_only=True) refuses by default; allow-listing that one harmless class lets
# checkpoints written by this torch be read (reported to the checkpoint's owner).
torch.serialization.add_safe_globals([torch.torch_version.TorchVersion])


@dataclass
class Alternative:
    """One decoded sequence: its tokens, each token's probability and the sequence's."""

    tokens: list[str]
    token_probs: list[float]  # one per token, then the probability of stopping (<eos>)
    prob: float


@dataclass
class Prediction:
    """What one predict call returns."""

    alternatives: list[Alternative]
    pseudo: np.ndarray              # (V, S, S, 3) uint8: the pseudo-colouring layer's output
    markov: Alternative | None      # the image-blind baseline's answer
    version: int | None
    ms: float                       # model time (decoding), milliseconds
    inputs: np.ndarray = field(repr=False, default=None)  # (V, S, S) uint8 as the model saw them

    @property
    def best(self) -> Alternative:
        return self.alternatives[0]


def markov_for(ckpt: Checkpoint) -> MarkovModel | None:
    """The checkpoint's own baseline, else ``markov.json`` beside the weights file, else None."""
    m = ckpt.markov()
    if m is not None:
        return m
    beside = Path(ckpt.path or ".").with_name("markov.json")
    if beside.is_file():
        return MarkovModel.from_dict(json.loads(beside.read_text()))
    return None


def _alternative(ids: list[int], logprobs: list[float], vocab) -> Alternative:
    toks = decode(ids, vocab)
    probs = [float(np.exp(lp)) for lp in logprobs]
    return Alternative(tokens=toks, token_probs=probs, prob=float(np.exp(sum(logprobs))))


class Engine:
    """One loaded model version; ``predict`` and ``explain`` are safe to call from many threads."""

    def __init__(self, path: str | Path, version: int | None = None) -> None:
        self.path = Path(path)
        self.version = version
        self.ckpt = load_checkpoint(self.path)
        self.model = self.ckpt.model
        self.vocab = self.ckpt.vocab
        self.size = int(self.ckpt.config.image_size)
        self.markov = markov_for(self.ckpt)
        self._lock = threading.Lock()  # torch modules are not re-entrant for autograd

    def prepare(self, grays: list[np.ndarray]) -> torch.Tensor:
        """Gray views of any sizes -> (V, S, S) uint8 at the model's input size."""
        return to_uint8_views(common_size(grays), self.size)

    @torch.no_grad()
    def _pseudo(self, x: torch.Tensor) -> np.ndarray:
        """The learned gray->3-channel layer's output, scaled jointly over all views to 0..255."""
        rgb = self.model.color(x[0])  # (V, C, S, S)
        if rgb.shape[1] == 1:
            rgb = rgb.expand(-1, 3, -1, -1)
        lo, hi = float(rgb.min()), float(rgb.max())
        rgb = (rgb - lo) / (hi - lo) if hi > lo else rgb * 0
        return (rgb.permute(0, 2, 3, 1).clamp(0, 1) * 255).round().to(torch.uint8).numpy()

    def predict(self, grays: list[np.ndarray], beam: int = 3, n_best: int = 3) -> Prediction:
        """The n_best sequences by beam search, the pseudo-coloured views and the baseline."""
        beam = int(min(max(1, beam), MAX_BEAM))
        n_best = int(min(max(1, n_best), beam + 1))
        u8 = self.prepare(grays)
        x = to_input(u8[None])  # (1, V, 1, S, S)
        mask = torch.ones(1, u8.shape[0], dtype=torch.bool)
        t0 = time.perf_counter()
        with self._lock, torch.no_grad():
            feat = self.model.encode(x, mask)  # (1, E)
            hyps = beam_search(LSTMStepper(self.model.decoder, feat), 1, beam=beam,
                               n_best=n_best)[0]
            pseudo = self._pseudo(x)
        ms = (time.perf_counter() - t0) * 1000
        alts = [_alternative(h.ids, h.token_logprobs, self.vocab) for h in hyps]
        base = None
        if self.markov is not None:
            mh = beam_search(self.markov.stepper(), 1, beam=beam, n_best=1)[0][0]
            base = _alternative(mh.ids, mh.token_logprobs, self.markov.vocab)
        return Prediction(alternatives=alts, pseudo=pseudo, markov=base, version=self.version,
                          ms=ms, inputs=u8.numpy())

    def explain(self, grays: list[np.ndarray], tokens: list[str],
                token_index: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Grad-CAM maps (V, S, S) in [0, 1] and each view's share (V,) of the pooled features.

        ``token_index`` None explains the whole sequence; 0.. a single token (len = <eos>).
        """
        u8 = self.prepare(grays)
        ids = torch.tensor(encode(tokens, self.vocab))
        if ids[-1] != EOS_ID:
            raise ValueError("encoded sequence must end with <eos>")
        with self._lock:
            e = grad_cam(self.model, to_input(u8[None]), ids, token_index)
        return e.heat.numpy(), e.share.numpy()

    def sequence_prob(self, grays: list[np.ndarray], tokens: list[str]) -> float:
        """p(tokens | views) under this model (teacher forcing)."""
        u8 = self.prepare(grays)
        ids = torch.tensor([encode(tokens, self.vocab)])
        mask = torch.ones(1, u8.shape[0], dtype=torch.bool)
        with self._lock, torch.no_grad():
            _, nll = self.model(to_input(u8[None]), mask, ids)
        return float(torch.exp(-nll))
