"""Decoding, the Markov baseline, Grad-CAM, overfitting one batch and the VGG weight path."""

from __future__ import annotations

import pytest
import torch
from model_support import synthetic_scenes, tiny_net

from grasp_demo.model import (
    LSTMStepper,
    MarkovModel,
    beam_search,
    decode,
    grad_cam,
    greedy,
    pack_targets,
    sample,
)
from grasp_demo.model.batch import Targets
from grasp_demo.model.markov import total_mass
from grasp_demo.model.net import sequence_nll
from grasp_demo.model.vocab import BOS_ID, EOS_ID, PAD_ID, encode
from grasp_demo.spec import MAX_PRIMITIVES, STRATEGIES, strategy_name


def _feat(seed: int, B: int = 4):
    net = tiny_net(seed).eval()
    with torch.no_grad():
        return net, net.encode(torch.rand(B, 3, 1, 32, 32), torch.ones(B, 3, dtype=torch.bool))


def _teacher_logprob(net, feat, ids) -> float:
    tokens = torch.tensor([[BOS_ID] + ids])
    with torch.no_grad():
        logits = net.decoder(feat[None], tokens[:, :-1])
        return -float(sequence_nll(logits, tokens[:, 1:])[0])


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("k", [2, 3, 5])
def test_beam_never_scores_below_greedy_and_scores_are_true(seed, k):
    net, feat = _feat(seed)
    g = greedy(LSTMStepper(net.decoder, feat), 4)
    beams = beam_search(LSTMStepper(net.decoder, feat), 4, beam=k, n_best=k)
    for b in range(4):
        best = beams[b]
        assert best[0].logprob >= g[b].logprob - 1e-5
        assert [h.logprob for h in best] == sorted((h.logprob for h in best), reverse=True)
        assert len({tuple(h.ids) for h in best}) == len(best)
        for h in best:  # the reported score is the model's own probability of the sequence
            assert h.logprob == pytest.approx(_teacher_logprob(net, feat[b], h.ids), abs=1e-4)


def test_plain_beam_finds_the_greedy_answer_when_it_is_best_on_a_trained_model(overfit_net):
    from grasp_demo.model.decode import _beam
    net = overfit_net
    scenes = synthetic_scenes(8, seed=1)
    b = scenes.batch(torch.arange(8), targets=False)
    with torch.no_grad():
        feat = net.eval().encode(b.views, b.mask)
    raw = _beam(LSTMStepper(net.decoder, feat), 8, 3, 1, 9)
    g = greedy(LSTMStepper(net.decoder, feat), 8)
    for f, h in zip(raw, g):
        assert max(x.logprob for x in f) >= h.logprob - 1e-5


@pytest.mark.parametrize("temperature", [0.5, 1.0, 5.0])
def test_only_vocabulary_tokens_come_out(temperature):
    net, feat = _feat(0, B=16)
    gen = torch.Generator().manual_seed(0)
    hyps = sample(LSTMStepper(net.decoder, feat), 16, temperature, generator=gen)
    hyps += greedy(LSTMStepper(net.decoder, feat), 16)
    hyps += [h for hs in beam_search(LSTMStepper(net.decoder, feat), 16, 3) for h in hs]
    for h in hyps:
        assert h.ids[-1] == EOS_ID and EOS_ID not in h.ids[:-1]
        assert PAD_ID not in h.ids and BOS_ID not in h.ids
        assert 1 <= len(h.ids) - 1 <= MAX_PRIMITIVES
    with pytest.raises(ValueError):
        sample(LSTMStepper(net.decoder, feat), 16, 0.0)


def test_sampling_follows_the_temperature():
    net, feat = _feat(1, B=1)
    feat = feat.expand(400, -1).contiguous()
    cold = sample(LSTMStepper(net.decoder, feat), 400, 0.002, torch.Generator().manual_seed(1))
    hot = sample(LSTMStepper(net.decoder, feat), 400, 3.0, torch.Generator().manual_seed(1))
    g = greedy(LSTMStepper(net.decoder, feat[:1]), 1)[0].ids
    assert sum(h.ids == g for h in cold) > 0.9 * 400
    assert len({tuple(h.ids) for h in hot}) > 50


def _markov() -> MarkovModel:
    targets = [[(STRATEGIES[n], 1.0)] for n in ("TOP", "TOP", "EDGE", "SIDE", "FLIP")]
    targets.append([(STRATEGIES["EDGE"], 0.75), (STRATEGIES["WALL"], 0.25)])
    return MarkovModel(order=3, alpha=0.1).fit(targets)


@pytest.mark.parametrize("order", [2, 3, 4])
def test_markov_probabilities_sum_to_one(order):
    m = MarkovModel(order=order).fit(_markov().fit([]) and [[(STRATEGIES["TOP"], 1.0)]])
    hist = torch.randint(0, 12, (50, order - 1))
    for t in range(MAX_PRIMITIVES + 1):
        assert torch.allclose(m.log_probs(hist, t).exp().sum(dim=1), torch.ones(50), atol=1e-5)
    assert total_mass(m) == pytest.approx(1.0, abs=1e-4)


