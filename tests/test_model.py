"""GraspNet modules: shapes, the input stage, view pooling, padding and permutation invariance."""

from __future__ import annotations

import math

import pytest
import torch
from model_support import tiny_config, tiny_net

from grasp_demo.model import GraspNetConfig, Targets, ViewPool, pack_targets, scene_targets
from grasp_demo.model.backbone import (
    PseudoColor,
    TableLookup,
    build_backbone,
    make_layers,
    out_channels,
)
from grasp_demo.model.config import ConfigError
from grasp_demo.model.vocab import BOS_ID, EOS_ID, MAX_STEPS, PAD_ID, VocabError, encode

TARGETS = [scene_targets(["reach:top", "close:power"], None),
           scene_targets(None, {"reach:top slide:edge edge-grasp": 0.75,
                                "reach:top flip close:pinch": 0.25})]


@pytest.mark.parametrize("color", ["learned", "replicate", "gray1"])
@pytest.mark.parametrize("pool", ["max", "mean"])
@pytest.mark.parametrize("seed_mode,merge", [("input", True), ("input", False), ("state", True)])
def test_forward_shapes_and_loss(color, pool, seed_mode, merge):
    net = tiny_net(color=color, pool=pool, seed_mode=seed_mode, merge=merge)
    views = torch.rand(2, 4, 1, 32, 32)
    mask = torch.tensor([[1, 1, 1, 1], [1, 1, 0, 0]], dtype=torch.bool)
    tokens, index, weights = pack_targets(TARGETS)
    assert tokens.shape == (3, MAX_STEPS + 1) and index.tolist() == [0, 1, 1]
    dims, known = torch.zeros(2, 6), torch.ones(2, 6, dtype=torch.bool)
    logits, loss = net(views, mask, Targets(tokens, index, weights, dims, known))
    assert logits.shape == (3, MAX_STEPS, 12)
    assert torch.isfinite(loss) and loss.item() > 0
    (maps,) = net.view_features(views, mask)  # one stream without a fovea
    assert maps.shape[:2] == (2, 4) and bool((maps[1, 2:] == 0).all())
    loss.backward()
    assert all(p.grad is not None for p in net.parameters() if p.requires_grad)


def test_loss_is_expected_nll_over_the_valid_set():
    net = tiny_net().eval()
    views, mask = torch.rand(1, 2, 1, 32, 32), torch.ones(1, 2, dtype=torch.bool)
    tokens, index, weights = pack_targets([TARGETS[1]])
    _, loss = net(views, mask, Targets(tokens, index, weights))
    single = [net(views, mask, Targets(tokens[i:i + 1]))[1] for i in range(2)]
    assert loss.item() == pytest.approx(0.75 * single[0].item() + 0.25 * single[1].item(), rel=1e-5)


def test_geometry_targets_round_trip():
    from grasp_demo.model.geometry import decode_geometry, encode_scene
    scene = {"w": 0.05, "l": 0.2, "h": 0.01, "e": 0.1, "g": None}
    t, known = encode_scene(scene)
    assert known == [True] * 5 + [False] and t[4] == 0.0
    assert all(-1 <= x <= 1 for x in t)
    t2, _ = encode_scene({**scene, "g": 0.07})
    z = torch.tensor([t2[:4] + [10.0, t2[5]]])
    back = decode_geometry(z)[0]
    assert back["w"] == pytest.approx(0.05) and back["g"] == pytest.approx(0.07)
    assert encode_scene(None)[1] == [False] * 6


