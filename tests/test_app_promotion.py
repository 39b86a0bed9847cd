"""The promote recommendation: scene-by-scene pairs, the sign test, and the cached scores."""

from __future__ import annotations

import math
import threading
import time

from grasp_demo.app.promotion import LIKELIER_ROW, MAX_LOSS, comparison_rows, decide
from grasp_demo.training.regression import (
    Likelier,
    Paired,
    RegressionRecipe,
    Scores,
    cached_scores,
    one_builder,
    stratified_right,
)


def _pair(n: int, both: int, only_old: int, only_new: int) -> Paired:
    old = [True] * both + [True] * only_old + [False] * only_new
    new = [True] * both + [False] * only_old + [True] * only_new
    pad = n - len(old)
    return Paired.of(old + [False] * pad, new + [False] * pad)


def test_pairs_count_the_scenes_right_by_one_model_only() -> None:
    p = _pair(1000, 950, 3, 12)
    assert (p.n, p.only_old, p.only_new) == (1000, 3, 12)
    assert p.old_valid == 0.953 and p.new_valid == 0.962
    assert 0.03 < p.p < 0.04  # exact two-sided sign test of 3 against 12
    assert p.significantly_better and not p.significantly_worse


def test_a_version_that_forgets_is_not_recommended_and_needs_a_confirmation() -> None:
    d = decide(_pair(1000, 900, 40, 5), _pair(20, 5, 0, 10))
    assert not d.promote and d.needs_confirm and "significantly worse" in d.reason
    assert "40 only by the old" in d.reason and "1000 scenes" in d.reason


def test_a_loss_above_the_bound_is_not_recommended_even_when_not_significant() -> None:
    reg = _pair(1000, 900, 9, 2)  # 0.007 lost; 9 against 2 is p = 0.065
    assert not reg.significantly_worse and reg.old_valid - reg.new_valid > MAX_LOSS
    d = decide(reg, _pair(20, 5, 0, 10))
    assert not d.promote and not d.needs_confirm and "loses 0.007" in d.reason


def test_no_gain_on_the_held_out_corrections_is_not_recommended() -> None:
    d = decide(_pair(1000, 950, 2, 2), _pair(20, 10, 2, 2))
    assert not d.promote and not d.needs_confirm and "no gain" in d.reason
    assert not decide(_pair(1000, 950, 2, 2), None).promote


def test_a_gain_without_forgetting_is_recommended() -> None:
    d = decide(_pair(1000, 950, 2, 3), _pair(20, 8, 0, 8))
    assert d.promote and not d.needs_confirm
    assert "significantly more held-out corrections answered right" in d.reason


def test_as_many_right_and_likelier_answers_is_a_gain_said_significant_or_not() -> None:
    reg, tie = _pair(1000, 950, 2, 3), _pair(20, 12, 1, 1)
    sure = Likelier.of([2.0] * 20, [1.0] * 18 + [3.0] * 2)  # 18 likelier by the new, 2 by the old
    assert (sure.higher_new, sure.higher_old) == (18, 2) and sure.significantly_better
    d = decide(reg, tie, sure)
    assert d.promote and "on most of them (significantly)" in d.reason
    assert "more probable by the new on 18, by the old on 2" in d.reason
    unsure = Likelier.of([2.0] * 20, [1.0] * 12 + [3.0] * 8)  # 12 against 8: p = 0.37
    assert not unsure.significantly_better and unsure.new_p > unsure.old_p
    d = decide(reg, tie, unsure)
    assert d.promote and "on most of them (though not significantly)" in d.reason
    less = Likelier.of([1.0] * 20, [2.0] * 12 + [0.5] * 8)  # the answers less probable
    assert less.new_p < less.old_p and not decide(reg, tie, less).promote
    few = Likelier.of([1.0] * 20, [1.1] * 12 + [0.1] * 8)  # likelier on average, not on most
    assert few.new_p > few.old_p and few.higher_new < few.higher_old
    assert not decide(reg, tie, few).promote
    fewer = _pair(20, 12, 2, 1)  # likelier answers do not outweigh fewer right ones
    assert not decide(reg, fewer, sure).promote
    assert not decide(_pair(1000, 900, 40, 5), tie, sure).promote  # nor forgetting


def test_likelier_pairs_the_labels_probability_scene_by_scene() -> None:
    q = Likelier.of([1.0, 2.0, 3.0, 0.5], [0.5, 2.0, 1.0, 1.5])
    assert (q.n, q.higher_old, q.higher_new) == (4, 1, 2)  # the tie counts for neither
    assert abs(q.old_p - math.exp(-6.5 / 4)) < 1e-12 and abs(q.new_p - math.exp(-5 / 4)) < 1e-12
    rows = comparison_rows({"corrections": _pair(4, 1, 1, 1)}, q)
    assert rows[-1][:2] == [LIKELIER_ROW, 4] and rows[-1][4:6] == [1, 2]


def test_scores_are_computed_once_per_version_and_set(tmp_path) -> None:
    calls = []
    want = Scores([True, False, True], [0.9, 0.4, 0.99])

    def compute():
        calls.append(1)
        return want
    assert cached_scores(tmp_path, 3, "k", compute) == want
    assert cached_scores(tmp_path, 3, "k", compute) == want
    assert len(calls) == 1
    cached_scores(tmp_path, 4, "k", compute)  # another version is scored anew
    assert len(calls) == 2
    (tmp_path / "v3_k.json").write_text("{not json")  # a damaged cache is recomputed
    assert cached_scores(tmp_path, 3, "k", compute) == want and len(calls) == 3
    # a cache written before probabilities were kept is scored again, once
    (tmp_path / "v3_k.json").write_text('{"version": 3, "set": "k", "right": [1, 0, 1]}')
    assert cached_scores(tmp_path, 3, "k", compute) == want and len(calls) == 4
    assert cached_scores(tmp_path, 3, "k", compute) == want and len(calls) == 4


