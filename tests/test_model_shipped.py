"""Regression gate on the shipped weights: fresh margin-applied scenes, valid rate >= 0.9."""

from __future__ import annotations

import pytest

from grasp_demo.checkpoint import DEFAULT_MARKOV, DEFAULT_WEIGHTS

pytestmark = pytest.mark.skipif(not DEFAULT_WEIGHTS.exists(),
                                reason="weights/grasp_net.pt has not been trained yet")

SEED = 424242  # a seed no shipped training recipe uses (training: 0, validation: 1)


@pytest.fixture(scope="module")
def fresh_scenes():
    from grasp_demo.checkpoint import load_checkpoint
    from grasp_demo.data.scenes import generated_scene_set
    ckpt = load_checkpoint(DEFAULT_WEIGHTS)
    assert SEED not in (ckpt.data_recipe.get("seed"), ckpt.data_recipe.get("val", {}).get("seed"))
    return ckpt, generated_scene_set(60, SEED, size=ckpt.config.image_size, margins=True,
                                     jitter=True, workers=2, progress=False)


def test_shipped_weights_reach_valid_rate_090(fresh_scenes):
    from grasp_demo.training.evaluate import evaluate
    ckpt, scenes = fresh_scenes
    m = evaluate(ckpt.model, scenes, beam=3)
    assert m["valid_rate"] >= 0.9, m


def test_shipped_markov_baseline_loads_and_is_blind(fresh_scenes):
    from grasp_demo.model.markov import total_mass
    from grasp_demo.training.evaluate import evaluate_markov, load_markov
    _, scenes = fresh_scenes
    markov = load_markov(DEFAULT_MARKOV)
    assert total_mass(markov) == pytest.approx(1.0, abs=1e-4)
    m = evaluate_markov(markov, scenes.labels, scenes.valids)
    assert 0 < m["valid_rate"] < 0.9  # one answer for every scene cannot be right for most