def test_predicate_targets_follow_the_rules_of_section_4():
    from grasp_demo.model.geometry import PREDICATES, encode_scene, predicate_targets
    from grasp_demo.spec import K
    scenes = [{"w": 0.04, "l": 0.045, "h": 0.058, "e": 0.25, "g": 0.1},  # small, tall-ish, wall
              {"w": 0.2, "l": 0.3, "h": 0.02, "e": 0.1, "g": None}, None]  # wide flat, unknown
    rows = [encode_scene(s) for s in scenes]
    soft, ok = predicate_targets(torch.tensor([r[0] for r in rows]),
                                 torch.tensor([r[1] for r in rows]))
    at = {p: i for i, p in enumerate(PREDICATES)}
    assert soft.shape == ok.shape == (3, len(PREDICATES))
    assert ok[:2].all() and not ok[2].any()
    assert soft[0, at[("h", K.H)]] > 0.99 and soft[1, at[("h", K.H)]] < 0.01
    assert soft[0, at[("w", K.A)]] < 0.01 and soft[1, at[("w", K.A)]] > 0.99
    assert soft[0, at[("l", K.SMALL)]] == pytest.approx(torch.sigmoid(torch.tensor(
        math.log(0.9) / 0.03)).item(), abs=1e-4)  # 10 % below the threshold
    assert soft[0, at[("h/w", K.RATIO)]] < 0.5 < soft[0, at[("h", K.SMALL)]]  # 0.058 < 1.5 * 0.04
    assert soft[0, at[("g", K.D)]] < 0.01 and soft[1, at[("g", K.D)]] == 1.0  # no wall: none near


def test_predicate_loss_is_part_of_the_loss_and_trains_its_head():
    views, mask = torch.rand(2, 2, 1, 32, 32), torch.ones(2, 2, dtype=torch.bool)
    tokens, index, weights = pack_targets(TARGETS)
    dims, known = torch.zeros(2, 6), torch.ones(2, 6, dtype=torch.bool)
    losses = []
    for w in (0.0, 1.0):
        net = tiny_net(predicate_weight=w).eval()
        _, loss = net(views, mask, Targets(tokens, index, weights, dims, known))
        losses.append(loss)
    assert (tiny_net().predicates is None) and losses[1].item() > losses[0].item()
    losses[1].backward()
    assert net.predicates.weight.grad.abs().sum() > 0


def test_view_aux_loss_is_the_aux_loss_of_every_view_read_alone():
    torch.manual_seed(1)
    views = torch.rand(2, 3, 1, 32, 32)
    mask = torch.tensor([[1, 0, 1], [1, 1, 1]], dtype=torch.bool)
    tokens, index, weights = pack_targets(TARGETS)
    dims, known = torch.randn(2, 6) * 0.5, torch.ones(2, 6, dtype=torch.bool)
    known[0, 5] = False  # scene 0 has no wall distance
    net = tiny_net(predicate_weight=1.0, view_aux_weight=0.5).eval()
    _, loss = net(views, mask, Targets(tokens, index, weights, dims, known))
    net.config.view_aux_weight = 0.0
    _, pooled_only = net(views, mask, Targets(tokens, index, weights, dims, known))
    one = torch.ones(1, 1, dtype=torch.bool)
    real = mask.nonzero().tolist()  # (scene, view) of the 5 real views
    single = torch.cat([net.encode(views[b:b + 1, v:v + 1], one) for b, v in real])
    of = [b for b, _ in real]
    expected = net.add_aux_losses(torch.zeros(()), single, dims[of], known[of], 0.5)
    assert expected.item() > 0
    assert (loss - pooled_only).item() == pytest.approx(expected.item(), rel=1e-4, abs=1e-6)
    with pytest.raises(ConfigError, match="view_aux_weight"):
        tiny_config(aux_weight=0.0, predicate_weight=0.0, view_aux_weight=0.5)
    with pytest.raises(ConfigError, match="view_aux_weight"):
        tiny_config(view_aux_weight=-1.0)


def test_pseudocolor_starts_close_to_copying_gray():
    mean, std = (0.485, 0.456, 0.406), (0.229, 0.224, 0.225)
    stage = PseudoColor(mean, std)
    x = torch.randint(0, 256, (2, 1, 8, 8)).float() / 255
    rgb = stage(x) * torch.tensor(std).view(1, 3, 1, 1) + torch.tensor(mean).view(1, 3, 1, 1)
    assert rgb.shape == (2, 3, 8, 8)
    assert (rgb - x).abs().max().item() < 0.08
    rgb.sum().backward()
    assert stage.expand.weight.grad.abs().sum() > 0 and stage.mix.weight.grad.abs().sum() > 0


