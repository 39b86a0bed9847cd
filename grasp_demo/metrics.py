"""§5 of the spec: valid rate, canonical rate, edit distance, NLL and final-primitive accuracy."""

from __future__ import annotations

import math
from collections.abc import Sequence


def levenshtein(a: Sequence[str], b: Sequence[str]) -> int:
    """Token-level edit distance (insert, delete, substitute all cost 1)."""
    prev = list(range(len(b) + 1))
    for i, ta in enumerate(a, 1):
        cur = [i]
        for j, tb in enumerate(b, 1):
            cur.append(min(prev[j] + 1, cur[j - 1] + 1, prev[j - 1] + (ta != tb)))
        prev = cur
    return prev[-1]


def normalised_edit(pred: Sequence[str], valid: dict[str, float]) -> float:
    """Least distance from pred to any valid sequence, divided by the longer of the two lengths."""
    best = math.inf
    for key in valid:
        ref = key.split()
        longest = max(len(pred), len(ref)) or 1
        best = min(best, levenshtein(pred, ref) / longest)
    return best


def answered_right(preds: Sequence[Sequence[str]], valids: Sequence[dict[str, float]]
                   ) -> list[bool]:
    """Whether each predicted sequence is in its scene's valid set."""
    return [" ".join(p) in v for p, v in zip(preds, valids)]


def paired_counts(right_a: Sequence[bool], right_b: Sequence[bool]) -> dict:
    """Two models' answers on the same scenes: how many only A got right, how many only B, and
    the exact two-sided sign test's p of that split (McNemar's exact test: the scenes both got
    right, or both wrong, say nothing about which model is better)."""
    if len(right_a) != len(right_b):
        raise ValueError(f"{len(right_a)} answers against {len(right_b)}: not the same scenes")
    only_a = sum(bool(a) and not b for a, b in zip(right_a, right_b))
    only_b = sum(bool(b) and not a for a, b in zip(right_a, right_b))
    n = only_a + only_b
    tail = sum(math.comb(n, k) for k in range(min(only_a, only_b) + 1))
    return {"only_a": only_a, "only_b": only_b,
            "sign_p": min(1.0, 2 * tail / 2 ** n) if n else 1.0}


def canonical_key(valid: dict[str, float]) -> str:
    """The canonical sequence: greatest p; ties go to the first listed (manifests keep §1 order)."""
    return max(valid, key=lambda k: (valid[k], -list(valid).index(k)))


def compute_metrics(preds: Sequence[Sequence[str]], valids: Sequence[dict[str, float]],
                    nlls: Sequence[float] | None = None) -> dict[str, float]:
    """All §5 metrics for one predicted sequence per scene.

    Args:
        preds: predicted primitive tokens per scene (no special tokens).
        valids: each scene's valid set, {"tok tok": p}, in §1 order (as the manifest writes it).
        nlls: per-scene negative log-likelihood (nats) of the drawn label, or None.
    Returns:
        {"n", "valid_rate", "canonical_rate", "edit_distance", "nll", "final_accuracy"}; nll is
        NaN when not given.
    """
    if len(preds) != len(valids):
        raise ValueError(f"{len(preds)} predictions for {len(valids)} scenes")
    n = len(preds)
    if n == 0:
        raise ValueError("no scenes to score")
    keys = [" ".join(p) for p in preds]
    valid = sum(answered_right(preds, valids))
    canon = sum(k == canonical_key(v) for k, v in zip(keys, valids))
    edit = sum(normalised_edit(list(p), v) for p, v in zip(preds, valids))
    final = sum(bool(p) and p[-1] in {k.split()[-1] for k in v} for p, v in zip(preds, valids))
    return {
        "n": n,
        "valid_rate": valid / n,
        "canonical_rate": canon / n,
        "edit_distance": edit / n,
        "nll": (sum(nlls) / len(nlls)) if nlls else float("nan"),
        "final_accuracy": final / n,
    }


