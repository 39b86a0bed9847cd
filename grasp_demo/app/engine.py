"""The model as the app uses it: one loaded version, swapped under a lock on promotion.

A thin adapter over the model engineer's :class:`grasp_demo.inference.Predictor` (which loads the
checkpoint once and does the preprocessing, beam search, pseudo-colouring, baseline and Grad-CAM,
and whose :class:`grasp_demo.inference.Prediction` carries the answer to the page and the API):
it adds the version number, a lock (autograd through one module is not re-entrant across
threads) and the square model-input views the saliency is drawn on.
"""

from __future__ import annotations

import threading
from pathlib import Path

import numpy as np
import torch

from ..checkpoint import Checkpoint, load_checkpoint
from ..inference import Prediction, Predictor, to_gray_square
from ..model.markov import MarkovModel

MAX_BEAM = 8

# Older checkpoints store torch.__version__, a TorchVersion (a str subclass) that
# torch.load(weights_only=True) refuses; allow-listing that one harmless class reads them too.
torch.serialization.add_safe_globals([torch.torch_version.TorchVersion])


def markov_for(ckpt: Checkpoint) -> MarkovModel | None:
    """The checkpoint's own baseline, else ``markov.json`` beside the weights file, else None."""
    m = ckpt.markov()
    if m is not None:
        return m
    beside = Path(ckpt.path or ".").with_name("markov.json")
    if beside.is_file():
        from ..training.evaluate import load_markov
        return load_markov(beside)
    return None


def limits(beam: int, n_best: int) -> tuple[int, int]:
    """Beam width within 1..MAX_BEAM and at most beam + 1 answers (the greedy one joins in)."""
    beam = int(min(max(1, beam), MAX_BEAM))
    return beam, int(min(max(1, n_best), beam + 1))


class Engine:
    """One loaded model version; ``predict`` and ``explain`` are safe to call from many threads."""

    def __init__(self, path: str | Path, version: int | None = None) -> None:
        self.path = Path(path)
        self.version = version
        self.ckpt = load_checkpoint(self.path)
        self.predictor = Predictor(self.ckpt, version=version)
        self.predictor.markov = markov_for(self.ckpt)
        self.size = int(self.ckpt.config.image_size)
        self._lock = threading.Lock()

    @property
    def markov(self) -> MarkovModel | None:
        return self.predictor.markov

    def inputs(self, grays: list[np.ndarray]) -> list[np.ndarray]:
        """The views as the model sees them: (S, S) uint8, centre-cropped and resized."""
        return [to_gray_square(g, self.size)[0] for g in grays]

    def predict(self, grays: list[np.ndarray], beam: int = 3, n_best: int = 3) -> Prediction:
        """Beam search's n_best sequences and the baseline's answer (pictures: ``colorize``)."""
        beam, n_best = limits(beam, n_best)
        with self._lock:
            return self.predictor.predict(grays, beam=beam, n_best=n_best)

    def predict_many(self, view_sets: list[list[np.ndarray]], beam: int = 3, n_best: int = 3
                     ) -> list[Prediction]:
        """``predict`` for several scenes in one encoder pass and one beam search (the HTTP API
        batches concurrent requests so); the same answers up to float rounding."""
        beam, n_best = limits(beam, n_best)
        with self._lock:
            return self.predictor.predict_many(view_sets, beam=beam, n_best=n_best)

    def colorize(self, grays: list[np.ndarray]) -> list[np.ndarray]:
        """The input stage's output per view, (S, S, 3) uint8 RGB (what the backbone sees)."""
        with self._lock:
            x, _ = self.predictor.prepare(grays)
            return self.predictor.colorize(x)

    def explain(self, grays: list[np.ndarray], tokens: list[str],
                token_index: int | None = None) -> tuple[list[np.ndarray], np.ndarray]:
        """Grad-CAM maps in [0, 1] (one per view, on the model's square input) and shares (V,).

        ``token_index`` None explains the whole sequence; 0.. a single token (len = <eos>).
        """
        with self._lock:  # on the square inputs, so the maps line up with what the model saw
            e = self.predictor.explain(self.inputs(grays), tokens=list(tokens),
                                       token_index=token_index)
        return list(e.heat), np.asarray(e.share, dtype=np.float64)

    def view_effects(self, grays: list[np.ndarray], tokens: list[str],
                     token_index: int | None = None) -> np.ndarray | None:
        """(V,) drop in log p of one token (or, None, of the whole sequence) when each view is
        left out (``model.leave_out``); None for a single view."""
        from ..model.leave_out import token_logprobs, view_effects
        from ..model.vocab import encode
        with self._lock:
            x, _ = self.predictor.prepare(grays)
            ids = torch.tensor(encode(list(tokens), self.predictor.vocab))
            lp = token_logprobs(self.predictor.model, x, ids, mirror=self.predictor.mirror)
        eff = view_effects(lp, token_index)
        return None if eff is None else eff.numpy().astype(np.float64)
