"""The image-blind baseline: a smoothed n-gram model over tokens, decoded like the LSTM."""

from __future__ import annotations

from collections.abc import Sequence

import torch

from .vocab import BOS_ID, DEFAULT_VOCAB, EOS_ID, MAX_STEPS, constrain, encode


class MarkovModel:
    """p(token | previous order-1 tokens, step) with add-alpha smoothing over allowed tokens.

    Counts may be fractional: scenes with a known valid distribution add each valid sequence with
    its p, the same targets the LSTM is trained on. At each step the smoothed counts are masked by
    the shared decoding constraints and renormalised, so every step's probabilities sum to 1.
    """

    def __init__(self, order: int = 3, alpha: float = 0.1,
                 vocab: Sequence[str] = DEFAULT_VOCAB) -> None:
        if order < 2:
            raise ValueError(f"order must be >= 2 (a bigram at least), got {order}")
        self.order, self.alpha, self.vocab = order, float(alpha), tuple(vocab)
        V = len(self.vocab)
        self.counts = torch.zeros((V,) * order, dtype=torch.float64)  # (ctx..., next)

    def fit(self, targets: Sequence[Sequence[tuple[Sequence[str], float]]]) -> "MarkovModel":
        """Add counts from per-scene targets: [[(tokens, weight), ...], ...]."""
        n = self.order - 1
        for seqs in targets:
            for tokens, w in seqs:
                ids = [BOS_ID] * (n - 1) + encode(tokens, self.vocab)
                for i in range(n, len(ids)):
                    self.counts[tuple(ids[i - n:i + 1])] += w
        return self

    def log_probs(self, history: torch.Tensor, t: int) -> torch.Tensor:
        """history (N, order-1) ids -> log-probs (N, V) of output step t."""
        c = self.counts[tuple(history.T)]  # (N, V)
        logits = torch.log(c + self.alpha).float()
        return torch.log_softmax(constrain(logits, step=t), dim=-1)

    def sequence_logprob(self, tokens: Sequence[str]) -> float:
        """log p(tokens, <eos>)."""
        ids = encode(tokens, self.vocab)
        hist = torch.tensor([[BOS_ID] * (self.order - 1)])
        total = 0.0
        for t, nxt in enumerate(ids[1:]):
            total += float(self.log_probs(hist, t)[0, nxt])
            hist = torch.cat([hist[:, 1:], torch.tensor([[nxt]])], dim=1)
        return total

    def stepper(self) -> "MarkovStepper":
        return MarkovStepper(self)

    def to_dict(self) -> dict:
        nz = self.counts.nonzero().tolist()
        return {"kind": "markov", "order": self.order, "alpha": self.alpha,
                "vocab": list(self.vocab),
                "counts": [[*ix, float(self.counts[tuple(ix)])] for ix in nz]}

    @classmethod
    def from_dict(cls, d: dict) -> "MarkovModel":
        if d.get("kind") != "markov":
            raise ValueError("not a Markov model file")
        m = cls(int(d["order"]), float(d["alpha"]), d["vocab"])
        for *ix, c in d["counts"]:
            m.counts[tuple(int(i) for i in ix)] = c
        return m


class MarkovStepper:
    """Decoder stepper: the state is the last order-1 ids, (N, order-1)."""

    def __init__(self, model: MarkovModel) -> None:
        self.model = model

    def start(self, B: int) -> torch.Tensor:
        return torch.full((B, self.model.order - 1), BOS_ID, dtype=torch.long)

    def step(self, prev: torch.Tensor, state: torch.Tensor, t: int):
        # prev is the last emitted token; the state already ends with it except at t = 0 (<bos>).
        hist = state if t == 0 else torch.cat([state[:, 1:], prev[:, None]], dim=1)
        return self.model.log_probs(hist, t), hist

    def reorder(self, state: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
        return state.index_select(0, index)


def total_mass(model: MarkovModel) -> float:
    """Sum of p over every sequence the model can emit (1 up to rounding): dynamic programming."""
    V = len(model.vocab)
    frontier = {tuple([BOS_ID] * (model.order - 1)): 1.0}
    done = 0.0
    for t in range(MAX_STEPS):
        nxt: dict[tuple, float] = {}
        for hist, p in frontier.items():
            probs = model.log_probs(torch.tensor([hist]), t).exp()[0].double()
            for tok in range(V):
                q = p * float(probs[tok])
                if q == 0.0:
                    continue
                if tok == EOS_ID:
                    done += q
                else:
                    key = hist[1:] + (tok,)
                    nxt[key] = nxt.get(key, 0.0) + q
        frontier = nxt
    return done
