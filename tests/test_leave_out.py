"""Each view's effect on a token (leave one out), computed with masks, against the real thing."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from app_support import EXAMPLE_VIEWS, make_checkpoint

from grasp_demo.checkpoint import load_checkpoint
from grasp_demo.model.leave_out import token_logprobs, view_effects
from grasp_demo.model.vocab import encode


@pytest.fixture(scope="module")
def model(tmp_path_factory):
    return load_checkpoint(make_checkpoint(tmp_path_factory.mktemp("w") / "w.pt", seed=1)
                           ).model.eval()


@pytest.mark.parametrize("mirror", [False, True])
def test_a_masked_view_is_the_same_as_a_view_not_given(model, mirror) -> None:
    torch.manual_seed(0)
    views = torch.rand(1, 4, 1, 32, 32)
    ids = torch.tensor(encode(["reach:top", "slide:edge", "edge-grasp"]))
    lp = token_logprobs(model, views, ids, mirror=mirror)  # (5, 4)
    assert lp.shape == (5, 4) and torch.all(lp <= 0)
    for k in range(4):
        rest = torch.cat([views[:, :k], views[:, k + 1:]], dim=1)
        alone = token_logprobs(model, rest, ids, mirror=mirror)[0]
        assert torch.allclose(lp[1 + k], alone, atol=1e-5), k
    drop = view_effects(lp, 1)
    assert torch.allclose(drop, lp[0, 1] - lp[1:, 1])
    assert torch.allclose(view_effects(lp), lp[0].sum() - lp[1:].sum(dim=1))


def test_one_view_has_nothing_to_leave_out(model) -> None:
    ids = torch.tensor(encode(["reach:top", "close:power"]))
    lp = token_logprobs(model, torch.rand(1, 1, 1, 32, 32), ids)
    assert lp.shape == (1, 3) and view_effects(lp) is None


def test_row_zero_is_what_the_app_reports(tmp_path) -> None:
    """With every view, the log p of each token is the probability the prediction shows."""
    from PIL import Image

    from grasp_demo.app.engine import Engine
    engine = Engine(make_checkpoint(tmp_path / "w.pt"), 1)
    grays = [np.asarray(Image.open(p).convert("L")) for p in EXAMPLE_VIEWS[:3]]
    best = engine.predict(grays).best
    x, _ = engine.predictor.prepare(grays)
    lp = token_logprobs(engine.predictor.model, x, torch.tensor(encode(best.tokens)),
                        mirror=engine.predictor.mirror)
    assert np.allclose(np.exp(lp[0].numpy()), best.token_probs, atol=1e-5)
    assert engine.view_effects(grays[:1], best.tokens) is None
    assert engine.view_effects(grays, best.tokens, 0).shape == (3,)
