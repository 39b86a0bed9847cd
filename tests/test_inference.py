"""The Predictor the app uses, and the predict command."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from model_support import tiny_net
from PIL import Image

from grasp_demo.checkpoint import save_checkpoint
from grasp_demo.inference import InputError, Predictor
from grasp_demo.model import MarkovModel
from grasp_demo.spec import STRATEGIES


@pytest.fixture(scope="module")
def weights(tmp_path_factory):
    markov = MarkovModel().fit([[(s, 1.0)] for s in STRATEGIES.values()])
    path = tmp_path_factory.mktemp("w") / "grasp_net.pt"
    return save_checkpoint(path, tiny_net(3), extra={"markov": markov.to_dict()})


def _views(n=3, size=32, seed=0):
    rng = np.random.default_rng(seed)
    return [rng.integers(0, 256, (size, size), dtype=np.uint8) for _ in range(n)]


def test_predict_returns_ranked_probabilities(weights):
    p = Predictor(weights)
    r = p.predict(_views(), beam=3, n_best=3)
    probs = [s.prob for s in r.sequences]
    assert len(probs) == 3 and probs == sorted(probs, reverse=True) and sum(probs) <= 1 + 1e-6
    for s in r.sequences:
        assert math.prod(s.token_probs) == pytest.approx(s.prob, rel=1e-4)
        assert len(s.token_probs) == len(s.tokens) + 1
    assert r.markov is not None and r.markov.prob > 0
    assert len(r.colored_views) == 3
    assert all(v.shape == (32, 32, 3) and v.dtype == np.uint8 for v in r.colored_views)
    assert r.timing_ms["total"] > 0


def test_any_input_format_gives_the_same_answer_for_the_same_gray(weights):
    p = Predictor(weights)
    gray = _views(2, size=64)
    base = p.predict(gray).sequences[0]
    rgb = [np.repeat(g[:, :, None], 3, axis=2) for g in gray]
    rgba = [np.dstack([r, np.full(g.shape, 255, np.uint8)]) for r, g in zip(rgb, gray)]
    pil = [Image.fromarray(g) for g in gray]
    floats = [g.astype(np.float32) / 255 for g in gray]
    for views in (rgb, rgba, pil, floats):
        got = p.predict(views).sequences[0]
        assert got.tokens == base.tokens and got.prob == pytest.approx(base.prob, rel=1e-4)


def test_a_gray_array_at_the_models_size_is_taken_as_it_is():
    """The fast path (no PIL round trip) gives the pixels the general path gives."""
    from grasp_demo.data.dataset_io import square_resize, to_gray
    from grasp_demo.inference import to_gray_square

    for g in _views(4, size=32, seed=3):
        fast, hw = to_gray_square(g, 32)
        assert hw == (32, 32) and fast.dtype == np.uint8
        np.testing.assert_array_equal(fast, square_resize(to_gray(Image.fromarray(g)), 32))
        np.testing.assert_array_equal(to_gray_square(Image.fromarray(g), 32)[0], fast)
    wide = _views(1, size=40)[0][:32]  # (32, 40): cropped, not taken as it is
    assert to_gray_square(wide, 32)[0].shape == (32, 32)


def test_mirror_averaging_answers_a_view_set_and_its_mirror_image_alike(weights):
    views = _views(3, size=40, seed=4)
    on, off = Predictor(weights), Predictor(weights, mirror=False)
    assert on.mirror and not off.mirror
    a = on.predict(views).sequences
    b = on.predict([v[:, ::-1] for v in views]).sequences
    assert [s.tokens for s in a] == [s.tokens for s in b]
    assert [s.prob for s in a] == pytest.approx([s.prob for s in b], rel=1e-5)
    c = off.predict(views).sequences
    assert [s.prob for s in a] != pytest.approx([s.prob for s in c], rel=1e-3)


def test_bad_inputs(weights):
    p = Predictor(weights)
    with pytest.raises(InputError):
        p.predict([])
    with pytest.raises(InputError):
        p.predict(_views(13))
    with pytest.raises(InputError):
        p.explain(_views(), tokens=["reach:top", "close:power"], token_index=3)
    with pytest.raises(InputError):
        p.explain(_views(), tokens=["grab"])


def test_explain_maps_at_each_views_size(weights):
    p = Predictor(weights)
    views = [np.zeros((40, 60), np.uint8) + 30, _views(1, 32)[0], _views(1, 50, seed=2)[0]]
    views[0][10:30, 20:40] = 220
    e = p.explain(views)
    assert [h.shape for h in e.heat] == [(40, 60), (32, 32), (50, 50)]
    assert all(h.dtype == np.float32 and h.min() >= 0 and h.max() <= 1 for h in e.heat)
    assert max(h.max() for h in e.heat) == pytest.approx(1.0)
    assert sum(e.share) == pytest.approx(1.0, abs=1e-5)
    assert e.heat[0][:, :10].max() == 0  # outside the centre crop the model saw nothing
    one = p.explain(views, tokens=e.tokens, token_index=len(e.tokens))
    assert one.token_index == len(e.tokens) and len(one.heat) == 3


def test_predict_command_json(weights, tmp_path, capsys):
    paths = []
    for i, v in enumerate(_views(2, 48)):
        paths.append(tmp_path / f"v{i}.png")
        Image.fromarray(v).convert("RGB").save(paths[-1])
    r = subprocess.run([sys.executable, "-m", "grasp_demo", "predict", *map(str, paths),
                        "--weights", str(weights), "--beam", "2", "--json"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["n_views"] == 2 and len(out["sequences"]) == 3 and out["markov"]["tokens"]
    assert out["mirror"] is True
    r = subprocess.run([sys.executable, "-m", "grasp_demo", "predict", str(tmp_path / "no.png"),
                        "--weights", str(weights)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "no.png: no such file or folder" in r.stderr
    assert "Traceback" not in r.stderr
    from grasp_demo import cli  # the rest in this process: the same entry point, no start-up
    capsys.readouterr()
    assert cli.main(["predict", str(tmp_path), "--weights", str(weights), "--beam", "2",
                     "--json"]) == 0  # a folder: the views in it, in name order
    assert json.loads(capsys.readouterr().out)["sequences"] == out["sequences"]
    (tmp_path / "notes.png").write_text("not an image")
    (tmp_path / "empty").mkdir()
    for arg, message in ((tmp_path / "notes.png", "notes.png: not an image file"),
                         (tmp_path / "empty", "is a folder with no images in it")):
        assert cli.main(["predict", str(arg), "--weights", str(weights)]) == 2
        assert message in capsys.readouterr().err


# ---------------------------------------------------------------- golden answers on the examples
# Answers of the Predictor on the example scenes, frozen into tests/golden/predict_examples.json
# before the predictor was made faster: any speed-up must keep them (tokens exactly, probabilities
# to 1e-5). GRASP_UPDATE_GOLDEN=1 rewrites the file (only on purpose: it is the reference).

GOLDEN = Path(__file__).parent / "golden" / "predict_examples.json"
EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
SETTINGS = [(3, 3, True), (1, 1, True), (3, 3, False), (5, 4, True), (8, 9, True)]


def _example_sets() -> dict[str, list[str]]:
    """Each example scene's views, plus one 12-view and one 1-view set made of them."""
    sets = {d.parent.name: sorted(str(p) for p in d.glob("v*.png"))
            for d in sorted(EXAMPLES.glob("*/s*")) if d.is_dir()}
    names = sorted(sets)
    sets["twelve"] = sets[names[0]] + sets[names[1]]
    sets["one"] = sets[names[2]][:1]
    return sets


