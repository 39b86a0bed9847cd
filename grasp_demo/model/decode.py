"""Decoding: greedy, beam search and sampling over any step function (the LSTM or the Markov model).

Decoders map tensors to token ids; they never see images. A *stepper* holds the conditioning (an
image feature, or nothing for the Markov baseline) and exposes ``start(B) -> state``,
``step(prev (N,), state, t) -> (log-probs (N, V), state)`` and ``reorder(state, index) -> state``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
import torch

from .vocab import BOS_ID, EOS_ID, MAX_STEPS, allowed_mask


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


@dataclass(frozen=True)
class CellTables:
    """A decoder's weights laid out for ``LSTMCellStepper``; made once per (eval-mode) decoder."""

    gates_in: torch.Tensor   # (V, 4 Hd): embedding x W_ih^T + both biases, one row per token
    w_ih_t: torch.Tensor     # (E, 4 Hd)
    bias: torch.Tensor       # (4 Hd,)  b_ih + b_hh
    w_hh_t: torch.Tensor     # (Hd, 4 Hd)
    w_out_t: torch.Tensor    # (Hd, V)
    b_out: torch.Tensor      # (V,)
    banned: torch.Tensor     # (MAX_STEPS, V) bool: constrain()'s mask, inverted, per output step

    @classmethod
    @torch.no_grad()
    def of(cls, decoder: torch.nn.Module) -> "CellTables":
        lstm = decoder.lstm
        if lstm.num_layers != 1 or lstm.bidirectional or lstm.proj_size:
            raise ValueError("the cell stepper steps a one-layer, one-way LSTM without projection")
        bias = (lstm.bias_ih_l0 + lstm.bias_hh_l0).detach().clone()
        w_ih_t = lstm.weight_ih_l0.detach().t().contiguous()
        V = decoder.out.out_features
        return cls(gates_in=torch.addmm(bias, decoder.embed.weight.detach(), w_ih_t),
                   w_ih_t=w_ih_t, bias=bias, w_hh_t=lstm.weight_hh_l0.detach().t().contiguous(),
                   w_out_t=decoder.out.weight.detach().t().contiguous(),
                   b_out=decoder.out.bias.detach().clone(),
                   banned=~allowed_mask(MAX_STEPS, V))


