"""§4 labeler and §5 metrics against the spec's labelled cases."""

import json
from pathlib import Path

import pytest

from grasp_demo.metrics import compute_metrics, levenshtein, normalised_edit
from grasp_demo.spec import STRATEGIES, seq_key
from grasp_demo.world.labeler import Dims, canonical, in_margin, valid_sequences

# shared/ lies beside the repository, here and in CI.
CASES_PATH = Path(__file__).resolve().parents[2] / "shared" / "spec" / "label_cases.json"
DATA = json.loads(CASES_PATH.read_text())
CASES = DATA["cases"]


@pytest.mark.parametrize("case", CASES, ids=[c["note"] for c in CASES])
def test_label_cases(case):
    d = Dims(**case["scene"])
    got = valid_sequences(d)
    assert set(got) == set(case["p"])
    for key, p in case["p"].items():
        assert got[key] == pytest.approx(p, abs=DATA["tolerance"])
    assert seq_key(STRATEGIES[canonical(d)]) == case["canonical"]
    assert in_margin(d) == case["in_margin"]


def test_cases_cover_every_strategy():
    seen = {c["canonical"] for c in CASES}
    assert seen == {seq_key(s) for s in STRATEGIES.values()}


def test_valid_probabilities_sum_to_one():
    for case in CASES:
        assert sum(valid_sequences(Dims(**case["scene"])).values()) == pytest.approx(1.0)


def test_levenshtein():
    assert levenshtein(["a", "b", "c"], ["a", "c"]) == 1
    assert levenshtein([], ["a", "b"]) == 2
    assert levenshtein(["x"], ["y"]) == 1


def test_metrics_on_known_predictions():
    valid = [{"reach:top close:power": 1.0},
             {"reach:top slide:edge edge-grasp": 0.75, "reach:top flip close:pinch": 0.25}]
    preds = [["reach:top", "close:power"], ["reach:top", "flip", "close:pinch"]]
    m = compute_metrics(preds, valid, nlls=[0.1, 0.3])
    assert m["valid_rate"] == 1.0
    assert m["canonical_rate"] == 0.5
    assert m["edit_distance"] == 0.0
    assert m["nll"] == pytest.approx(0.2)
    assert m["final_accuracy"] == 1.0
    wrong = compute_metrics([["reach:side", "close:pinch"]], valid[:1])
    assert wrong["valid_rate"] == 0.0 and wrong["edit_distance"] == 1.0
    assert wrong["final_accuracy"] == 0.0
    assert normalised_edit(["reach:top"], valid[0]) == 0.5


def test_paired_counts_split_the_disagreements_and_test_them_exactly():
    from grasp_demo.metrics import paired_counts
    both, neither = [True] * 5, [False] * 7  # agreements say nothing about which is better
    a = [True] * 41 + [False] * 15 + both + neither
    b = [False] * 41 + [True] * 15 + both + neither
    r = paired_counts(a, b)
    assert (r["only_a"], r["only_b"]) == (41, 15)
    assert r["sign_p"] == pytest.approx(0.000686, abs=1e-6)  # 2 P(X <= 15), X ~ Bin(56, 1/2)
    assert paired_counts([True] * 3 + [False], [False] * 4) == {"only_a": 3, "only_b": 0,
                                                                 "sign_p": 0.25}
    assert paired_counts(b, a)["sign_p"] == r["sign_p"]  # two-sided
    assert paired_counts([True, False, True], [True, True, False])["sign_p"] == 1.0
    assert paired_counts(both, both) == {"only_a": 0, "only_b": 0, "sign_p": 1.0}
    with pytest.raises(ValueError, match="not the same scenes"):
        paired_counts(a, b[:-1])


def test_strategy_breakdown_counts_by_canonical_strategy_and_names_the_wrong_answers():
    from grasp_demo.metrics import strategy_breakdown
    top = " ".join(STRATEGIES["TOP"])
    edge, flip = " ".join(STRATEGIES["EDGE"]), " ".join(STRATEGIES["FLIP"])
    valids = [{top: 1.0}] * 3 + [{edge: 0.75, flip: 0.25}] * 2
    preds = [STRATEGIES["TOP"], STRATEGIES["PINCH"], ("reach:side", "fail"),
             STRATEGIES["FLIP"], STRATEGIES["TOP"]]  # FLIP is valid for an EDGE scene
    out = strategy_breakdown(preds, valids)
    assert out["by_strategy"] == {"EDGE": {"n": 2, "valid_rate": 0.5},
                                  "TOP": {"n": 3, "valid_rate": pytest.approx(1 / 3)}}
    assert sorted(map(tuple, out["confusions"])) == [("EDGE", "TOP", 1), ("TOP", "PINCH", 1),
                                                     ("TOP", "other", 1)]
    more = strategy_breakdown([*preds, STRATEGIES["PINCH"]], [*valids, {top: 1.0}], top=1)
    assert more["confusions"] == [["TOP", "PINCH", 2]]  # the commonest only
    with pytest.raises(ValueError):
        strategy_breakdown(preds[:2], valids)


def test_calibration_bins_the_answers_by_probability_and_scores_them():
    from grasp_demo.metrics import calibration
    top = " ".join(STRATEGIES["TOP"])
    valids = [{top: 1.0}] * 5
    preds = [STRATEGIES["TOP"], STRATEGIES["TOP"], STRATEGIES["PINCH"], STRATEGIES["TOP"],
             STRATEGIES["PINCH"]]
    probs = [0.95, 1.0, 0.92, 0.55, 0.3]  # right, right, wrong, right, wrong
    cal = calibration(preds, probs, valids, bins=10)["calibration"]
    assert [b[:3] for b in cal["bins"]] == [[0.3, 0.4, 1], [0.5, 0.6, 1], [0.9, 1.0, 3]]
    assert cal["bins"][0][3:] == [0.3, 0.0] and cal["bins"][1][3:] == [0.55, 1.0]
    assert cal["bins"][2][3] == pytest.approx((0.95 + 1.0 + 0.92) / 3)  # p = 1 in the last bin
    assert cal["bins"][2][4] == pytest.approx(2 / 3)
    want = (abs(0.0 - 0.3) + abs(1.0 - 0.55) + 3 * abs(2 / 3 - 2.87 / 3)) / 5
    assert cal["ece"] == pytest.approx(want)
    assert cal["coverage"] == [[0.5, 0.8, 0.75], [0.7, 0.6, pytest.approx(2 / 3)],
                               [0.9, 0.6, pytest.approx(2 / 3)]]
    none = calibration(preds, [0.1] * 5, valids, thresholds=(0.9,))["calibration"]
    assert none["coverage"] == [[0.9, 0.0, None]] and len(none["bins"]) == 1
    with pytest.raises(ValueError):
        calibration(preds, probs[:2], valids)
    with pytest.raises(ValueError):
        calibration([], [], [])
