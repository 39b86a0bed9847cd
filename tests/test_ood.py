"""The out-of-distribution score: statistics, their storage, and the verdict predictions carry."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from model_support import synthetic_scenes, tiny_net
from PIL import Image

from grasp_demo.checkpoint import (
    DEFAULT_WEIGHTS,
    CheckpointError,
    load_checkpoint,
    read_checkpoint,
    save_checkpoint,
    save_ood,
)
from grasp_demo.inference import Predictor
from grasp_demo.model.batch import SceneSet
from grasp_demo.model.frozen import for_inference
from grasp_demo.ood import (
    TAPS,
    OODError,
    Tapped,
    fit_ood,
    fit_stats,
    ledoit_wolf,
    tapped_maps,
)

ROOT = Path(__file__).resolve().parent.parent
QUANTILE = 0.95


def _noise_scenes(n: int, seed: int = 9, views: int = 3, size: int = 32) -> SceneSet:
    """Uniform noise in every pixel: nothing like the dark views with a bright bar."""
    rng = np.random.default_rng(seed)
    return SceneSet.from_items(((rng.integers(0, 256, (views, size, size), dtype=np.uint8),
                                 None, None) for _ in range(n)), size)


def _same(a, b) -> bool:
    """Stored OOD entries equal, tensors included."""
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, torch.Tensor):
        return isinstance(b, torch.Tensor) and torch.equal(a, b)
    return a == b


@pytest.fixture(scope="module")
def fitted(tmp_path_factory):
    """A tiny model whose statistics come from synthetic scenes (seed 0), held-out seed 1."""
    net = tiny_net(3).eval()
    stats = fit_ood(net, synthetic_scenes(160, seed=0), synthetic_scenes(80, seed=1), QUANTILE)
    path = save_checkpoint(tmp_path_factory.mktemp("w") / "grasp_net.pt", net)
    save_ood(path, stats)
    return net, stats, path


def test_ledoit_wolf_shrinks_towards_a_scaled_identity():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(20, 10)) * np.arange(1, 11)  # fewer samples than a good estimate needs
    mean, cov, shrink = ledoit_wolf(x)
    s = np.cov(x, rowvar=False, bias=True)
    mu = np.trace(s) / 10
    assert 0 < shrink < 1 and np.allclose(mean, x.mean(axis=0))
    assert np.allclose(cov, shrink * mu * np.eye(10) + (1 - shrink) * s)
    assert np.linalg.eigvalsh(cov).min() > 0  # invertible although n is small


def test_stats_round_trip_through_the_checkpoint(fitted):
    net, stats, path = fitted
    back = load_checkpoint(path).ood
    assert _same(back.to_dict(), stats.to_dict())
    assert back.info["n_fit"] == 160 and back.info["n_calib"] == 80
    t = tapped_maps(net, synthetic_scenes(5, seed=3))
    assert torch.equal(back.score(t.taps, t.mask), stats.score(t.taps, t.mask))
    raw, fresh = read_checkpoint(path), net.state_dict()  # the weights are untouched
    assert all(torch.equal(raw["model"][k], fresh[k]) for k in fresh)


def test_the_tapped_maps_come_from_the_encoder_pass_of_either_copy():
    net = tiny_net(3).eval()
    b = synthetic_scenes(4, seed=5)
    mask = b.mask.clone()
    mask[1, 2:] = False  # a padded scene
    x = b.batch(torch.arange(4), targets=False).views
    with torch.inference_mode():
        feat, taps = net.encode_taps(x, mask, TAPS, mirror=True)
        assert torch.equal(feat, net.encode(x, mask, mirror=True))  # the same feature
        feat2, taps2 = for_inference(net).encode_taps(x, mask, TAPS, mirror=True)
    assert torch.allclose(feat2, feat, atol=1e-5)
    assert [t.shape for t in taps] == [(4, 3, 16 * 16), (4, 3, 8)]  # 4 x 4 cells; 1 cell
    for a, c in zip(taps, taps2):
        assert torch.allclose(a, c, rtol=1e-4, atol=1e-5)
        assert not a[1, 2:].any()  # zeros where padded


def test_one_view_has_no_inconsistency_and_mixed_views_have_some(fitted):
    net, stats, _ = fitted
    t = tapped_maps(net, synthetic_scenes(8, seed=6))
    one = stats.parts([x[:, :1] for x in t.taps], t.mask[:, :1])
    assert torch.equal(one[:, 1], torch.zeros(8))
    mixed = [torch.stack([x[0, 0], x[1, 0] * 3, x[2, 0]])[None] for x in t.taps]  # (1, 3, D)
    same = [x[:1] for x in t.taps]
    m = t.mask[:1]
    assert stats.parts(mixed, m)[0, 1] > 2 * stats.parts(same, m)[0, 1]


@pytest.mark.parametrize("entry, message", [
    ({"format": "other"}, "not OOD statistics"),
    ({"format": "grasp_demo.ood/1", "method": "mahalanobis", "mean": [0.0]},
     "old format grasp_demo.ood/1.*re-run python -m grasp_demo calibrate-ood"),
    ({"format": "grasp_demo.ood/2", "method": "energy"}, "unknown OOD method 'energy'"),
    ({"format": "grasp_demo.ood/2", "method": "view-mahalanobis", "taps": [[1, 4]]},
     "malformed"),
    ({"format": "grasp_demo.ood/2", "method": "view-mahalanobis", "taps": [[1, 4], [0, 1]],
      "layout": {"mean": torch.zeros(2), "white": torch.eye(3), "shrinkage": 0.1},
      "consistency": {"mean": torch.zeros(2), "white": torch.eye(2), "shrinkage": 0.1},
      "scale": [[0.0, 1.0], [0.0, 1.0]], "calib": [1.0], "quantile": 0.9,
      "threshold": 1.0}, "shapes do not agree"),
])
def test_a_malformed_entry_gives_a_clear_error(fitted, tmp_path, entry, message):
    _, _, path = fitted
    raw = read_checkpoint(path)
    raw["ood"] = entry
    bad = tmp_path / "bad.pt"
    torch.save(raw, bad)
    with pytest.raises(CheckpointError, match=message) as err:
        _ = load_checkpoint(bad).ood
    assert str(bad) in str(err.value)
    with pytest.raises(CheckpointError, match=message):
        Predictor(bad)


def test_bad_fit_arguments_are_refused():
    t = Tapped([torch.rand(10, 3, 4), torch.rand(10, 3, 2)], torch.ones(10, 3, dtype=torch.bool))
    with pytest.raises(OODError, match="quantile"):
        fit_stats(t, t, quantile=1.0)
    with pytest.raises(OODError, match="at least 2 fit"):
        fit_stats(Tapped([x[:1] for x in t.taps], t.mask[:1]), t)
    with pytest.raises(OODError, match="at least 2 views"):
        fit_stats(Tapped([x[:, :1] for x in t.taps], t.mask[:, :1]), t)
    with pytest.raises(OODError, match="two tapped maps"):
        fit_stats(t, t).score(t.taps[:1], t.mask)


def test_held_out_scenes_score_below_and_broken_inputs_above_the_threshold(fitted):
    net, stats, _ = fitted
    t, u = tapped_maps(net, synthetic_scenes(80, seed=2)), tapped_maps(net, _noise_scenes(40))
    iid, noise = stats.score(t.taps, t.mask), stats.score(u.taps, u.mask)
    assert (iid <= stats.threshold).float().mean() >= 0.85  # the threshold is their 95 % quantile
    assert (noise > stats.threshold).all()
    assert stats.judge(float(noise.min())).percentile == 100.0
    v = stats.judge(float(iid.median()))
    assert not v.unusual and 20 < v.percentile < 80 and v.threshold == stats.threshold


def test_predictions_carry_the_verdict_from_their_own_encoder_pass(fitted):
    _, stats, path = fitted
    p = Predictor(path)
    iid = [list(v.numpy()) for v in synthetic_scenes(8, seed=4).views]
    noise = [list(v.numpy()) for v in _noise_scenes(2).views]
    one = [p.predict(v) for v in iid + noise]
    many = p.predict_many(iid + noise)
    assert [r.ood.unusual for r in one] == [r.ood.unusual for r in many]
    assert [r.ood.score for r in many] == pytest.approx([r.ood.score for r in one], rel=1e-4)
    assert sum(r.ood.unusual for r in one[:8]) <= 1 and all(r.ood.unusual for r in one[8:])
    d = one[-1].to_dict()
    assert d["unusual"] is True and d["ood"] == {
        "score": one[-1].ood.score, "percentile": 100.0, "threshold": stats.threshold}


def test_a_checkpoint_without_stats_predicts_with_no_verdict(tmp_path):
    path = save_checkpoint(tmp_path / "plain.pt", tiny_net(3))
    r = Predictor(path).predict([np.zeros((32, 32), np.uint8)] * 2)
    assert r.ood is None and r.to_dict()["unusual"] is None and r.to_dict()["ood"] is None


def test_predict_json_prints_the_verdict(fitted, tmp_path):
    _, stats, path = fitted
    files = []
    for k, v in enumerate(_noise_scenes(1).views[0].numpy()):
        files.append(str(tmp_path / f"v{k}.png"))
        Image.fromarray(v).save(files[-1])
    r = subprocess.run([sys.executable, "-m", "grasp_demo", "predict", *files, "--weights",
                        str(path), "--json", "--threads", "1"], capture_output=True, text=True,
                       cwd=ROOT, timeout=120)
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["unusual"] is True and out["ood"]["threshold"] == pytest.approx(stats.threshold)
    assert out["ood"]["score"] > stats.threshold and out["ood"]["percentile"] == 100.0


def test_app_predict_result_carries_the_verdict(fitted, tmp_path):
    from app_support import EXAMPLE_VIEWS

    from grasp_demo.app import handlers as H
    from grasp_demo.app.context import AppContext

    _, stats, path = fitted
    out = H.predict(AppContext.create(tmp_path / "data", path), EXAMPLE_VIEWS)
    res = out.to_json()
    assert isinstance(res["unusual"], bool) and set(res["ood"]) == {"score", "percentile",
                                                                    "threshold"}
    assert res["ood"]["threshold"] == stats.threshold
    assert res["unusual"] == (res["ood"]["score"] > stats.threshold)
    assert res["unusual"] == out.prediction.ood.unusual
    json.dumps(res)  # what /predict returns as JSON


def test_calibrate_ood_command_is_deterministic_and_keeps_the_weights(fitted, tmp_path):
    from grasp_demo.data.generate import generate_dataset
    from grasp_demo.world.sampler import SamplerOptions

    _, _, path = fitted
    fit_dir, calib_dir = tmp_path / "fit", tmp_path / "calib"
    for d, seed in ((fit_dir, 5), (calib_dir, 6)):
        generate_dataset(d, 6, seed=seed, n_views=3, size=32, options=SamplerOptions(),
                         workers=1, progress=False)
    outs = []
    for name in ("a.pt", "b.pt"):
        outs.append(tmp_path / name)
        r = subprocess.run([sys.executable, "-m", "grasp_demo", "calibrate-ood", "--weights",
                            str(path), "--out", str(outs[-1]), "--data", str(fit_dir),
                            "--calib-data", str(calib_dir), "--threads", "1", "--quiet"],
                           capture_output=True, text=True, cwd=ROOT, timeout=120)
        assert r.returncode == 0, r.stderr
        assert "wrote OOD statistics" in r.stderr
    a, b, src = (read_checkpoint(p) for p in (*outs, path))
    assert _same(a["ood"], b["ood"]) and a["ood"]["info"]["n_fit"] == 6
    assert all(torch.equal(a["model"][k], src["model"][k]) for k in src["model"])
    r = subprocess.run([sys.executable, "-m", "grasp_demo", "calibrate-ood", "--weights",
                        str(path), "--data", str(fit_dir)], capture_output=True, text=True,
                       cwd=ROOT, timeout=120)
    assert r.returncode == 2 and "give --data and --calib-data together" in r.stderr


@pytest.mark.skipif(not DEFAULT_WEIGHTS.exists(), reason="the shipped weights are not present")
def test_the_shipped_weights_hold_calibrated_stats():
    ckpt = load_checkpoint(DEFAULT_WEIGHTS)
    stats = ckpt.ood
    assert stats is not None, "run python -m grasp_demo calibrate-ood"
    assert stats.taps == TAPS and stats.info["n_calib"] == len(stats.calib)
    assert stats.layout.mean.shape == (64 * 4 * 4,) and stats.tone.mean.shape == (32,)
    assert stats.threshold == pytest.approx(np.quantile(stats.calib, stats.quantile))