class LSTMCellStepper:
    """``LSTMStepper``'s log-probs (to float rounding) for an eval-mode decoder, one cell a step.

    nn.LSTM called for a single step costs ~180 us on CPU (oneDNN sets up its primitive every
    call) for ~0.4 MFLOP of work; written out as a cell, with the input half of the gates read
    from a per-token table (``CellTables``), a step is one (N, Hd) x (Hd, 4 Hd) product and a few
    pointwise ops. The state is (h, c[, m]), each (N, Hd) (the merge term m as in ``seed``).
    """

    def __init__(self, decoder: torch.nn.Module, feat: torch.Tensor,
                 tables: CellTables | None = None) -> None:
        if decoder.training:
            raise ValueError("the cell stepper is for inference: put the decoder in eval mode")
        self.decoder, self.feat = decoder, feat
        self.tables = tables if tables is not None else CellTables.of(decoder)

    @staticmethod
    def _cell(gates: torch.Tensor, c: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """nn.LSTM's update from the summed gates (N, 4 Hd), in its order i, f, g, o."""
        i, f, g, o = gates.chunk(4, dim=1)
        c = torch.sigmoid(f) * c + torch.sigmoid(i) * torch.tanh(g)
        return torch.sigmoid(o) * torch.tanh(c), c

    def start(self, B: int) -> tuple[torch.Tensor, ...]:
        assert B == self.feat.shape[0], "the stepper was built for another batch"
        d, feat = self.decoder, self.feat
        if d.seed_mode == "state":
            state = tuple(s[0] for s in d.seed(feat)[:2])
        else:  # the image is the LSTM's first input, from a zero state (so no W_hh term)
            state = self._cell(torch.addmm(self.tables.bias, feat, self.tables.w_ih_t),
                               feat.new_zeros(B, self.tables.w_hh_t.shape[0]))
        return (*state, d.merge(feat)) if d.merge is not None else state

    def step(self, prev, state, t):
        h, c = self._cell(torch.addmm(self.tables.gates_in.index_select(0, prev), state[0],
                                      self.tables.w_hh_t),
                          state[1])
        out = h + state[2] if len(state) == 3 else h  # (N, Hd)
        logits = torch.addmm(self.tables.b_out, out, self.tables.w_out_t)  # (N, V)
        logits.masked_fill_(self.tables.banned[min(t, MAX_STEPS - 1)], float("-inf"))
        return torch.log_softmax(logits, dim=-1), (h, c, *state[2:])

    def reorder(self, state, index):
        return tuple(s.index_select(0, index) for s in state)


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
    (plain beam search can prune the greedy prefix and end lower). Its rows are stepped in the
    same calls as the beams', so the greedy pass costs no step calls of its own.
    """
    if beam < 1:
        raise ValueError(f"beam width must be >= 1, got {beam}")
    n_best = n_best or beam
    finished, greedy_hyps = _search(stepper, B, beam, n_best, max_steps, with_greedy=True)
    for b, g in enumerate(greedy_hyps):
        if g.ids and g.ids[-1] == EOS_ID and all(h.ids != g.ids for h in finished[b]):
            finished[b].append(g)
    return [sorted(f, key=lambda h: -h.logprob)[:n_best] for f in finished]


@torch.no_grad()
def _beam(stepper: Stepper, B: int, k: int, n_best: int, max_steps: int) -> list[list[Hypothesis]]:
    """Plain batched beam search; returns every finished hypothesis per scene."""
    return _search(stepper, B, k, n_best, max_steps, with_greedy=False)[0]


def _search(stepper: Stepper, B: int, k: int, n_best: int, max_steps: int, with_greedy: bool
            ) -> tuple[list[list[Hypothesis]], list[Hypothesis]]:
    """Batched beam search, and with ``with_greedy`` greedy decoding of the same B scenes.

    The rows stepped together are the alive beams (B*K, scene-major), then one greedy row per
    scene while any greedy row is unfinished; each part leaves the batch when it is done.
    Returns every finished beam hypothesis per scene, and the greedy hypotheses (or []).
    The stepper's log-probs stay tensors; the choices among them are made in NumPy on the same
    values (a dozen tiny arrays a step, where each torch call costs microseconds of dispatch).
    """
    state = stepper.start(B)
    G = B if with_greedy else 0
    if G:  # the greedy rows start from the same state as each scene's first beam
        state = stepper.reorder(state, torch.arange(B).repeat(2))
    prev = torch.full((B + G,), BOS_ID, dtype=torch.long)
    scores = np.zeros((B, 1), dtype=np.float32)  # (B, K) alive beam scores, K = 1 at the start
    seqs = np.zeros((B, 1, 0), dtype=np.int64)  # (B, K, t)
    lps = np.zeros((B, 1, 0), dtype=np.float32)  # (B, K, t) per-token log-probs
    finished: list[list[Hypothesis]] = [[] for _ in range(B)]
    greedy_hyps = [Hypothesis([]) for _ in range(G)]
    greedy_done = np.zeros(G, dtype=bool)
    beam_on = True
    for t in range(max_steps):
        logp_t, state = stepper.step(prev, state, t)  # (B*K [+ G], V)
        logp = logp_t.detach().cpu().numpy()
        n_beam = scores.size if beam_on else 0
        index, nxt = [], []
        if G:
            tok = _greedy_step(logp[n_beam:], greedy_hyps, greedy_done)  # (G,)
            G = 0 if greedy_done.all() else G
        if beam_on:
            beam_on, flat, tok_b, scores, seqs, lps = _beam_step(
                logp[:n_beam], scores, seqs, lps, finished, k, n_best)
            if beam_on:
                index.append(flat)
                nxt.append(tok_b)
        if G:
            index.append(n_beam + np.arange(G))
            nxt.append(tok)
        if not index:
            break
        state = stepper.reorder(state, torch.from_numpy(np.concatenate(index)).to(logp_t.device))
        prev = torch.from_numpy(np.concatenate(nxt)).to(logp_t.device)
    return finished, greedy_hyps


def _greedy_step(logp: np.ndarray, hyps: list[Hypothesis], done: np.ndarray) -> np.ndarray:
    """Greedy's choice for its rows logp (G, V); records it for the unfinished ones (in place)."""
    tok = logp.argmax(axis=-1)  # (G,): the first of equal maxima, as torch.argmax
    lp = logp[np.arange(len(tok)), tok]  # (G,)
    for b in np.flatnonzero(~done).tolist():
        hyps[b].ids.append(int(tok[b]))
        hyps[b].token_logprobs.append(float(lp[b]))
    done |= tok == EOS_ID
    return tok


def _beam_step(logp: np.ndarray, scores: np.ndarray, seqs: np.ndarray, lps: np.ndarray,
               finished: list[list[Hypothesis]], k: int, n_best: int):
    """One beam step from the beams' log-probs (B*K, V): finished hypotheses go to ``finished``.

    Returns (still on, the rows to continue from (B*k,), their new tokens (B*k,), scores, seqs,
    lps); when the search is over, only the first item means anything.
    """
    B, K = scores.shape
    V = logp.shape[-1]
    logp = logp.reshape(B, K, V)
    cand = scores[:, :, None] + logp  # (B, K, V)
    for b, j in zip(*np.nonzero(np.isfinite(cand[:, :, EOS_ID]))):
        finished[b].append(Hypothesis(seqs[b, j].tolist() + [EOS_ID],
                                      lps[b, j].tolist() + [float(logp[b, j, EOS_ID])]))
    cand[:, :, EOS_ID] = -np.inf
    flat_c = cand.reshape(B, K * V)
    top_t, idx_t = torch.from_numpy(flat_c).topk(min(k, K * V), dim=1)  # torch's order of ties
    top, idx = top_t.numpy(), idx_t.numpy()  # (B, k), best first
    src, tok = idx // V, idx % V  # (B, k) source beam and new token
    if not np.isfinite(top).any() or _settled(finished, top, n_best):
        return False, None, None, scores, seqs, lps
    rows = np.arange(B)[:, None]
    flat = (rows * K + src).ravel()  # (B*k,)
    seqs = np.concatenate([seqs[rows, src], tok[:, :, None]], axis=2)
    lps = np.concatenate([lps[rows, src], logp[rows, src, tok][:, :, None]], axis=2)
    return True, flat, tok.ravel(), top, seqs, lps


def _settled(finished: list[list[Hypothesis]], alive: np.ndarray, n_best: int) -> bool:
    """True when no alive beam can still enter any scene's n-best (log-probs only fall)."""
    for b, f in enumerate(finished):
        if len(f) < n_best:
            return False
        kth = sorted((h.logprob for h in f), reverse=True)[n_best - 1]
        if float(alive[b].max()) > kth:
            return False
    return True