def test_table_lookup_matches_indexing_values_and_gradients():
    g = torch.Generator().manual_seed(0)
    table = torch.randn(256, 3, generator=g, dtype=torch.float64, requires_grad=True)
    idx = torch.randint(0, 256, (4, 9, 7), generator=g)
    idx[0, 0, :3] = 17  # repeated levels: their gradients must add up
    out = TableLookup.apply(table, idx)
    ref = table.t()[:, idx].transpose(0, 1)  # plain indexing, autograd's own backward
    assert out.shape == ref.shape == (4, 3, 9, 7) and torch.equal(out, ref)
    assert out.is_contiguous(memory_format=torch.channels_last)
    up = torch.randn(out.shape, generator=g, dtype=torch.float64)
    (got,) = torch.autograd.grad(out, table, up)
    (want,) = torch.autograd.grad(ref, table, up)
    assert torch.allclose(got, want) and got[17].abs().sum() > 0
    assert torch.autograd.gradcheck(lambda t: TableLookup.apply(t, idx), (table,))


def test_builder_takes_input_channels_and_strides():
    f = make_layers(["S8", "M", 16], in_channels=1)
    assert f(torch.rand(2, 1, 32, 32)).shape == (2, 16, 8, 8) and out_channels(f) == 16
    for name in ("compact", "deep", "fine"):
        assert build_backbone(name)(torch.rand(1, 3, 128, 128)).shape == (1, 256, 8, 8)
    for name, widths in (("deep", [32, 64, 64, 128, 128, 256, 256]),
                         ("fine", [32, 32, 64, 64, 128, 128, 256, 256]),
                         ("compact_w75", [24, 48, 96, 96, 192]),
                         ("compact_w50", [16, 32, 64, 64, 128])):
        convs = [m for m in build_backbone(name).modules() if isinstance(m, torch.nn.Conv2d)]
        assert [c.out_channels for c in convs] == widths
    # the narrower compacts keep its map sizes and strides, with fewer channels
    assert build_backbone("compact_w50")(torch.rand(1, 3, 128, 128)).shape == (1, 128, 8, 8)
    net = tiny_net(backbone="compact_w50", fovea=16, context_size=16)
    views, mask = torch.rand(2, 3, 1, 32, 32), torch.ones(2, 3, dtype=torch.bool)
    assert net.encode(views, mask).shape == (2, net.config.embed_dim)


def test_fovea_stream_reads_the_centre_at_full_resolution():
    from grasp_demo.model.backbone import stride_free
    assert stride_free(["S32", "M", 64]) == [32, "M", 64]
    assert build_backbone("compact", full_resolution=True)(torch.rand(1, 3, 64, 64)).shape == (
        1, 256, 8, 8)  # a 64 px crop ends at the 8 x 8 of the whole 128 px view
    net = tiny_net(fovea=16, context_size=16)
    assert net.windows(32) == [(0, 32), (8, 16)]
    views = torch.rand(2, 4, 1, 32, 32)
    mask = torch.tensor([[1, 1, 1, 1], [1, 1, 0, 0]], dtype=torch.bool)
    whole, centre = net.eval().view_features(views, mask)
    assert whole.shape == (2, 4, 16, 2, 2) and centre.shape == (2, 4, 16, 4, 4)  # 16 px context
    assert bool((centre[1, 2:] == 0).all())
    edited = views.clone()
    edited[..., :8, :] = torch.rand(2, 4, 1, 8, 32)  # outside the crop: only the context sees it
    with torch.no_grad():
        w2, c2 = net.view_features(edited, mask)
        assert torch.equal(c2, centre) and not torch.allclose(w2, whole)
        edited[..., 12:20, 12:20] = 1.0  # inside it
        assert not torch.allclose(net.view_features(edited, mask)[1], centre)
        perm = [2, 0, 3, 1]
        assert torch.allclose(net.encode(views[:1], mask[:1]),
                              net.encode(views[:1, perm], mask[:1]), atol=1e-6)
    net.train()
    tokens, index, weights = pack_targets(TARGETS)
    _, loss = net(views, mask, Targets(tokens, index, weights, torch.zeros(2, 6),
                                       torch.ones(2, 6, dtype=torch.bool)))
    loss.backward()
    assert all(p.grad is not None for p in net.parameters())
    assert net.head.proj[0].in_features == 2 * 16 * 2 * 2  # two streams, 16 channels, 2 x 2 grid
    again = GraspNetConfig.from_dict(net.config.to_dict())
    assert (again.fovea, again.context_size) == (16, 16)
    for bad in (dict(fovea=16, backbone="vgg11_bn"), dict(fovea=64), dict(context_size=8)):
        with pytest.raises(ConfigError, match="fovea|context_size"):
            tiny_config(**bad)