def strategy_breakdown(preds: Sequence[Sequence[str]], valids: Sequence[dict[str, float]],
                       top: int = 8) -> dict:
    """Where a model errs: valid rate by canonical strategy, and the commonest wrong answers.

    Returns {"by_strategy": {canonical strategy: {"n", "valid_rate"}}, "confusions":
    [[canonical strategy, predicted strategy, count], ...]} with at most ``top`` confusions,
    commonest first; a predicted sequence that is no strategy of §1 is named "other".
    """
    from collections import Counter

    from .spec import strategy_name

    if len(preds) != len(valids):
        raise ValueError(f"{len(preds)} predictions for {len(valids)} scenes")
    total, right, wrong = Counter(), Counter(), Counter()
    for p, v, ok in zip(preds, valids, answered_right(preds, valids)):
        c = strategy_name(canonical_key(v).split()) or "other"
        total[c] += 1
        if ok:
            right[c] += 1
        else:
            wrong[(c, strategy_name(p) or "other")] += 1
    return {"by_strategy": {c: {"n": total[c], "valid_rate": right[c] / total[c]}
                            for c in sorted(total)},
            "confusions": [[c, q, k] for (c, q), k in wrong.most_common(top)]}


FILL_BINS = (0.4, 0.6, 0.8)  # the edges of the footprint-fill bins: < 0.4, 0.4-0.6, 0.6-0.8, >= 0.8


def fill_breakdown(preds: Sequence[Sequence[str]], valids: Sequence[dict[str, float]],
                   fills: Sequence[float], edges: Sequence[float] = FILL_BINS) -> dict:
    """Valid rate by footprint fill (projected area / (w * l)): {"by_fill": [[lo, hi, n,
    valid_rate], ...]}, one row a bin (lo 0 and hi 1 at the ends; valid_rate None when empty)."""
    if not len(preds) == len(valids) == len(fills):
        raise ValueError(f"{len(preds)} predictions, {len(valids)} scenes, {len(fills)} fills")
    bounds = [0.0, *edges, 1.0]
    ok = answered_right(preds, valids)
    rows = []
    for k, (lo, hi) in enumerate(zip(bounds, bounds[1:])):
        last = k == len(bounds) - 2
        inside = [r for r, f in zip(ok, fills) if lo <= f < hi or (last and f >= hi)]
        rows.append([lo, hi, len(inside), sum(inside) / len(inside) if inside else None])
    return {"by_fill": rows}


def calibration(preds: Sequence[Sequence[str]], probs: Sequence[float],
                valids: Sequence[dict[str, float]], bins: int = 10,
                thresholds: Sequence[float] = (0.5, 0.7, 0.9)) -> dict:
    """How far the probability of each answer tells whether it is valid.

    ``probs`` are the model's p(sequence, <eos> | views) of the answers given. A scene with
    several valid strategies shares its probability among them, so a right answer there can have
    p well below 1: the table reads "answers given with p in this range were valid this often".

    Returns {"calibration": {"bins": [[lo, hi, n, mean_p, valid_rate], ...] for the non-empty of
    ``bins`` equal ranges of p, "ece": the n-weighted mean |valid_rate - mean_p| over them,
    "coverage": [[t, share of scenes with p >= t, their valid rate or None], ...]}}.
    """
    if not len(preds) == len(probs) == len(valids):
        raise ValueError(f"{len(preds)} predictions, {len(probs)} probabilities and "
                         f"{len(valids)} scenes")
    if not preds:
        raise ValueError("no scenes to score")
    if bins < 1:
        raise ValueError(f"bins must be at least 1, got {bins}")
    right = answered_right(preds, valids)
    n = len(preds)
    members: dict[int, list[int]] = {}
    for i, p in enumerate(probs):  # p = 1 goes to the last bin
        members.setdefault(min(int(p * bins), bins - 1), []).append(i)
    table, ece = [], 0.0
    for k, inside in sorted(members.items()):
        mean_p = sum(probs[i] for i in inside) / len(inside)
        rate = sum(right[i] for i in inside) / len(inside)
        table.append([k / bins, (k + 1) / bins, len(inside), mean_p, rate])
        ece += len(inside) / n * abs(rate - mean_p)
    coverage = []
    for t in thresholds:
        above = [i for i, p in enumerate(probs) if p >= t]
        coverage.append([t, len(above) / n,
                         sum(right[i] for i in above) / len(above) if above else None])
    return {"calibration": {"bins": table, "ece": ece, "coverage": coverage}}
