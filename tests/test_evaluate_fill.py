"""Valid rate by footprint fill: the bins, and ``evaluate --by-fill`` on a generated set."""

from __future__ import annotations

import json

import pytest

from grasp_demo import cli
from grasp_demo.metrics import fill_breakdown
from grasp_demo.world.shapes import footprint_fill

TOP, FAIL = ["reach:top", "close:power"], ["reach:top", "fail"]


def test_scenes_fall_in_the_four_bins_by_their_fill() -> None:
    valid = {"reach:top close:power": 1.0}
    preds = [TOP, FAIL, TOP, TOP, FAIL]
    fills = [0.1, 0.39, 0.4, 0.95, 1.0]
    rows = fill_breakdown(preds, [valid] * 5, fills)["by_fill"]
    assert [r[:3] for r in rows] == [[0.0, 0.4, 2], [0.4, 0.6, 1], [0.6, 0.8, 0], [0.8, 1.0, 2]]
    assert [r[3] for r in rows] == [0.5, 1.0, None, 0.5]
    with pytest.raises(ValueError, match="fills"):
        fill_breakdown(preds, [valid] * 5, fills[:4])


def test_fill_of_the_simple_shapes() -> None:
    assert footprint_fill("box", {"sx": 0.1, "sy": 0.2, "sz": 0.05}) == pytest.approx(1.0)
    assert footprint_fill("cylinder", {"r": 0.05, "h": 0.1}) == pytest.approx(3.14159 / 4, 1e-2)


def test_evaluate_by_fill_reports_every_scene_once(tiny_dataset, tmp_path, capsys) -> None:
    from app_support import make_checkpoint
    w = make_checkpoint(tmp_path / "w.pt")
    assert cli.main(["evaluate", "--data", str(tiny_dataset), "--weights", str(w), "--by-fill",
                     "--json", "--beam", "1"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert sum(n for _, _, n, _ in out["by_fill"]) == out["n"] == 8
    assert cli.main(["evaluate", "--data", str(tiny_dataset), "--model", "markov",
                     "--by-fill"]) == 2
    assert "--by-fill needs --model lstm" in capsys.readouterr().err
