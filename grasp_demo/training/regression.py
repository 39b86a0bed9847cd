"""Scene-by-scene evidence for replacing a model by a retrained one.

Two sets decide, both scored as the app answers (beam 3, mirror averaging):

- the **regression set**: a fixed set of generated scenes drawn like the shipped weights' own
  training recipe (its families, balanced, margins, jittered cameras), so forgetting shows. Each
  version's answers on it (right or not, and their probability) are scored once and cached in
  ``<data dir>/scores/``. A retrained model is scored where its parent was unsure and on a
  check of the rest (``stratified_right``): no retraining measured changed an answer its parent
  gave with p >= ``CONFIDENT_P``;
- the **held-out corrections**: the corrections the job did not train on, where the gain shows.

For each set the old and new answers are paired scene by scene: the scenes right only by the old
model, only by the new, and McNemar's exact sign test of that split (``metrics.paired_counts``).
A few dozen held-out corrections rarely split on right answers, so they are also paired on the
probability each model gives the annotator's answer (``Likelier``, Wilcoxon's signed-rank test):
a proper score, which rises only where a model learned what the annotators say.
"""

from __future__ import annotations

import fcntl
import json
import math
import os
import shutil
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

from ..checkpoint import read_checkpoint
from ..metrics import answered_right, paired_counts
from ..model.batch import SceneSet

REGRESSION_N = 4000  # twice the iid test set: a loss of 0.005 shows (docs/fine_tuning.md)
REGRESSION_SEED = 40_001   # no README test set, no benchmark uses it
SIGNIFICANT_P = 0.05
# Where the parent answered this surely, no retraining measured moved a scene between right and
# wrong (five children, 235 such scenes of 4 000, the surest at p = 0.962: docs/fine_tuning.md),
# so a child is scored there only on every CHECK_EVERY-th scene, and on all of them when that
# check finds such a scene.
CONFIDENT_P = 0.98
CHECK_EVERY = 8


@dataclass(frozen=True)
class RegressionRecipe:
    """How the regression set is drawn; its ``key`` names the cached scores."""

    families: tuple[str, ...] | None
    n: int = REGRESSION_N
    seed: int = REGRESSION_SEED
    n_views: int = 6

    @classmethod
    def of_shipped(cls, shipped: str | os.PathLike) -> "RegressionRecipe":
        """The shipped weights' training families (all families when it does not say)."""
        recipe = read_checkpoint(shipped).get("data_recipe") or {}
        fams = recipe.get("families")
        return cls(families=tuple(fams) if fams else None, n_views=int(recipe.get("n_views", 6)))

    @property
    def key(self) -> str:
        fam = "all" if not self.families else "-".join(self.families)
        return f"regression_n{self.n}_s{self.seed}_v{self.n_views}_{fam}"

    def folder(self, cache: Path, size: int) -> Path:
        """Where the set drawn at ``size`` is kept under ``cache`` (drawn at that size, not
        resized from another)."""
        return Path(cache) / f"{self.key}_px{size}"

    def scenes(self, size: int, workers: int = 1, cache: Path | None = None) -> SceneSet:
        """The set's scenes; with ``cache``, written there as a dataset folder the first time
        (``<cache>/<key>_px<size>``) and read back afterwards, a few seconds instead of generating
        them again (a damaged folder is made again)."""
        from ..data.dataset_io import DatasetError
        from ..data.generate import generate_dataset
        from ..data.scenes import generated_scene_set, load_scene_set
        from ..world.sampler import SamplerOptions

        if cache is None:
            return generated_scene_set(self.n, self.seed, size=size, n_views=self.n_views,
                                       families=self.families, jitter=True, margins=True,
                                       balanced=True, workers=workers, progress=False)
        folder = self.folder(cache, size)
        if folder.is_dir():
            try:
                scenes = load_scene_set(folder, size)
                if len(scenes) == self.n:
                    return scenes
            except (DatasetError, OSError):
                pass
        for stale in folder.parent.glob(f".{folder.name}.partial-*"):  # a terminated job's
            shutil.rmtree(stale, ignore_errors=True)
        options = SamplerOptions(balanced=True, margins=True, jitter=True,
                                 families=self.families)
        generate_dataset(folder, self.n, self.seed, self.n_views, size, options,
                         workers=workers, progress=False, overwrite=True)
        return load_scene_set(folder, size)


@contextmanager
def one_builder(cache_dir: Path, key: str) -> Iterator[None]:
    """Held while a process builds or scores the set ``key`` under ``cache_dir``: a second
    process (the app's warm-up and a job, or two jobs) waits, then reads what the first wrote."""
    cache_dir = Path(cache_dir)
    cache_dir.mkdir(parents=True, exist_ok=True)
    with open(cache_dir / f".{key}.lock", "a") as handle:
        fcntl.flock(handle, fcntl.LOCK_EX)  # released when the file closes, or the process dies
        yield


def answers(model, scenes: SceneSet):
    """The model's answers as the app answers (beam 3, mirror averaging), with each labelled
    scene's label NLL (``training.evaluate.ScenePredictions``)."""
    from ..training.evaluate import predict_scenes
    return predict_scenes(model, scenes, beam=3, mirror=True)


@dataclass(frozen=True)
class Scores:
    """A model's answers on a set, scene by scene: right (a valid sequence) or not, and the
    probability it gave its answer."""

    right: list[bool]
    prob: list[float]


