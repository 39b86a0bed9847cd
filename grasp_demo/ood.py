"""Knowing when an input is unlike the training world: an out-of-distribution score.

The score is the Mahalanobis distance of the pooled image feature (``GraspNet.encode`` with
mirror averaging, as ``Predictor.predict`` computes it) to the mean and covariance of the
features of scenes drawn like the model's training recipe. The covariance is shrunk towards a
scaled identity by the Ledoit-Wolf rule, so that directions the training features hardly vary
in do not blow up the distance. The score is calibrated on separate held-out scenes drawn from
the same world (like the training recipe's validation set): the threshold is a fixed quantile of
their scores, and any score is also reported as its percentile among them.

The statistics are a plain, JSON-safe ``OODStats`` stored in the checkpoint under ``"ood"``
(``python -m grasp_demo calibrate-ood`` writes them; ``train`` does at its end). Why this score
and not the first decoding step's energy or max-probability: docs/ood.md (AUROC on each kind of
shifted input).
"""

from __future__ import annotations

import bisect
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
import torch

FORMAT = "grasp_demo.ood/1"
METHOD = "mahalanobis"
FIT_SEED = 60001          # the scenes the statistics are fitted on (no other set uses it)
CALIB_SEED = 60002        # the held-out scenes the threshold is read from
DEFAULT_N_FIT = 3000
DEFAULT_N_CALIB = 1000
DEFAULT_QUANTILE = 0.99   # share of held-out in-distribution scenes below the threshold
BATCH = 64                # scenes per encoding pass (memory only; results do not depend on it)

# data_recipe keys -> generated_scene_set keywords (defaults where a recipe lacks one)
_RECIPE_KEYS = {"families": None, "jitter": False, "n_views": 6}
_TRAIN_ONLY_KEYS = {"balanced": False, "margins": False, "near": 0.0, "near_band": 0.3,
                    "near_strategies": None, "hard_appearance_share": 0.0}


class OODError(ValueError):
    """Statistics that cannot be fitted or read (too few scenes, a malformed stored entry)."""


@dataclass(frozen=True)
class Unusual:
    """One input's verdict: its score, its percentile among held-out in-distribution scenes
    (0..100), the calibrated threshold, and whether the score lies above it."""

    score: float
    percentile: float
    threshold: float
    unusual: bool

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class OODStats:
    """Mean and precision (inverse shrunk covariance) of training features, and calibration.

    ``calib`` holds the held-out scenes' scores, sorted; ``threshold`` is their ``quantile``.
    """

    mean: list[float]                 # (E,)
    precision: list[list[float]]      # (E, E)
    shrinkage: float                  # Ledoit-Wolf weight of the scaled identity, 0..1
    calib: list[float]                # sorted held-out scores
    quantile: float
    threshold: float
    method: str = METHOD
    info: dict = field(default_factory=dict)  # n_fit, n_calib, seeds, recipe used
    _cache: Any = field(default=None, init=False, repr=False, compare=False)

    @property
    def dim(self) -> int:
        return len(self.mean)

    def _tensors(self) -> tuple[torch.Tensor, torch.Tensor]:
        if self._cache is None:
            self._cache = (torch.tensor(self.mean, dtype=torch.float64),
                           torch.tensor(self.precision, dtype=torch.float64))
        return self._cache

    def score(self, feat: torch.Tensor) -> torch.Tensor:
        """Mahalanobis distance of features (B, E) -> (B,) float32 (higher: more unusual)."""
        if feat.ndim != 2 or feat.shape[1] != self.dim:
            raise OODError(f"features must be (B, {self.dim}), got {tuple(feat.shape)}")
        mean, prec = self._tensors()
        d = feat.detach().to(torch.float64).cpu() - mean  # (B, E)
        return ((d @ prec) * d).sum(dim=1).clamp(min=0).sqrt().float()

    def percentile(self, score: float) -> float:
        """Share (in %) of the held-out in-distribution scores at or below ``score``."""
        return 100.0 * bisect.bisect_right(self.calib, float(score)) / len(self.calib)

    def judge(self, score: float) -> Unusual:
        """The verdict for one score."""
        s = float(score)
        return Unusual(s, self.percentile(s), self.threshold, s > self.threshold)

    def assess(self, feat: torch.Tensor) -> list[Unusual]:
        """The verdict for each of B features (B, E)."""
        return [self.judge(s) for s in self.score(feat).tolist()]

    def to_dict(self) -> dict:
        return {"format": FORMAT, "method": self.method, "mean": list(self.mean),
                "precision": [list(r) for r in self.precision], "shrinkage": self.shrinkage,
                "calib": list(self.calib), "quantile": self.quantile,
                "threshold": self.threshold, "info": dict(self.info)}

    @classmethod
    def from_dict(cls, d: dict) -> "OODStats":
        if not isinstance(d, dict) or d.get("format") != FORMAT:
            raise OODError(f"not OOD statistics of format {FORMAT}")
        if d.get("method") != METHOD:
            raise OODError(f"unknown OOD method {d.get('method')!r} (this version: {METHOD})")
        try:
            stats = cls(mean=[float(x) for x in d["mean"]],
                        precision=[[float(x) for x in r] for r in d["precision"]],
                        shrinkage=float(d["shrinkage"]), calib=sorted(map(float, d["calib"])),
                        quantile=float(d["quantile"]), threshold=float(d["threshold"]),
                        info=dict(d.get("info", {})))
        except (KeyError, TypeError, ValueError) as exc:
            raise OODError(f"malformed OOD statistics: {exc}") from None
        E = stats.dim
        if not stats.calib or E == 0 or len(stats.precision) != E or any(
                len(r) != E for r in stats.precision):
            raise OODError("malformed OOD statistics: shapes do not agree")
        return stats


