"""Decoding: greedy, beam search and sampling over any step function (the LSTM or the Markov model).

Decoders map tensors to token ids; they never see images. A *stepper* holds the conditioning (an
image feature, or nothing for the Markov baseline) and exposes ``start(B) -> state``,
``step(prev (N,), state, t) -> (log-probs (N, V), state)`` and ``reorder(state, index) -> state``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol

import torch

from .vocab import BOS_ID, EOS_ID, MAX_STEPS


class Stepper(Protocol):
    def start(self, B: int) -> Any: ...
    def step(self, prev: torch.Tensor, state: Any, t: int) -> tuple[torch.Tensor, Any]: ...
    def reorder(self, state: Any, index: torch.Tensor) -> Any: ...


@dataclass
class Hypothesis:
    """One decoded sequence: ids end with <eos>; token_logprobs has one entry per id."""

    ids: list[int]
    token_logprobs: list[float] = field(default_factory=list)

    @property
    def logprob(self) -> float:
        return float(sum(self.token_logprobs))


class LSTMStepper:
    """Steps a GraspNet decoder from pooled image features feat (B, E)."""

    def __init__(self, decoder: torch.nn.Module, feat: torch.Tensor) -> None:
        self.decoder, self.feat = decoder, feat

    def start(self, B: int) -> tuple[torch.Tensor, ...]:
        assert B == self.feat.shape[0], "the stepper was built for another batch"
        return self.decoder.seed(self.feat)  # (1, B, Hd) each

    def step(self, prev, state, t):
        return self.decoder.step(prev, state, t)

    def reorder(self, state, index):
        return tuple(s.index_select(1, index) for s in state)


@torch.no_grad()
def greedy(stepper: Stepper, B: int, max_steps: int = MAX_STEPS) -> list[Hypothesis]:
    """The most probable token at every step, for B scenes."""
    return _run(stepper, B, max_steps, pick=lambda logp: logp.argmax(dim=-1))


@torch.no_grad()
def sample(stepper: Stepper, B: int, temperature: float = 1.0,
           generator: torch.Generator | None = None, max_steps: int = MAX_STEPS
           ) -> list[Hypothesis]:
    """Ancestral sampling from softmax(log-probs / temperature); reported log-probs are at T = 1."""
    if temperature <= 0:
        raise ValueError(f"temperature must be > 0, got {temperature}")

    def pick(logp: torch.Tensor) -> torch.Tensor:
        probs = torch.softmax(logp / temperature, dim=-1)  # (B, V)
        return torch.multinomial(probs, 1, generator=generator).squeeze(1)

    return _run(stepper, B, max_steps, pick)


def _run(stepper: Stepper, B: int, max_steps: int, pick) -> list[Hypothesis]:
    """Left-to-right decoding with one choice per step; finished rows keep emitting nothing."""
    state = stepper.start(B)
    prev = torch.full((B,), BOS_ID, dtype=torch.long)
    hyps = [Hypothesis([]) for _ in range(B)]
    done = torch.zeros(B, dtype=torch.bool)
    for t in range(max_steps):
        logp, state = stepper.step(prev, state, t)  # (B, V)
        tok = pick(logp)  # (B,)
        lp = logp.gather(1, tok[:, None]).squeeze(1)  # (B,)
        for b in (~done).nonzero().flatten().tolist():
            hyps[b].ids.append(int(tok[b]))
            hyps[b].token_logprobs.append(float(lp[b]))
        done |= tok == EOS_ID
        if bool(done.all()):
            break
        prev = tok
    return hyps


@torch.no_grad()
def beam_search(stepper: Stepper, B: int, beam: int = 3, n_best: int | None = None,
                max_steps: int = MAX_STEPS) -> list[list[Hypothesis]]:
    """Width-``beam`` search; per scene, the n_best finished sequences by total log-prob.

    The greedy sequence is added to the candidates, so the best sequence never scores below greedy
    (plain beam search can prune the greedy prefix and end lower).
    """
    if beam < 1:
        raise ValueError(f"beam width must be >= 1, got {beam}")
    n_best = n_best or beam
    finished = _beam(stepper, B, beam, n_best, max_steps)
    for b, g in enumerate(greedy(stepper, B, max_steps)):
        if g.ids and g.ids[-1] == EOS_ID and all(h.ids != g.ids for h in finished[b]):
            finished[b].append(g)
    return [sorted(f, key=lambda h: -h.logprob)[:n_best] for f in finished]


@torch.no_grad()
def _beam(stepper: Stepper, B: int, k: int, n_best: int, max_steps: int) -> list[list[Hypothesis]]:
    """Batched beam search; returns every finished hypothesis per scene."""
    state = stepper.start(B)
    prev = torch.full((B,), BOS_ID, dtype=torch.long)
    scores = torch.zeros(B, 1)  # (B, K) alive beam scores, K = 1 at the start
    seqs = torch.zeros(B, 1, 0, dtype=torch.long)  # (B, K, t)
    lps = torch.zeros(B, 1, 0)  # (B, K, t) per-token log-probs
    finished: list[list[Hypothesis]] = [[] for _ in range(B)]
    for t in range(max_steps):
        logp, state = stepper.step(prev, state, t)  # (B*K, V)
        K, V = scores.shape[1], logp.shape[-1]
        logp = logp.view(B, K, V)
        cand = scores.unsqueeze(-1) + logp  # (B, K, V)
        for b, j in torch.isfinite(cand[:, :, EOS_ID]).nonzero().tolist():
            finished[b].append(Hypothesis(seqs[b, j].tolist() + [EOS_ID],
                                          lps[b, j].tolist() + [float(logp[b, j, EOS_ID])]))
        cand[:, :, EOS_ID] = float("-inf")
        top, idx = cand.view(B, K * V).topk(min(k, K * V), dim=1)  # (B, k)
        src, tok = idx // V, idx % V  # (B, k) source beam and new token
        if not bool(torch.isfinite(top).any()) or _settled(finished, top, n_best):
            break
        flat = (torch.arange(B).unsqueeze(1) * K + src).flatten()  # (B*k,)
        state = stepper.reorder(state, flat)
        step_lp = logp.gather(1, src.unsqueeze(-1).expand(-1, -1, V)).gather(2, tok.unsqueeze(-1))
        seqs = torch.cat([seqs.gather(1, src.unsqueeze(-1).expand(-1, -1, seqs.shape[2])),
                          tok.unsqueeze(-1)], dim=2)
        lps = torch.cat([lps.gather(1, src.unsqueeze(-1).expand(-1, -1, lps.shape[2])),
                         step_lp], dim=2)
        scores, prev = top, tok.flatten()
    return finished


def _settled(finished: list[list[Hypothesis]], alive: torch.Tensor, n_best: int) -> bool:
    """True when no alive beam can still enter any scene's n-best (log-probs only fall)."""
    for b, f in enumerate(finished):
        if len(f) < n_best:
            return False
        kth = sorted((h.logprob for h in f), reverse=True)[n_best - 1]
        if float(alive[b].max()) > kth:
            return False
    return True