def scores_of(model, scenes: SceneSet) -> Scores:
    """Which scenes the model answers with a valid sequence, as the app answers, and how
    surely."""
    out = answers(model, scenes)
    return Scores(answered_right(out.preds, scenes.valids), [float(p) for p in out.probs])


def score_path(cache_dir: Path, version: int, set_key: str) -> Path:
    """Where a version's scores on a set are cached."""
    return Path(cache_dir) / f"v{int(version)}_{set_key}.json"


def write_scores(cache_dir: Path, version: int, set_key: str, scores: Scores) -> None:
    path = score_path(cache_dir, version, set_key)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps({"version": int(version), "set": set_key,
                               "right": [int(r) for r in scores.right],
                               "prob": [float(p) for p in scores.prob]}))
    os.replace(tmp, path)


def read_scores(cache_dir: Path, version: int, set_key: str) -> Scores | None:
    """A version's cached scores on a set; None when there are none, when they were written
    before probabilities were kept, or when the file is damaged."""
    try:
        d = json.loads(score_path(cache_dir, version, set_key).read_text())
        right, prob = [bool(x) for x in d["right"]], [float(x) for x in d["prob"]]
    except (OSError, ValueError, KeyError, TypeError):
        return None
    return Scores(right, prob) if len(right) == len(prob) else None


def cached_scores(cache_dir: Path, version: int, set_key: str, compute) -> Scores:
    """A version's scores on a fixed set, computed once (``compute()``) and cached."""
    scores = read_scores(cache_dir, version, set_key)
    if scores is not None:
        return scores
    scores = compute()
    write_scores(cache_dir, version, set_key, scores)
    return scores


def stratified_right(old: Scores, score) -> tuple[list[bool], Scores | None, int]:
    """The new model's right/wrong vector on the whole set, from scoring it (``score(indices)
    -> Scores`` of those scenes) on every scene the old model answered with p < CONFIDENT_P
    and on every CHECK_EVERY-th of the rest; where that check finds a scene right by one model
    only, on the rest too. Unscored scenes count as the old model answered them. Returns (the
    vector, the new model's full Scores when every scene was scored else None, scenes scored)."""
    n = len(old.right)
    sure = [i for i in range(n) if old.prob[i] >= CONFIDENT_P]
    check = sure[::CHECK_EVERY]
    right, prob = list(old.right), [None] * n

    def take(index: list[int]) -> None:
        if index:
            got = score(index)
            for i, r, p in zip(index, got.right, got.prob):
                right[i], prob[i] = bool(r), float(p)
    take(sorted(set(range(n)) - set(sure) | set(check)))
    if any(right[i] != old.right[i] for i in check):
        take(sorted(set(sure) - set(check)))
    scored = sum(p is not None for p in prob)
    return right, (Scores(right, prob) if scored == n else None), scored


@dataclass(frozen=True)
class Paired:
    """Old against new on one set, scene by scene."""

    n: int
    old_valid: float
    new_valid: float
    only_old: int
    only_new: int
    p: float
    scored: int | None = None  # scenes the new model was scored on, where not all (above)

    @classmethod
    def of(cls, old: list[bool], new: list[bool], scored: int | None = None) -> "Paired":
        c = paired_counts(old, new)
        n = len(old)
        return cls(n=n, old_valid=sum(old) / max(1, n), new_valid=sum(new) / max(1, n),
                   only_old=c["only_a"], only_new=c["only_b"], p=c["sign_p"],
                   scored=None if scored is None or scored >= n else int(scored))

    @property
    def significantly_worse(self) -> bool:
        return self.only_old > self.only_new and self.p < SIGNIFICANT_P

    @property
    def significantly_better(self) -> bool:
        return self.only_new > self.only_old and self.p < SIGNIFICANT_P


@dataclass(frozen=True)
class Likelier:
    """Old against new on labelled scenes (the held-out corrections) by the probability each
    gives the label: on how many each gives it more, and the two-sided Wilcoxon signed-rank test
    of the paired log-probabilities (it weighs how much likelier, not only which)."""

    n: int
    old_p: float  # geometric mean probability of the labels under the old model
    new_p: float
    higher_old: int
    higher_new: int
    p: float

    @classmethod
    def of(cls, old_nll: list[float], new_nll: list[float]) -> "Likelier":
        c = paired_counts([a < b for a, b in zip(old_nll, new_nll)],
                          [b < a for a, b in zip(old_nll, new_nll)])
        n = len(old_nll)
        mean = (lambda v: math.exp(-sum(v) / n)) if n else (lambda v: float("nan"))
        return cls(n=n, old_p=mean(old_nll), new_p=mean(new_nll), higher_old=c["only_a"],
                   higher_new=c["only_b"], p=_signed_rank_p(old_nll, new_nll))

    @property
    def significantly_better(self) -> bool:
        return self.new_p > self.old_p and self.p < SIGNIFICANT_P


def _signed_rank_p(a: list[float], b: list[float]) -> float:
    """Two-sided Wilcoxon signed-rank p of paired values (1 when every pair is equal)."""
    from scipy.stats import wilcoxon
    if not any(x != y for x, y in zip(a, b)):
        return 1.0
    return float(wilcoxon(a, b).pvalue)


def held_out_pairs(old_model, new_model, held: SceneSet) -> tuple[Paired, Likelier]:
    """Old and new on the held-out corrections: right answers, and the labels' probability."""
    old, new = answers(old_model, held), answers(new_model, held)
    return (Paired.of(answered_right(old.preds, held.valids),
                      answered_right(new.preds, held.valids)), Likelier.of(old.nlls, new.nlls))