def _golden_predictors() -> dict[str, Predictor]:
    """The shipped model (when trained) and a seeded tiny one (always)."""
    import tempfile

    from grasp_demo.checkpoint import DEFAULT_WEIGHTS
    out = {}
    if DEFAULT_WEIGHTS.exists():
        out["shipped"] = Predictor(DEFAULT_WEIGHTS)
    markov = MarkovModel().fit([[(s, 1.0)] for s in STRATEGIES.values()])
    path = Path(tempfile.mkdtemp()) / "tiny.pt"
    out["tiny"] = Predictor(save_checkpoint(path, tiny_net(3), extra={"markov": markov.to_dict()}))
    return out


def _golden_answers(p: Predictor, views: list[str]) -> dict:
    out = {}
    for beam, n_best, mirror in SETTINGS:
        p.mirror = mirror
        r = p.predict(views, beam=beam, n_best=n_best)
        out[f"beam{beam}_n{n_best}_{'mirror' if mirror else 'one'}"] = r.to_dict()["sequences"] + [
            r.markov.to_dict() if r.markov else None]
    p.mirror = True
    e = p.explain(views)
    out["explain"] = {"tokens": e.tokens, "share": e.share}
    return out


def _compute_golden() -> dict:
    sets = _example_sets()
    return {name: {s: _golden_answers(p, views) for s, views in sets.items()}
            for name, p in _golden_predictors().items()}


