"""Knowing when an input is unlike the training world: an out-of-distribution score.

The score reads the whole-view stream's own intermediate maps, from the encoder pass that makes
the prediction (``GraspNet.encode_taps``), per view, in two parts (multi-layer Mahalanobis in
the style of Lee et al. 2018, with a coarse spatial grid so that layout counts):

- **layout**: each view's map after the backbone's second ReLU, average-pooled to 4 x 4 cells
  (where the table, its edge, the wall and the object lie), square-rooted, and its Mahalanobis
  distance to the mean and covariance of training-like views; the scene's part is the largest
  over its views. It catches what a view of the world never shows (clutter, photographs).
- **consistency**: each view's first-ReLU map averaged over the view (its overall tone per
  channel), square-rooted, minus the mean over the scene's views, and the Mahalanobis distance
  of that deviation under the covariance of such deviations in training-like scenes; the
  largest over the views. All views of one scene show one table, object and light, so views
  taken from different scenes disagree (a single view scores 0).

The pooled feature the decoder reads is no use here: it is a max over views of post-ReLU maps,
which loses the layout (docs/ood.md). Covariances are shrunk towards a scaled identity by the
Ledoit-Wolf rule. Each part is put on a common scale by its median and 99 % quantile on separate
held-out scenes of the same world, (s - q50) / (q99 - q50), and the score is the larger of the
two; the threshold is a fixed quantile of the held-out scenes' scores, and any score is also
reported as its percentile among them.

The statistics (``OODStats``: plain data and tensors) are stored in the checkpoint under "ood"
(``python -m grasp_demo calibrate-ood`` writes them; ``train`` does at its end). Entries of the
first format (the pooled feature's Mahalanobis distance) are refused with a message to re-run
calibrate-ood.
"""

from __future__ import annotations

import bisect
from dataclasses import asdict, dataclass, field

import numpy as np
import torch

FORMAT = "grasp_demo.ood/2"
OLD_FORMATS = ("grasp_demo.ood/1",)
METHOD = "view-mahalanobis"
LAYOUT_TAP = (1, 4)       # (ReLU index, grid): the second ReLU's map, 4 x 4 cells
TONE_TAP = (0, 1)         # the first ReLU's map, averaged over the view
TAPS = (LAYOUT_TAP, TONE_TAP)
PARTS = ("layout", "consistency")
FIT_SEED = 60001          # the scenes the statistics are fitted on (no other set uses it)
CALIB_SEED = 60002        # the held-out scenes the threshold is read from
DEFAULT_N_FIT = 3000
DEFAULT_N_CALIB = 1000
DEFAULT_QUANTILE = 0.99   # share of held-out in-distribution scenes below the threshold
SCALE_QUANTILE = 0.99     # each part's quantile that its scale maps to 1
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
class Gaussian:
    """A mean (D,) and a whitening matrix (D, D): ||(x - mean) @ white|| is the Mahalanobis
    distance under the shrunk covariance."""

    mean: torch.Tensor
    white: torch.Tensor
    shrinkage: float

    @classmethod
    def fit(cls, x: np.ndarray, centred: bool = False) -> "Gaussian":
        mean, cov, shrink = ledoit_wolf(x)
        if centred:  # deviations from a scene mean: their mean is 0 by construction
            mean = np.zeros_like(mean)
        prec = np.linalg.pinv(cov, hermitian=True)
        w, u = np.linalg.eigh(0.5 * (prec + prec.T))
        white = u * np.sqrt(np.clip(w, 0, None))
        return cls(torch.tensor(mean, dtype=torch.float32),
                   torch.tensor(white, dtype=torch.float32), shrink)

    def distance(self, x: torch.Tensor) -> torch.Tensor:
        """(..., D) -> (...,) Mahalanobis distances."""
        return ((x - self.mean) @ self.white).norm(dim=-1)

    def to_dict(self) -> dict:
        return {"mean": self.mean.clone(), "white": self.white.clone(),
                "shrinkage": self.shrinkage}

    @classmethod
    def from_dict(cls, d: dict) -> "Gaussian":
        mean, white = torch.as_tensor(d["mean"]).float(), torch.as_tensor(d["white"]).float()
        if mean.ndim != 1 or white.shape != (mean.shape[0], mean.shape[0]):
            raise OODError("malformed OOD statistics: shapes do not agree")
        return cls(mean, white, float(d["shrinkage"]))


