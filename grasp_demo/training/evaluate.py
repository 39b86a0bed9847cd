"""The spec's §5 metrics of a model or of the Markov baseline: what training validates with and
what ``python -m grasp_demo evaluate`` and ``compare`` report."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import NamedTuple

import torch

from ..metrics import compute_metrics
from ..model.batch import SceneSet
from ..model.decode import LSTMStepper, beam_search, greedy
from ..model.net import sequence_nll
from ..model.vocab import decode

JSON_KEYS = ("n", "valid_rate", "canonical_rate", "edit_distance", "nll", "final_accuracy",
             "model", "weights")


class EvaluationError(ValueError):
    """A dataset that cannot be scored (no valid sets) or a bad option."""


def _decode_best(stepper, B: int, beam: int) -> list:
    if beam <= 1:
        return greedy(stepper, B)
    return [h[0] for h in beam_search(stepper, B, beam=beam, n_best=1)]


class ScenePredictions(NamedTuple):
    preds: list[list[str]]  # the best sequence of each scene (primitive tokens)
    nlls: list[float]       # NLL (nats) of each labelled scene's drawn label
    probs: list[float]      # p(best sequence, <eos> | views) of each scene


@torch.no_grad()
def predict_scenes(model: torch.nn.Module, scenes: SceneSet, *, beam: int = 1,
                   batch_size: int = 64, device: str | torch.device = "cpu",
                   mirror: bool = False) -> ScenePredictions:
    """Best sequence per scene, its probability, and the NLL of each labelled scene's label.

    ``mirror`` decodes from the feature averaged with the mirrored views' (``GraspNet.encode``).
    """
    net = getattr(model, "module", model)
    was_training = net.training
    net.eval()
    preds, nlls, probs = [], [], []
    for start in range(0, len(scenes), batch_size):
        idx = torch.arange(start, min(start + batch_size, len(scenes)))
        b = scenes.batch(idx, targets=False)
        feat = net.encode(b.views.to(device), b.mask.to(device), mirror=mirror)  # (B, E)
        hyps = _decode_best(LSTMStepper(net.decoder, feat), len(idx), beam)
        preds += [decode(h.ids, scenes.vocab) for h in hyps]
        probs += [math.exp(h.logprob) for h in hyps]
        have = [i for i in idx.tolist() if scenes.labels[i] is not None]
        if have:
            lb = scenes.label_batch(torch.tensor(have))
            t = lb.targets
            rows = torch.tensor([i - start for i in have])[t.scene_index]
            logits = net.decoder(feat[rows.to(device)], t.tokens[:, :-1].to(device))
            nlls += sequence_nll(logits, t.tokens[:, 1:].to(device)).cpu().tolist()
    net.train(was_training)
    return ScenePredictions(preds, nlls, probs)


def _metrics(valids: list[dict | None], preds: list[list[str]], nlls: list[float]) -> dict:
    if any(v is None for v in valids):
        raise EvaluationError("§5 metrics need each scene's valid set; this dataset lacks some")
    return compute_metrics(preds, valids, nlls or None)


def evaluate(model: torch.nn.Module, scenes: SceneSet, *, beam: int = 1, batch_size: int = 64,
             device: str | torch.device = "cpu", mirror: bool = False, rank: int = 0,
             world: int = 1) -> dict:
    """§5 metrics of a GraspNet on a scene set: {"n", "valid_rate", ..., "nll", ...}.

    With ``world`` > 1 (the processes of a ``torchrun``, every one calling this) each rank
    decodes every ``world``-th scene from ``rank`` on, the ranks' answers are gathered
    (``torch.distributed``), and every rank returns the metrics of the whole set.
    """
    if world == 1:
        preds, nlls, _ = predict_scenes(model, scenes, beam=beam, batch_size=batch_size,
                                        device=device, mirror=mirror)
        return _metrics(scenes.valids, preds, nlls)
    import torch.distributed as dist
    mine = list(range(rank, len(scenes), world))
    p = predict_scenes(model, scenes.subset(mine), beam=beam, batch_size=batch_size,
                       device=device, mirror=mirror)
    parts: list = [None] * world
    dist.all_gather_object(parts, (mine, p.preds, p.nlls))
    preds: list = [None] * len(scenes)
    nll_of: dict[int, float] = {}
    for index, their_preds, their_nlls in parts:
        for i, pred in zip(index, their_preds):
            preds[i] = pred
        nll_of.update(zip([i for i in index if scenes.labels[i] is not None], their_nlls))
    return _metrics(scenes.valids, preds, [nll_of[i] for i in sorted(nll_of)])


def evaluate_markov(markov, labels: list[list[str] | None], valids: list[dict | None], *,
                    beam: int = 1) -> dict:
    """§5 metrics of the image-blind Markov baseline (the same answer for every scene)."""
    hyp = _decode_best(markov.stepper(), 1, beam)[0]
    pred = decode(hyp.ids, markov.vocab)
    nlls = [-markov.sequence_logprob(lab) for lab in labels if lab is not None]
    return _metrics(valids, [pred] * len(valids), nlls)


def load_markov(path: str | Path):
    """A Markov baseline from its JSON file, or from the checkpoint that embeds it."""
    from ..checkpoint import read_checkpoint
    from ..model.markov import MarkovModel

    path = Path(path)
    if path.suffix == ".json":
        try:
            return MarkovModel.from_dict(json.loads(path.read_text()))
        except (OSError, ValueError, KeyError) as exc:
            raise EvaluationError(f"{path}: cannot read a Markov model: {exc}") from exc
    ckpt = read_checkpoint(path)
    if not ckpt.get("markov"):
        raise EvaluationError(f"{path}: this checkpoint holds no Markov baseline")
    return MarkovModel.from_dict(ckpt["markov"])