def test_markov_decodes_and_round_trips():
    m = _markov()
    best = beam_search(m.stepper(), 1, beam=3)[0]
    assert strategy_name(decode(best[0].ids)) in ("TOP", "EDGE")
    assert best[0].logprob == pytest.approx(m.sequence_logprob(decode(best[0].ids)), abs=1e-5)
    again = MarkovModel.from_dict(m.to_dict())
    assert torch.equal(again.counts, m.counts)
    assert greedy(again.stepper(), 1)[0].ids == greedy(m.stepper(), 1)[0].ids
    with pytest.raises(ValueError):
        MarkovModel(order=1)


@pytest.fixture(scope="module")
def overfit_net():
    return _overfit()


def _overfit(steps: int = 150):
    torch.manual_seed(0)
    net = tiny_net(0)
    scenes = synthetic_scenes(8)
    batch = scenes.batch(torch.arange(8))
    opt = torch.optim.Adam(net.parameters(), lr=1e-2)
    net.train()
    for _ in range(steps):
        _, loss = net(batch.views, batch.mask, batch.targets)
        opt.zero_grad()
        loss.backward()
        opt.step()
    net.loss = float(loss.detach())
    return net.eval()


def test_overfits_one_batch(overfit_net):
    net = overfit_net
    scenes = synthetic_scenes(8)
    b = scenes.batch(torch.arange(8))
    # The floor is the entropy of the EDGE scenes' valid set (0.75/0.25): 2 of 8 scenes x 0.562.
    assert net.loss < 0.2
    with torch.no_grad():
        hyps = greedy(LSTMStepper(net.decoder, net.encode(b.views, b.mask)), 8)
    for h, label in zip(hyps, scenes.labels):
        assert decode(h.ids) == label


def test_grad_cam_gives_a_map_for_at_least_one_view(overfit_net):
    net = overfit_net
    scenes = synthetic_scenes(4, seed=3)
    b = scenes.batch(torch.arange(1), targets=False)
    tokens = torch.tensor([BOS_ID] + greedy(LSTMStepper(net.decoder, net.encode(b.views, b.mask)),
                                            1)[0].ids)
    e = grad_cam(net, b.views, tokens)
    assert e.heat.shape == (3, 32, 32) and float(e.heat.min()) >= 0 and float(e.heat.max()) == 1
    assert float(e.share.sum()) == pytest.approx(1.0, abs=1e-5)
    # max pooling: a view that won no pooled element gets no gradient, hence no map
    for v in range(3):
        if float(e.share[v]) == 0:
            assert float(e.heat[v].max()) == 0
    one = grad_cam(net, b.views, tokens, token_index=1)
    assert one.heat.shape == e.heat.shape and float(one.heat.max()) > 0


@pytest.mark.parametrize("streams", [dict(), dict(fovea=16),
                                     dict(fovea=16, context_size=16, middle=24)])
def test_grad_cam_of_the_mirror_averaged_model_mirrors_with_the_views(streams):
    net = tiny_net(seed=2, **streams)
    views = synthetic_scenes(1, seed=6).batch(torch.arange(1), targets=False).views
    views[..., :, :12] *= 0.3  # an asymmetric scene
    tokens = torch.tensor(encode(["reach:top", "close:power"]))
    e = grad_cam(net, views, tokens, mirror=True)
    m = grad_cam(net, views.flip(-1), tokens, mirror=True)
    assert float(e.heat.max()) == 1 and float(e.share.sum()) == pytest.approx(1.0, abs=1e-5)
    assert torch.allclose(m.heat, e.heat.flip(-1), atol=1e-5)
    assert torch.allclose(m.share, e.share, atol=1e-6) and m.score == pytest.approx(e.score)
    plain = grad_cam(net, views, tokens)
    assert not torch.allclose(plain.heat, e.heat, atol=1e-3)  # it explains another model
    with torch.no_grad():
        feat = net.eval().encode(views, torch.ones(1, 3, dtype=torch.bool), mirror=True)
        logits = net.decoder(feat, tokens[None, :-1])[0]
    assert e.score == pytest.approx(float(logits.gather(1, tokens[1:, None]).sum()), rel=1e-5)


def _silence(net, *streams: int):
    """The net with these streams' columns of the head's input zeroed (0: context, 1: fovea,
    2: middle crop)."""
    w = net.head.proj[0].weight
    part = w.shape[1] // len(net.streams())
    with torch.no_grad():
        for stream in streams:
            w[:, stream * part:(stream + 1) * part] = 0
    return net