def part_scores(layout: Gaussian, tone: Gaussian, taps: list[torch.Tensor],
                mask: torch.Tensor) -> torch.Tensor:
    """Tapped maps (``TAPS`` order, (B, V, D) each) and the (B, V) mask -> (B, 2) scores of
    the layout and the consistency part."""
    if len(taps) != 2 or any(t.ndim != 3 or t.shape[:2] != mask.shape for t in taps):
        raise OODError(f"need the two tapped maps (B, V, D) of a (B, V) mask {tuple(mask.shape)}")
    lay, ton = (t.detach().float().cpu().clamp(min=0).sqrt() for t in taps)
    if lay.shape[2] != layout.mean.shape[0] or ton.shape[2] != tone.mean.shape[0]:
        raise OODError(f"tapped maps of {lay.shape[2]} and {ton.shape[2]} numbers a view; the "
                       f"statistics are of {layout.mean.shape[0]} and {tone.mean.shape[0]}")
    real = mask.cpu()
    m = real.to(torch.float32).unsqueeze(-1)  # (B, V, 1)
    d_lay = layout.distance(lay).masked_fill(~real, float("-inf")).amax(dim=1)
    centre = (ton * m).sum(dim=1, keepdim=True) / m.sum(dim=1, keepdim=True).clamp(min=1)
    d_ton = tone.distance((ton - centre) * m).masked_fill(~real, float("-inf"))
    return torch.stack([d_lay, d_ton.amax(dim=1)], dim=1)


@dataclass
class OODStats:
    """The two parts' Gaussians, their scales, and the calibration of the combined score.

    ``scale`` holds each part's (median, quantile) on the held-out scenes; ``calib`` the
    held-out scenes' combined scores, sorted; ``threshold`` is their ``quantile``.
    """

    layout: Gaussian
    tone: Gaussian
    scale: list[list[float]]          # [[q50, q99] of layout, [q50, q99] of consistency]
    calib: list[float]                # sorted held-out scores
    quantile: float
    threshold: float
    method: str = METHOD
    info: dict = field(default_factory=dict)  # n_fit, n_calib, seeds, recipe used
    taps: tuple = TAPS

    @property
    def shrinkage(self) -> dict[str, float]:
        return {"layout": self.layout.shrinkage, "consistency": self.tone.shrinkage}

    def parts(self, taps: list[torch.Tensor], mask: torch.Tensor) -> torch.Tensor:
        """(B, 2) raw part scores (layout, consistency) of tapped maps."""
        return part_scores(self.layout, self.tone, taps, mask)

    def combine(self, parts: torch.Tensor) -> torch.Tensor:
        """(B, 2) part scores -> (B,) the larger of the two scaled parts."""
        s = torch.tensor(self.scale, dtype=torch.float32)  # (2, 2)
        return ((parts - s[:, 0]) / (s[:, 1] - s[:, 0]).clamp(min=1e-9)).amax(dim=1)

    def score(self, taps: list[torch.Tensor], mask: torch.Tensor) -> torch.Tensor:
        """Tapped maps of B scenes (``encode_taps(..., self.taps)``) -> (B,) float32 scores
        (higher: more unusual)."""
        return self.combine(self.parts(taps, mask))

    def percentile(self, score: float) -> float:
        """Share (in %) of the held-out in-distribution scores at or below ``score``."""
        return 100.0 * bisect.bisect_right(self.calib, float(score)) / len(self.calib)

    def judge(self, score: float) -> Unusual:
        """The verdict for one score."""
        s = float(score)
        return Unusual(s, self.percentile(s), self.threshold, s > self.threshold)

    def assess(self, taps: list[torch.Tensor], mask: torch.Tensor) -> list[Unusual]:
        """The verdict for each of B scenes' tapped maps."""
        return [self.judge(s) for s in self.score(taps, mask).tolist()]

    def to_dict(self) -> dict:
        return {"format": FORMAT, "method": self.method, "taps": [list(t) for t in self.taps],
                "layout": self.layout.to_dict(), "consistency": self.tone.to_dict(),
                "scale": [list(r) for r in self.scale], "calib": list(self.calib),
                "quantile": self.quantile, "threshold": self.threshold,
                "info": dict(self.info)}

    @classmethod
    def from_dict(cls, d: dict) -> "OODStats":
        if isinstance(d, dict) and d.get("format") in OLD_FORMATS:
            raise OODError(f"OOD statistics of the old format {d['format']} (the pooled "
                           "feature's distance); re-run python -m grasp_demo calibrate-ood")
        if not isinstance(d, dict) or d.get("format") != FORMAT:
            raise OODError(f"not OOD statistics of format {FORMAT}")
        if d.get("method") != METHOD:
            raise OODError(f"unknown OOD method {d.get('method')!r} (this version: {METHOD})")
        try:
            stats = cls(layout=Gaussian.from_dict(d["layout"]),
                        tone=Gaussian.from_dict(d["consistency"]),
                        scale=[[float(x) for x in r] for r in d["scale"]],
                        calib=sorted(map(float, d["calib"])), quantile=float(d["quantile"]),
                        threshold=float(d["threshold"]), info=dict(d.get("info", {})),
                        taps=tuple(tuple(int(x) for x in t) for t in d["taps"]))
        except (KeyError, TypeError, ValueError, RuntimeError) as exc:
            if isinstance(exc, OODError):
                raise
            raise OODError(f"malformed OOD statistics: {exc}") from None
        if not stats.calib or len(stats.scale) != 2 or any(len(r) != 2 for r in stats.scale):
            raise OODError("malformed OOD statistics: shapes do not agree")
        if stats.taps != TAPS:
            raise OODError(f"OOD statistics of taps {stats.taps}; this version reads {TAPS}: "
                           "re-run python -m grasp_demo calibrate-ood")
        return stats