def _child(right: list[bool], prob: list[float]):
    """A child's ``score(indices)``, recording which scenes it was asked for."""
    asked: list[int] = []

    def score(index):
        asked.extend(index)
        return Scores([right[i] for i in index], [prob[i] for i in index])
    return score, asked


def test_a_child_is_scored_where_its_parent_was_unsure_and_on_a_check_of_the_rest() -> None:
    n = 80
    old = Scores([i % 5 != 0 for i in range(n)], [0.6 if i % 4 == 0 else 0.99 for i in range(n)])
    unsure = [i for i in range(n) if i % 4 == 0]
    sure = [i for i in range(n) if i % 4 != 0]
    # the child changes only scenes its parent was unsure of: the check sees no change
    right = [not r if i in (0, 8, 20) else r for i, r in enumerate(old.right)]
    score, asked = _child(right, [0.7] * n)
    got, full, scored = stratified_right(old, score)
    assert sorted(asked) == sorted(unsure + sure[::8]) and scored == len(asked) == 28
    assert got == right and full is None  # the same vector as scoring every scene
    p = Paired.of(old.right, got, scored)
    assert (p.only_old, p.only_new, p.scored) == (1, 2, 28)
    assert "new model scored on 28 of them" in decide(p, _pair(20, 5, 0, 10)).reason
    # a change the check sees: every scene is scored, and the child's scores are complete
    right = [not r if i in (0, sure[8]) else r for i, r in enumerate(old.right)]
    score, asked = _child(right, [0.7] * n)
    got, full, scored = stratified_right(old, score)
    assert sorted(asked) == list(range(n)) and scored == n and got == right
    assert full == Scores(right, [0.7] * n)
    assert Paired.of(old.right, got, scored).scored is None  # all of them


def test_the_regression_set_follows_the_shipped_recipe() -> None:
    from grasp_demo.checkpoint import DEFAULT_WEIGHTS
    r = RegressionRecipe.of_shipped(DEFAULT_WEIGHTS)
    assert r.n >= 1000 and "box" in r.families and "cup" not in r.families  # held-out family
    assert r.key == RegressionRecipe.of_shipped(DEFAULT_WEIGHTS).key


def test_the_regression_set_is_generated_once_then_read_back(tmp_path, monkeypatch) -> None:
    import torch

    import grasp_demo.data.generate as gen

    r = RegressionRecipe(("box", "sphere"), n=6, n_views=2)
    fresh = r.scenes(32)
    (tmp_path / f".{r.key}_px32.partial-dead").mkdir()  # what a terminated job leaves
    first = r.scenes(32, cache=tmp_path)
    assert not list(tmp_path.glob(".*partial*"))

    def refuse(*a, **k):
        raise AssertionError("generated again")
    monkeypatch.setattr(gen, "generate_dataset", refuse)
    again = r.scenes(32, cache=tmp_path)
    for s in (first, again):
        assert torch.equal(s.views, fresh.views) and s.valids == fresh.valids
    (tmp_path / f"{r.key}_px32" / "manifest.jsonl").write_text("{not json\n")  # damaged
    monkeypatch.undo()
    assert torch.equal(r.scenes(32, cache=tmp_path).views, fresh.views)
    # another model's image size gets its own folder, drawn at that size
    assert torch.equal(r.scenes(24, cache=tmp_path).views, r.scenes(24).views)


def test_one_process_builds_a_set_while_another_waits_for_it(tmp_path) -> None:
    order = []

    def second():
        with one_builder(tmp_path, "k"):
            order.append("second")
    with one_builder(tmp_path, "k"):
        t = threading.Thread(target=second)
        t.start()
        time.sleep(0.3)
        order.append("first done")
    t.join(5)
    assert order == ["first done", "second"]
    with one_builder(tmp_path, "other"):  # another set is not held up
        pass


def test_the_parents_evidence_is_built_once_then_read_back(tmp_path, monkeypatch) -> None:
    import grasp_demo.data.generate as gen
    import grasp_demo.training.retrain as retrain
    from grasp_demo.checkpoint import DEFAULT_WEIGHTS

    w = str(DEFAULT_WEIGHTS)
    _, recipe, scenes, old = retrain.parent_evidence(w, 1, w, str(tmp_path), regression_n=4)
    assert len(scenes) == len(old.right) == len(old.prob) == 4 and recipe.n == 4
    assert all(0 < p <= 1 for p in old.prob)

    def refuse(*a, **k):
        raise AssertionError("built again")
    monkeypatch.setattr(gen, "generate_dataset", refuse)
    monkeypatch.setattr(retrain, "scores_of", refuse)
    _, _, again, old_again = retrain.parent_evidence(w, 1, w, str(tmp_path), regression_n=4)
    assert old_again == old and again.valids == scenes.valids
    import grasp_demo.data.scenes as data_scenes
    monkeypatch.setattr(data_scenes, "load_scene_set", refuse)  # the warm-up reads nothing
    assert retrain.parent_evidence(w, 1, w, str(tmp_path), regression_n=4, load=False) is None