def _assert_close(got, want, where: str) -> None:
    if isinstance(want, dict):
        assert set(got) == set(want), where
        for k in want:
            _assert_close(got[k], want[k], f"{where}.{k}")
    elif isinstance(want, list):
        assert len(got) == len(want), where
        for i, (g, w) in enumerate(zip(got, want)):
            _assert_close(g, w, f"{where}[{i}]")
    elif isinstance(want, float):
        assert got == pytest.approx(want, rel=1e-5, abs=1e-6), where
    else:
        assert got == want, where


def test_predictions_on_the_examples_equal_the_frozen_reference():
    import os
    if os.environ.get("GRASP_UPDATE_GOLDEN") == "1":
        GOLDEN.write_text(json.dumps(_compute_golden(), indent=1) + "\n")
    want = json.loads(GOLDEN.read_text())
    got = _compute_golden()
    if "shipped" not in got:
        want.pop("shipped", None)
    elif "shipped" not in want:
        pytest.fail("the golden file holds no answers of the shipped weights")
    _assert_close(got, want, "golden")


@pytest.mark.parametrize("kw", [{}, {"fovea": 16, "context_size": 16, "resize_first": True}])
def test_the_inference_copy_computes_what_the_model_does(kw):
    import torch

    from grasp_demo.model.frozen import for_inference
    net = tiny_net(5, **kw).eval()
    g = torch.Generator().manual_seed(0)
    for m in net.modules():  # BatchNorm statistics away from 0 and 1, so folding them matters
        if isinstance(m, torch.nn.BatchNorm2d):
            m.running_mean.copy_(torch.randn(m.num_features, generator=g))
            m.running_var.copy_(torch.rand(m.num_features, generator=g) + 0.5)
            m.weight.data.copy_(torch.randn(m.num_features, generator=g))
    frozen = for_inference(net)
    x = torch.rand(3, 4, 1, 32, 32, generator=g)
    for mask in (torch.ones(3, 4, dtype=torch.bool),
                 torch.tensor([[1, 1, 1, 1], [1, 0, 0, 0], [1, 1, 0, 0]], dtype=torch.bool)):
        for mirror in (False, True):
            with torch.inference_mode():
                want = net.encode(x, mask, mirror=mirror)
                got = frozen.encode(x, mask, mirror=mirror)
            assert torch.allclose(got, want, rtol=1e-5, atol=1e-5)
    assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in frozen.modules())
    assert any(isinstance(m, torch.nn.BatchNorm2d) for m in net.modules())  # left as it was
    assert all(p.requires_grad for p in net.parameters())