def test_grad_cam_adds_the_fovea_over_the_crop_it_reads():
    views = synthetic_scenes(1, seed=5).batch(torch.arange(1), targets=False).views
    tokens = torch.tensor(encode(["reach:top", "close:power"]))
    out = torch.ones(32, 32, dtype=torch.bool)
    out[8:24, 8:24] = False  # the fovea of a 32 px view is its centre 16 x 16
    both = grad_cam(tiny_net(seed=1, fovea=16), views, tokens)
    assert both.heat.shape == (3, 32, 32)
    assert float(both.share.sum()) == pytest.approx(1.0, abs=1e-5)
    fovea_only = grad_cam(_silence(tiny_net(seed=1, fovea=16), 0), views, tokens)
    assert float(fovea_only.heat[:, out].abs().max()) == 0  # nothing lands outside the crop
    assert float(fovea_only.heat[:, ~out].max()) == 1
    context_only = grad_cam(_silence(tiny_net(seed=1, fovea=16), 1), views, tokens)
    assert float(context_only.heat[:, out].max()) > 0  # the context covers the whole view


def test_grad_cam_adds_the_middle_crop_over_the_square_it_reads():
    views = synthetic_scenes(1, seed=5).batch(torch.arange(1), targets=False).views
    tokens = torch.tensor(encode(["reach:top", "close:power"]))
    out = torch.ones(32, 32, dtype=torch.bool)
    out[4:28, 4:28] = False  # the middle crop of a 32 px view is its centre 24 x 24
    net = tiny_net(seed=1, fovea=16, context_size=16, middle=24)
    middle_only = grad_cam(_silence(net, 0, 1), views, tokens)
    assert float(middle_only.heat[:, out].abs().max()) == 0
    assert float(middle_only.heat[:, ~out].max()) == 1
    assert float(middle_only.share.sum()) == pytest.approx(1.0, abs=1e-5)


@pytest.mark.parametrize("color", ["learned", "gray1"])
def test_vgg_backbone_loads_a_locally_saved_state_dict(tmp_path, color):
    from torchvision.models import vgg11_bn

    from grasp_demo.model.backbone import load_backbone_weights
    torch.manual_seed(0)
    ref = vgg11_bn(weights=None)
    path = tmp_path / "vgg11_bn.pth"
    torch.save(ref.state_dict(), path)
    net = tiny_net(backbone="vgg11_bn", color=color, image_size=64)
    state = torch.load(path, weights_only=True)
    assert load_backbone_weights(net.backbone, state) == []
    got, want = net.backbone.state_dict(), ref.features.state_dict()
    for k in want:
        w = want[k].sum(dim=1, keepdim=True) if (color == "gray1" and k == "0.weight") else want[k]
        assert torch.equal(got[k], w), k
    _, loss = net(torch.rand(1, 2, 1, 64, 64), torch.ones(1, 2, dtype=torch.bool),
                  Targets(pack_targets([[(STRATEGIES["TOP"], 1.0)]])[0]))
    assert torch.isfinite(loss)
    with pytest.raises(ValueError):
        load_backbone_weights(tiny_net().backbone, state)


def test_vgg16_bn_loads_a_locally_saved_features_state_dict(tmp_path):
    """The thesis backbone: torchvision's vgg16_bn, weights from a local file (never a download);
    only its ``features.*`` are saved, as a user trimming an ImageNet checkpoint would."""
    from torchvision.models import vgg16_bn

    from grasp_demo.model.backbone import load_backbone_weights
    torch.manual_seed(1)
    ref = vgg16_bn(weights=None).features
    path = tmp_path / "vgg16_bn_features.pth"
    torch.save({f"features.{k}": v for k, v in ref.state_dict().items()}, path)
    net = tiny_net(backbone="vgg16_bn", image_size=32)
    assert load_backbone_weights(net.backbone, torch.load(path, weights_only=True)) == []
    got = net.backbone.state_dict()
    assert all(torch.equal(got[k], v) for k, v in ref.state_dict().items())


def test_coordinate_planes_get_zero_weights_from_a_pretrained_first_conv(tmp_path):
    """With --coords the loaded VGG computes what it did: the two extra planes start at zero."""
    from torchvision.models import vgg11_bn

    from grasp_demo.model.backbone import load_backbone_weights
    torch.manual_seed(2)
    ref = vgg11_bn(weights=None).features
    net = tiny_net(backbone="vgg11_bn", coords=True, image_size=32)
    assert load_backbone_weights(net.backbone, ref.state_dict(), extra_planes=2) == []
    w = net.backbone.state_dict()["0.weight"]
    assert w.shape[1] == 5 and torch.equal(w[:, :3], ref.state_dict()["0.weight"])
    assert float(w[:, 3:].abs().max()) == 0
    gray = tiny_net(backbone="vgg11_bn", coords=True, color="gray1", image_size=32)
    load_backbone_weights(gray.backbone, ref.state_dict(), extra_planes=2)
    g = gray.backbone.state_dict()["0.weight"]
    assert g.shape[1] == 3 and torch.allclose(g[:, :1], ref.state_dict()["0.weight"].sum(1, True))