def test_patch_conv_is_a_strided_conv_in_values_and_gradients():
    import torch.nn.functional as F

    from grasp_demo.model.backbone import PatchConv
    torch.manual_seed(0)
    conv = PatchConv(3, 8, 4)
    for x in (torch.randn(2, 3, 16, 16), torch.randn(2, 3, 16, 16).to(
            memory_format=torch.channels_last), torch.randn(1, 3, 18, 17)):
        x.requires_grad_(True)
        out = conv(x)
        ref = F.conv2d(x, conv.weight, stride=4)
        assert out.shape == ref.shape and torch.allclose(out, ref, atol=1e-5)
        g = torch.randn_like(out)
        got = torch.autograd.grad(out, (x, conv.weight), g)
        want = torch.autograd.grad(ref, (x, conv.weight), g)
        assert all(torch.allclose(a, b, atol=1e-4) for a, b in zip(got, want))


def test_patch_stem_reads_the_whole_view_at_full_resolution():
    from grasp_demo.model.backbone import PatchConv
    net = tiny_net(fovea=16, context_size=16, context_stem="patch").eval()
    assert net.config.patch == 4 and isinstance(net.backbone[0], PatchConv)  # 2 x 32 / 16
    assert net.windows(32) == [(0, 32), (8, 16)] and not net.streams()[0][2]
    views = torch.rand(2, 3, 1, 32, 32)
    mask = torch.tensor([[1, 1, 1], [1, 0, 0]], dtype=torch.bool)
    with torch.no_grad():
        whole, centre = net.view_features(views, mask)
        ref = tiny_net(fovea=16, context_size=16).eval().view_features(views, mask)
        assert whole.shape == ref[0].shape and centre.shape == ref[1].shape  # same map sizes
        assert torch.allclose(whole[mask], net.backbone(net.color(views[mask])), atol=1e-6)
    # A one-pixel checkerboard and a flat gray of its mean level: the antialiased resize to the
    # context size makes them one image, the patch stem tells them apart.
    ii = torch.arange(32)
    board = torch.where((ii[:, None] + ii[None, :]) % 2 == 0, 0.0, 254 / 255)
    pair = (board.expand(1, 2, 1, 32, 32), torch.full((1, 2, 1, 32, 32), 127 / 255))
    both = torch.ones(1, 2, dtype=torch.bool)
    for stem, same in (("resize", True), ("patch", False)):
        model = tiny_net(color="replicate", fovea=16, context_size=16, context_stem=stem).eval()
        with torch.no_grad():
            a, b = (model.view_features(v, both)[0] for v in pair)
        assert torch.allclose(a, b, atol=0.01) == same, stem
    net.train()
    tokens, index, weights = pack_targets(TARGETS)
    _, loss = net(views, mask, Targets(tokens, index, weights))
    loss.backward()
    assert all(p.grad is not None for p in net.backbone.parameters())
    assert net.color.mix.weight.grad is not None
    assert GraspNetConfig.from_dict(net.config.to_dict()).context_stem == "patch"
    assert GraspNetConfig.from_dict({k: v for k, v in net.config.to_dict().items()
                                     if k != "context_stem"}).context_stem == "resize"
    for bad in (dict(context_stem="patch"), dict(context_stem="patch", context_size=20),
                dict(context_stem="patch", context_size=32),
                dict(context_stem="patch", context_size=16, backbone="vgg11_bn"),
                dict(context_stem="conv", context_size=16)):
        with pytest.raises(ConfigError, match="context_stem"):
            tiny_config(**bad)


