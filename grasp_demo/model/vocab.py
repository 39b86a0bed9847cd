"""Token ids, label encoding and the decoding constraints shared by every decoder.

Ids are positions in the vocabulary tuple; the default vocabulary is the spec's (§1), specials
first, so ``<pad>`` is 0, ``<bos>`` 1 and ``<eos>`` 2 whatever primitives follow.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

from ..spec import BOS, EOS, MAX_PRIMITIVES, PAD, PRIMITIVES, SPECIAL_TOKENS

DEFAULT_VOCAB: tuple[str, ...] = SPECIAL_TOKENS + PRIMITIVES
PAD_ID, BOS_ID, EOS_ID = (DEFAULT_VOCAB.index(t) for t in (PAD, BOS, EOS))
MAX_STEPS = MAX_PRIMITIVES + 1  # primitives, then <eos>


class VocabError(ValueError):
    """A token that the vocabulary does not hold."""


def encode(tokens: Sequence[str], vocab: Sequence[str] = DEFAULT_VOCAB) -> list[int]:
    """``[<bos>, t1 .. tn, <eos>]`` as ids; raises VocabError for unknown or too many tokens."""
    index = {t: i for i, t in enumerate(vocab)}
    bad = [t for t in tokens if t not in index or t in SPECIAL_TOKENS]
    if bad:
        raise VocabError(f"unknown tokens {bad}; the vocabulary is {list(vocab[3:])}")
    if not 1 <= len(tokens) <= MAX_PRIMITIVES:
        raise VocabError(f"a sequence holds 1..{MAX_PRIMITIVES} primitives, got {len(tokens)}")
    return [BOS_ID] + [index[t] for t in tokens] + [EOS_ID]


def decode(ids: Sequence[int], vocab: Sequence[str] = DEFAULT_VOCAB) -> list[str]:
    """Primitive tokens of an id sequence, stopping at ``<eos>``, skipping ``<bos>``/``<pad>``."""
    out = []
    for i in ids:
        i = int(i)
        if i == EOS_ID:
            break
        if i not in (PAD_ID, BOS_ID):
            out.append(vocab[i])
    return out


def scene_targets(label: Sequence[str] | None, valid: dict[str, float] | None
                  ) -> list[tuple[tuple[str, ...], float]]:
    """The sequences a scene is trained on, with weights summing to 1.

    With the full valid distribution known, every valid sequence weighted by its p (the loss is then
    the expected NLL under p(strategy | scene)); otherwise the one drawn or corrected label.
    """
    if valid:
        total = sum(valid.values())
        return [(tuple(k.split()), p / total) for k, p in valid.items() if p > 0]
    if label:
        return [(tuple(label), 1.0)]
    raise VocabError("a training scene needs a label or a valid set")


def pack_targets(targets: Sequence[Sequence[tuple[Sequence[str], float]]],
                 vocab: Sequence[str] = DEFAULT_VOCAB
                 ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Flatten per-scene targets into padded rows.

    Returns:
        tokens (R, MAX_STEPS + 1) long, ``<bos> ... <eos>`` padded with ``<pad>``;
        scene_index (R,) long, the scene (batch row) each sequence belongs to;
        weights (R,) float, each sequence's weight within its scene.
    """
    rows, index, weights = [], [], []
    for b, seqs in enumerate(targets):
        for tokens, w in seqs:
            ids = encode(tokens, vocab)
            rows.append(ids + [PAD_ID] * (MAX_STEPS + 1 - len(ids)))
            index.append(b)
            weights.append(w)
    return (torch.tensor(rows, dtype=torch.long), torch.tensor(index, dtype=torch.long),
            torch.tensor(weights, dtype=torch.float32))


def allowed_mask(n_steps: int, vocab_size: int, device: torch.device | None = None) -> torch.Tensor:
    """(n_steps, vocab_size) bool: which tokens may be emitted at output step t.

    Never ``<pad>`` or ``<bos>``; no ``<eos>`` before the first primitive; only ``<eos>`` after
    MAX_PRIMITIVES primitives. Training and every decoder use this same mask, so the probabilities a
    decoder reports are the ones the loss was computed under.
    """
    mask = torch.ones(n_steps, vocab_size, dtype=torch.bool, device=device)
    mask[:, PAD_ID] = False
    mask[:, BOS_ID] = False
    mask[0, EOS_ID] = False
    if n_steps > MAX_PRIMITIVES:
        mask[MAX_PRIMITIVES:] = False
        mask[MAX_PRIMITIVES:, EOS_ID] = True
    return mask


def constrain(logits: torch.Tensor, step: int | None = None) -> torch.Tensor:
    """Set disallowed logits to -inf. logits (..., T, V) for all steps, or (..., V) at ``step``."""
    V = logits.shape[-1]
    if step is None:
        mask = allowed_mask(logits.shape[-2], V, logits.device)
    else:
        mask = allowed_mask(step + 1, V, logits.device)[step]
    return logits.masked_fill(~mask, float("-inf"))
