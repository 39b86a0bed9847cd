"""examples/: seven spec-format datasets, one scene each, whose strategy is the folder's name."""

from __future__ import annotations

from pathlib import Path

import pytest

from grasp_demo.data.dataset_io import load_dataset
from grasp_demo.spec import STRATEGIES, STRATEGY_ORDER
from grasp_demo.world.labeler import Dims, canonical, in_margin

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


@pytest.mark.parametrize("name", STRATEGY_ORDER)
def test_example_is_one_scene_of_its_strategy(name: str) -> None:
    records, views = load_dataset(EXAMPLES / name.lower())
    assert len(records) == 1
    rec, v = records[0], views[0]
    assert v.shape == (6, 128, 128) and v.std() > 0
    dims = Dims(**{k: rec.scene[k] for k in "wlheg"})
    assert canonical(dims) == name and not in_margin(dims)
    assert tuple(rec.label) == STRATEGIES[name]