@pytest.mark.parametrize("resize_first", [False, True])
def test_middle_stream_reads_the_centre_crop_at_the_context_size(resize_first):
    import torch.nn.functional as F
    net = tiny_net(seed=5, fovea=16, context_size=16, middle=24, resize_first=resize_first).eval()
    assert net.windows(32) == [(0, 32), (8, 16), (4, 24)]
    views = torch.rand(2, 3, 1, 32, 32)
    mask = torch.tensor([[1, 1, 1], [1, 0, 0]], dtype=torch.bool)
    with torch.no_grad():
        whole, centre, middle = net.view_features(views, mask)
        assert middle.shape == whole.shape == (2, 3, 16, 2, 2) and centre.shape[-1] == 4
        assert bool((middle[1, 1:] == 0).all())
        crop = views[mask][..., 4:28, 4:28]
        def small(t):
            return F.interpolate(t, size=(16, 16), mode="bilinear", antialias=True,
                                 align_corners=False)
        expect = net.middle(net.color(small(crop)) if resize_first else small(net.color(crop)))
        assert torch.allclose(middle[mask], expect, atol=1e-6)
        edited = views.clone()
        edited[..., :4, :] = 0.5  # outside the middle crop: only the whole view sees it
        w2, c2, m2 = net.view_features(edited, mask)
        assert torch.equal(m2, middle) and torch.equal(c2, centre) and not torch.allclose(w2, whole)
        edited[..., 4:8, 4:28] = 0.5  # inside the middle crop, outside the fovea
        w3, c3, m3 = net.view_features(edited, mask)
        assert torch.equal(c3, centre) and not torch.allclose(m3, middle)
    assert net.head.proj[0].in_features == 3 * 16 * 2 * 2  # three streams
    net.train()
    tokens, index, weights = pack_targets(TARGETS)
    _, loss = net(views, mask, Targets(tokens, index, weights))
    loss.backward()
    assert all(p.grad is not None for p in net.middle.parameters())
    assert GraspNetConfig.from_dict(net.config.to_dict()).middle == 24
    assert GraspNetConfig.from_dict({"fovea": 16}).middle == 0  # older checkpoints
    for bad in (dict(middle=24), dict(middle=16, context_size=16),
                dict(middle=64, context_size=16)):
        with pytest.raises(ConfigError, match="middle"):
            tiny_config(**bad)


def test_resize_first_colours_the_resized_view_and_leaves_the_fovea_as_it_was():
    import torch.nn.functional as F
    ref = tiny_net(seed=3, fovea=16, context_size=16).eval()
    net = tiny_net(seed=4, fovea=16, context_size=16, resize_first=True).eval()
    net.load_state_dict(ref.state_dict())  # the same parameters: only the order differs
    with torch.no_grad():
        net.color.mix.weight.normal_()  # a tone curve far from linear, so the order shows
        ref.color.mix.weight.copy_(net.color.mix.weight)
        views, mask = torch.rand(2, 3, 1, 32, 32), torch.tensor([[1, 1, 1], [1, 0, 0]]).bool()
        (w_ref, c_ref), (w, c) = ref.view_features(views, mask), net.view_features(views, mask)
        assert torch.allclose(c, c_ref, atol=1e-6)  # colour-then-crop == crop-then-colour
        assert not torch.allclose(w, w_ref, atol=1e-3)
        small = F.interpolate(views[mask], size=(16, 16), mode="bilinear", antialias=True,
                              align_corners=False)
        assert torch.allclose(w[mask], net.backbone(net.color(small)), atol=1e-6)
    net.train()
    tokens, index, weights = pack_targets(TARGETS)
    _, loss = net(views, mask, Targets(tokens, index, weights))
    loss.backward()
    assert float(net.color.mix.weight.grad.abs().sum()) > 0  # the colouring still learns
    assert GraspNetConfig.from_dict(net.config.to_dict()).resize_first
    assert not GraspNetConfig.from_dict({"fovea": 16}).resize_first  # older checkpoints
    with pytest.raises(ConfigError, match="coords"):
        tiny_config(resize_first=True, coords=True)