# --------------------------------------------------------------------------- fitting


@dataclass
class Tapped:
    """The tapped maps of a SceneSet (``TAPS`` order, (N, V, D) each) and its (N, V) mask."""

    taps: list[torch.Tensor]
    mask: torch.Tensor

    def __len__(self) -> int:
        return self.mask.shape[0]


@torch.inference_mode()
def tapped_maps(model: torch.nn.Module, scenes, mirror: bool = True,
                batch_size: int = BATCH) -> Tapped:
    """The tapped maps of a SceneSet, from the pass the Predictor makes (``encode_taps``, on
    the model's device; returned on the CPU)."""
    model.eval()
    device = next(model.parameters()).device
    out: list[list[torch.Tensor]] = [[] for _ in TAPS]
    for i in range(0, len(scenes), batch_size):
        b = scenes.batch(torch.arange(i, min(i + batch_size, len(scenes))), targets=False)
        _, taps = model.encode_taps(b.views.to(device), b.mask.to(device), TAPS, mirror=mirror)
        for k, t in enumerate(taps):
            out[k].append(t.float().cpu())
    return Tapped([torch.cat(t) for t in out], scenes.mask.clone())


@torch.inference_mode()
def features(model: torch.nn.Module, scenes, mirror: bool = True,
             batch_size: int = BATCH) -> torch.Tensor:
    """Pooled image features (N, E) of a SceneSet, as the Predictor computes them (the
    decoder's input; the benchmark's first-step scores read them)."""
    model.eval()
    device = next(model.parameters()).device
    out = []
    for i in range(0, len(scenes), batch_size):
        b = scenes.batch(torch.arange(i, min(i + batch_size, len(scenes))), targets=False)
        out.append(model.encode(b.views.to(device), b.mask.to(device), mirror=mirror).cpu())
    return torch.cat(out).float()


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


def fit_stats(fit: Tapped, calib: Tapped, quantile: float = DEFAULT_QUANTILE,
              info: dict | None = None) -> OODStats:
    """Statistics from the tapped maps of training-like scenes and of held-out ones."""
    if not 0 < quantile < 1:
        raise OODError(f"quantile must be in (0, 1), got {quantile}")
    if len(fit) < 2 or len(calib) < 1:
        raise OODError(f"need at least 2 fit and 1 calibration scenes, got {len(fit)} and "
                       f"{len(calib)}")
    mask = fit.mask
    lay = fit.taps[0].clamp(min=0).sqrt()[mask].double().numpy()  # (real views, D)
    ton = fit.taps[1].clamp(min=0).sqrt().double()
    m = mask.unsqueeze(-1).double()
    centre = (ton * m).sum(dim=1, keepdim=True) / m.sum(dim=1, keepdim=True)
    dev = (ton - centre)[mask & (mask.sum(dim=1, keepdim=True) > 1)].numpy()
    if dev.shape[0] < 2:
        raise OODError("need fit scenes of at least 2 views (the consistency part)")
    stats = OODStats(layout=Gaussian.fit(lay), tone=Gaussian.fit(dev, centred=True),
                     scale=[[0.0, 1.0], [0.0, 1.0]], calib=[0.0], quantile=quantile,
                     threshold=0.0, info=dict(info or {}))
    parts = stats.parts(calib.taps, calib.mask).double().numpy()  # (M, 2)
    stats.scale = [[float(np.median(p)), float(np.quantile(p, SCALE_QUANTILE))]
                   for p in parts.T]
    combined = np.sort(stats.combine(torch.from_numpy(parts).float()).double().numpy())
    stats.calib = combined.tolist()
    stats.threshold = float(np.quantile(combined, quantile))
    return stats


def fit_ood(model: torch.nn.Module, scenes, calib_scenes, quantile: float = DEFAULT_QUANTILE,
            info: dict | None = None) -> OODStats:
    """Fit the statistics on ``scenes`` (drawn like the training data) and calibrate them on
    ``calib_scenes`` (held-out scenes of the same world); both SceneSets."""
    return fit_stats(tapped_maps(model, scenes), tapped_maps(model, calib_scenes), quantile,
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