# --------------------------------------------------------------------------- fitting


@torch.inference_mode()
def features(model: torch.nn.Module, scenes, mirror: bool = True,
             batch_size: int = BATCH) -> torch.Tensor:
    """Pooled image features (N, E) of a SceneSet, as the Predictor computes them (on the
    model's device; returned on the CPU)."""
    model.eval()
    device = next(model.parameters()).device
    out = []
    for i in range(0, len(scenes), batch_size):
        b = scenes.batch(torch.arange(i, min(i + batch_size, len(scenes))), targets=False)
        feat = model.encode(b.views.to(device), b.mask.to(device), mirror=mirror)  # (B, E)
        out.append(feat.float().cpu())
    return torch.cat(out)


def ledoit_wolf(x: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """Mean (E,), shrunk covariance (E, E) and shrinkage of samples x (N, E): Ledoit & Wolf
    (2004), towards mu * I with mu the mean variance."""
    n, E = x.shape
    mean = x.mean(axis=0)
    xc = x - mean
    s = xc.T @ xc / n  # (E, E) sample covariance
    mu = np.trace(s) / E
    delta = ((s - mu * np.eye(E)) ** 2).sum() / E
    beta = ((xc ** 2).T @ (xc ** 2) / n - s ** 2).sum() / (E * n)
    shrink = 0.0 if delta == 0 else float(min(beta, delta) / delta)
    return mean, shrink * mu * np.eye(E) + (1 - shrink) * s, shrink


def fit_stats(fit_feat: torch.Tensor, calib_feat: torch.Tensor,
              quantile: float = DEFAULT_QUANTILE, info: dict | None = None) -> OODStats:
    """Statistics from training-like features (N, E) and held-out ones (M, E)."""
    if not 0 < quantile < 1:
        raise OODError(f"quantile must be in (0, 1), got {quantile}")
    x = fit_feat.detach().cpu().double().numpy()
    if x.shape[0] < 2 or calib_feat.shape[0] < 1:
        raise OODError(f"need at least 2 fit and 1 calibration scenes, got {x.shape[0]} and "
                       f"{calib_feat.shape[0]}")
    mean, cov, shrink = ledoit_wolf(x)
    prec = np.linalg.pinv(cov, hermitian=True)
    prec = 0.5 * (prec + prec.T)
    stats = OODStats(mean=mean.tolist(), precision=prec.tolist(), shrinkage=shrink, calib=[0.0],
                     quantile=quantile, threshold=0.0, info=dict(info or {}))
    calib = np.sort(stats.score(calib_feat).double().numpy())
    stats.calib = calib.tolist()
    stats.threshold = float(np.quantile(calib, quantile))
    return stats


def fit_ood(model: torch.nn.Module, scenes, calib_scenes, quantile: float = DEFAULT_QUANTILE,
            info: dict | None = None) -> OODStats:
    """Fit the statistics on ``scenes`` (drawn like the training data) and calibrate them on
    ``calib_scenes`` (held-out scenes of the same world); both SceneSets."""
    return fit_stats(features(model, scenes), features(model, calib_scenes), quantile,
                     {"n_fit": len(scenes), "n_calib": len(calib_scenes), "mirror": True,
                      **(info or {})})


def recipe_sets(recipe: dict) -> tuple[dict, dict]:
    """generated_scene_set keywords for the fit scenes (the training recipe as it was drawn)
    and for the calibration scenes (the same world drawn plainly, as the validation and test
    sets are: margins applied, no balancing or near redraws). ``recipe`` is a checkpoint's
    data_recipe; keys it lacks take the generator's defaults."""
    base = {k: recipe.get(k, v) for k, v in _RECIPE_KEYS.items()}
    if recipe.get("families"):
        base["families"] = tuple(recipe["families"])
    fit = {**base, **{("hard_share" if k == "hard_appearance_share" else k): recipe.get(k, v)
                      for k, v in _TRAIN_ONLY_KEYS.items()}}
    if fit["near_strategies"] is not None:
        fit["near_strategies"] = tuple(fit["near_strategies"])
    return fit, {**base, "margins": True}


def fit_from_recipe(model: torch.nn.Module, recipe: dict, *, n_fit: int = DEFAULT_N_FIT,
                    n_calib: int = DEFAULT_N_CALIB, quantile: float = DEFAULT_QUANTILE,
                    workers: int = 2, progress: bool = False) -> OODStats:
    """Draw the fit (seed FIT_SEED) and calibration (seed CALIB_SEED) scenes for a checkpoint's
    data_recipe and fit. Deterministic: the same model and arguments give the same statistics."""
    from .data.scenes import generated_scene_set

    if n_fit < 2 or n_calib < 1:
        raise OODError(f"need n_fit >= 2 and n_calib >= 1, got {n_fit} and {n_calib}")
    size = model.config.image_size
    fit_kw, calib_kw = recipe_sets(recipe)
    fit_set = generated_scene_set(n_fit, FIT_SEED, size=size, workers=workers,
                                  progress=progress, **fit_kw)
    calib_set = generated_scene_set(n_calib, CALIB_SEED, size=size, workers=workers,
                                    progress=progress, **calib_kw)
    info = {"fit_seed": FIT_SEED, "calib_seed": CALIB_SEED,
            "fit_recipe": {k: list(v) if isinstance(v, tuple) else v for k, v in fit_kw.items()},
            "calib_recipe": {k: list(v) if isinstance(v, tuple) else v
                             for k, v in calib_kw.items()}}
    return fit_ood(model, fit_set, calib_set, quantile, info)