def test_config_errors_list_the_choices():
    with pytest.raises(ConfigError, match="max"):
        GraspNetConfig(pool="median")
    assert GraspNetConfig.from_dict(GraspNetConfig(pool="mean").to_dict()).pool == "mean"


def test_view_pool_contract():
    pool = ViewPool("max")
    x = torch.randn(2, 3, 4, 2, 2)
    mask = torch.tensor([[1, 1, 1], [1, 0, 0]], dtype=torch.bool)
    out = pool(x, mask)
    assert torch.equal(out[0], x[0].amax(dim=0)) and torch.equal(out[1], x[1, 0])
    with pytest.raises(ValueError):
        pool(x, mask[:, :2])
    with pytest.raises(ValueError):
        pool(x, torch.zeros(2, 3, dtype=torch.bool))
    mean = ViewPool("mean")(x, mask)
    assert torch.allclose(mean[1], x[1, 0])
    share = pool.share(x.clamp(min=0), mask)
    assert torch.allclose(share.sum(dim=1), torch.ones(2)) and share[1, 1:].sum() == 0


@pytest.mark.parametrize("pool", ["max", "mean"])
def test_permuting_views_leaves_the_output_unchanged(pool):
    from grasp_demo.model import LSTMStepper, beam_search
    net = tiny_net(pool=pool).eval()
    views, mask = torch.rand(1, 6, 1, 32, 32), torch.ones(1, 6, dtype=torch.bool)
    perm = torch.tensor([3, 0, 5, 1, 4, 2])
    with torch.no_grad():
        a, b = net.encode(views, mask), net.encode(views[:, perm], mask)
        assert torch.allclose(a, b, atol=1e-6)
        ha = beam_search(LSTMStepper(net.decoder, a), 1, 3)[0]
        hb = beam_search(LSTMStepper(net.decoder, b), 1, 3)[0]
    assert [h.ids for h in ha] == [h.ids for h in hb]


@pytest.mark.parametrize("streams", [dict(), dict(fovea=16),
                                     dict(fovea=16, context_size=16, middle=24)])
def test_mirror_averaging_is_the_mean_of_both_passes_and_mirror_invariant(streams):
    net = tiny_net(**streams).eval()
    views = torch.rand(2, 4, 1, 32, 32)
    mask = torch.tensor([[True] * 4, [True, True, False, False]])
    with torch.no_grad():
        plain, flipped = net.encode(views, mask), net.encode(views.flip(-1), mask)
        both = net.encode(views, mask, mirror=True)
        assert not torch.allclose(plain, flipped, atol=1e-4)  # the net itself is not symmetric
        assert torch.allclose(both, (plain + flipped) / 2, atol=1e-6)
        assert torch.allclose(both, net.encode(views.flip(-1), mask, mirror=True), atol=1e-6)
        # padded views stay inert: the second scene's answer is that of its two real views
        assert torch.allclose(both[1:], net.encode(views[1:, :2], mask[1:, :2], mirror=True),
                              atol=1e-6)


@pytest.mark.parametrize("V", list(range(1, 13)))
def test_any_number_of_views_and_padding_is_inert(V):
    net = tiny_net().eval()
    views = torch.rand(1, V, 1, 32, 32)
    with torch.no_grad():
        alone = net.encode(views, torch.ones(1, V, dtype=torch.bool))
        padded = torch.cat([views, torch.rand(1, 12 - V, 1, 32, 32)], dim=1)
        mask = torch.arange(12)[None] < V
        assert torch.allclose(alone, net.encode(padded, mask), atol=1e-6)


def test_encode_rejects_bad_tokens():
    assert encode(["reach:top", "fail"]) == [BOS_ID, 3, 11, EOS_ID]
    for bad in (["grab"], ["<pad>"], [], ["reach:top"] * 9):
        with pytest.raises(VocabError):
            encode(bad)
    assert PAD_ID == 0


def test_coordinate_planes_and_head_max_options():
    from grasp_demo.model.backbone import coordinate_planes
    x = torch.zeros(2, 3, 4, 5)
    y = coordinate_planes(x)
    assert y.shape == (2, 5, 4, 5)
    assert y[0, 3, 0].tolist() == pytest.approx([-1, -0.5, 0, 0.5, 1])  # columns
    assert y[1, 4, :, 2].tolist() == pytest.approx([-1, -1 / 3, 1 / 3, 1])  # rows
    plain, rich = tiny_net(), tiny_net(coords=True, head_max=True)
    first = lambda n: [m for m in n.backbone.modules() if isinstance(m, torch.nn.Conv2d)][0]  # noqa
    assert first(plain).in_channels == 3 and first(rich).in_channels == 5
    assert rich.head.proj[0].in_features == plain.head.proj[0].in_features + 16  # + C maxima
    views, mask = torch.rand(2, 3, 1, 32, 32), torch.ones(2, 3, dtype=torch.bool)
    tokens, index, weights = pack_targets(TARGETS)
    _, loss = rich(views, mask, Targets(tokens, index, weights, torch.zeros(2, 6),
                                        torch.ones(2, 6, dtype=torch.bool)))
    loss.backward()
    assert all(p.grad is not None for p in rich.parameters())
    rich.eval()
    with torch.no_grad():  # still independent of the view order
        assert torch.allclose(rich.encode(views, mask), rich.encode(views[:, [2, 0, 1]], mask),
                              atol=1e-6)
    with pytest.raises(ConfigError):
        GraspNetConfig.from_dict({**rich.config.to_dict(), "pool": "median"})
    assert GraspNetConfig.from_dict(plain.config.to_dict()).coords is False


def test_head_loads_checkpoints_written_before_the_head_class():
    """Old checkpoints kept the head as one Sequential (pool, flatten, linear: "head.2.*")."""
    net = tiny_net()
    state = net.state_dict()
    old = {(k.replace("head.proj.0.", "head.2.") if k.startswith("head.proj.0.") else k): v
           for k, v in state.items()}
    assert "head.2.weight" in old and "head.proj.0.weight" not in old
    other = tiny_net(seed=1)
    other.load_state_dict(old)
    assert torch.equal(other.head.proj[0].weight, net.head.proj[0].weight)


@pytest.mark.parametrize("has_bf16_lstm", [False, True])
def test_bf16_autocast_runs_the_lstm_in_fp32_where_onednn_has_no_bf16_lstm(monkeypatch,
                                                                           has_bf16_lstm):
    import grasp_demo.model.net as net_module
    if has_bf16_lstm and not net_module._cpu_has_bf16_lstm():
        pytest.skip("this CPU has no oneDNN bf16 LSTM (no AVX-512 or AMX)")
    monkeypatch.setattr(net_module, "_cpu_has_bf16_lstm", lambda: has_bf16_lstm)
    net = tiny_net().eval()
    views, mask = torch.rand(2, 3, 1, 32, 32), torch.ones(2, 3, dtype=torch.bool)
    tokens, index, weights = pack_targets(TARGETS)
    with torch.no_grad():
        ref, _ = net(views, mask, Targets(tokens, index, weights))
    seen = []
    hook = net.decoder.lstm.register_forward_hook(lambda m, a, out: seen.append(out[0].dtype))
    with torch.autocast("cpu", dtype=torch.bfloat16):
        logits, loss = net(views, mask, Targets(tokens, index, weights))
    hook.remove()
    loss.backward()
    assert set(seen) == {torch.bfloat16 if has_bf16_lstm else torch.float32}
    assert torch.isfinite(loss)
    finite = torch.isfinite(ref)
    assert torch.equal(finite, torch.isfinite(logits))  # the same tokens are allowed
    assert torch.allclose(logits.float()[finite], ref[finite], atol=0.1)
