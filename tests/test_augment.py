"""Training-time augmentation: shapes, masks, reproducibility, and exact mirroring."""

from __future__ import annotations

import pytest
import torch

from grasp_demo.model import AugmentConfig, augment_batch
from grasp_demo.model.augment import geometric, view_subsets, zoom_grid

OFF = dict(brightness=0.0, contrast=0.0, gamma=0.0, noise=0.0, blur=0.0, shift=0.0, scale=0.0)


def _views(B=3, V=4, S=16):
    g = torch.Generator().manual_seed(5)
    return torch.rand(B, V, 1, S, S, generator=g), torch.tensor(
        [[1, 1, 1, 1], [1, 1, 0, 0], [1, 0, 0, 0]], dtype=torch.bool)[:B, :V]


def test_augment_keeps_shapes_range_and_padding_and_is_reproducible():
    views, mask = _views()
    a = augment_batch(views, mask, AugmentConfig(), torch.Generator().manual_seed(1))
    b = augment_batch(views, mask, AugmentConfig(), torch.Generator().manual_seed(1))
    assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1])
    out, new_mask = a
    assert out.shape == views.shape and new_mask.shape == mask.shape
    assert float(out.min()) >= 0 and float(out.max()) <= 1
    assert bool((out[~new_mask] == 0).all())  # dropped and padded views are zeros
    assert bool((new_mask.sum(1) >= 1).all()) and bool((new_mask.sum(1) <= mask.sum(1)).all())


def test_view_subsets_only_keep_real_views():
    _, mask = _views()
    for seed in range(20):
        order, new_mask = view_subsets(mask, AugmentConfig(), torch.Generator().manual_seed(seed))
        kept = order.gather(1, torch.arange(4).repeat(3, 1))[new_mask.nonzero(as_tuple=True)]
        rows = new_mask.nonzero(as_tuple=True)[0]
        assert bool(mask[rows, kept].all())


def test_view_subsets_max_views_caps_the_random_subsets_not_the_whole_scenes():
    mask = torch.ones(400, 6, dtype=torch.bool)
    g = torch.Generator().manual_seed(0)
    _, capped = view_subsets(mask, AugmentConfig(p_all_views=0.2, max_views=3), g)
    n = capped.sum(1)
    assert set(n.tolist()) == {1, 2, 3, 6}  # 1..3 at random, or all six
    assert 0.1 < float((n == 6).float().mean()) < 0.3
    _, full = view_subsets(mask, AugmentConfig(p_all_views=0.0), torch.Generator().manual_seed(0))
    assert set(full.sum(1).tolist()) == {1, 2, 3, 4, 5, 6}
    # the default draws as before the cap existed: any count up to the scene's views
    a = view_subsets(mask, AugmentConfig(), torch.Generator().manual_seed(1))
    b = view_subsets(mask, AugmentConfig(max_views=6), torch.Generator().manual_seed(1))
    assert all(bool(torch.equal(x, y)) for x, y in zip(a, b))


def test_hflip_mirrors_whole_views_and_nothing_else():
    views, mask = _views()
    x = views[mask]
    flipped = geometric(x, AugmentConfig(**OFF, hflip=1.0), torch.Generator().manual_seed(0))
    assert torch.allclose(flipped, x.flip(-1), atol=1e-6)
    same = geometric(x, AugmentConfig(**OFF, hflip=0.0), torch.Generator().manual_seed(0))
    assert torch.allclose(same, x, atol=1e-6)
    half = geometric(x, AugmentConfig(**OFF, hflip=0.5), torch.Generator().manual_seed(0))
    mirrored = [bool(torch.allclose(h, v.flip(-1), atol=1e-6)) for h, v in zip(half, x)]
    kept = [bool(torch.allclose(h, v, atol=1e-6)) for h, v in zip(half, x)]
    assert all(m or k for m, k in zip(mirrored, kept)) and any(mirrored) and any(kept)


@pytest.mark.parametrize("H,W", [(128, 128), (5, 7)])
def test_zoom_grid_is_affine_grid_without_the_rotation(H, W):
    import torch.nn.functional as F
    g = torch.Generator().manual_seed(1)
    scale, shift = 0.9 + 0.2 * torch.rand(6, generator=g), torch.rand(6, 2, generator=g) - 0.5
    theta = torch.zeros(6, 2, 3)
    theta[:, 0, 0] = theta[:, 1, 1] = scale
    theta[:, :, 2] = shift
    ref = F.affine_grid(theta, [6, 1, H, W], align_corners=False)
    assert torch.allclose(zoom_grid(scale, shift, H, W), ref, atol=1e-6)


def test_gaussian_blur_with_zero_sigma_is_the_identity_and_blurs_otherwise():
    from grasp_demo.model.augment import gaussian_blur
    x = torch.rand(3, 1, 12, 12, generator=torch.Generator().manual_seed(2))
    assert gaussian_blur(x, torch.zeros(3)) is x  # nothing blurred: skipped
    mixed = gaussian_blur(x, torch.tensor([0.0, 1.0, 0.0]))
    assert torch.equal(mixed[0], x[0]) and torch.equal(mixed[2], x[2])  # exact, not skipped
    assert not torch.allclose(mixed[1], x[1]) and abs(float(mixed[1].mean() - x[1].mean())) < 0.05


# --------------------------------------------------------------------------- by stream


def _rendered(n_scenes=2):
    """Views as the generator renders them (B, 6, 1, 128, 128) in [0, 1], all real."""
    from grasp_demo.data.generate import make_scene
    from grasp_demo.world.sampler import SamplerOptions
    views = [torch.from_numpy(make_scene(3, i, options=SamplerOptions(jitter=True))[1])
             for i in range(n_scenes)]
    x = torch.stack(views).unsqueeze(2).float() / 255
    return x, torch.ones(x.shape[:2], dtype=torch.bool)


def _stream_net(middle=0):
    from grasp_demo.model import GraspNet, GraspNetConfig
    return GraspNet(GraspNetConfig(fovea=24, context_size=32, resize_first=True, middle=middle))


@pytest.mark.parametrize("middle", [0, 64])
def test_augment_streams_geometry_is_grid_sample_then_the_streams_crops_and_resizes(middle):
    """Mirroring, zoom and shift as separable matrices on each stream's window give what
    grid_sample on the whole view and then the model's crop and resize give."""
    from grasp_demo.model.augment import _kept_views, augment_streams
    net, (views, mask) = _stream_net(middle), _views(B=3, V=4, S=128)
    cfg = AugmentConfig(**{**OFF, "shift": 0.03, "scale": 0.06, "hflip": 0.5})
    g1, g2 = torch.Generator().manual_seed(3), torch.Generator().manual_seed(3)
    x, mask1 = _kept_views(views, mask, cfg, g1)
    want = net.stream_inputs(geometric(x, cfg, g1))
    got, mask2 = augment_streams(views, mask, cfg, g2, net)
    assert torch.equal(mask1, mask2) and len(got) == len(want) == (3 if middle else 2)
    for a, b in zip(got, want):
        assert a.shape == b.shape
        assert torch.allclose(a, b, atol=1e-5)
    # and something moved: these are not the unperturbed streams
    assert not torch.allclose(got[1], net.stream_inputs(x)[1], atol=1e-3)


def test_augment_streams_photometry_matches_the_whole_view_path_within_a_gray_level():
    """On the crop the per-pixel maps are exact; on the resized whole view the gamma after the
    resize and the mean taken there differ by far less than a gray level at the shipped ranges."""
    from grasp_demo.model.augment import (
        _kept_views,
        apply_photometric,
        augment_streams,
        draw_photometric,
    )
    net, (views, mask) = _stream_net(), _rendered()
    cfg = AugmentConfig(blur=0.0, noise=0.0, scale=0.02, hflip=0.5, gamma=0.1, contrast=0.1)
    g1, g2 = torch.Generator().manual_seed(4), torch.Generator().manual_seed(4)
    x, _ = _kept_views(views, mask, cfg, g1)
    y = geometric(x, cfg, g1)
    whole = apply_photometric(y, draw_photometric(x.shape[0], cfg, g1), g1)
    want = net.stream_inputs(whole)
    got, _ = augment_streams(views, mask, cfg, g2, net)
    worst = [float((a - b).abs().max()) * 255 for a, b in zip(got, want)]  # in gray levels
    mean = float((got[0] - want[0]).abs().mean()) * 255
    assert worst[1] < 0.05, worst  # the crop: exact but for the mean, taken on the context
    assert worst[0] < 2.0 and mean < 0.05, (worst, mean)  # the resized view: a level or two
    assert not torch.allclose(want[1], net.stream_inputs(y)[1], atol=2 / 255)  # it did perturb


def test_resize_noise_gain_is_the_std_white_noise_keeps_through_the_resize():
    import torch.nn.functional as F

    from grasp_demo.model.augment import resize_matrix, resize_noise_gain
    noise = torch.randn(64, 1, 128, 128, generator=torch.Generator().manual_seed(0))
    for side, dst in [(128, 32), (64, 32)]:
        y = F.interpolate(noise[..., :side, :side], size=(dst, dst), mode="bilinear",
                          antialias=True, align_corners=False)
        assert abs(float(y.std()) / resize_noise_gain(side, dst) - 1) < 0.03
        img = torch.rand(2, 1, side, side)
        r = resize_matrix(side, dst)
        resized = F.interpolate(img, size=(dst, dst), mode="bilinear", antialias=True,
                                align_corners=False)
        assert torch.allclose(r @ img[:, 0] @ r.t(), resized[:, 0], atol=1e-5)
    assert resize_noise_gain(24, 24) == 1.0


def test_augment_streams_noise_has_the_configured_std_on_the_crop():
    from grasp_demo.model.augment import augment_streams
    net = _stream_net()
    views = torch.full((8, 6, 1, 128, 128), 0.5)
    cfg = AugmentConfig(**{**OFF, "noise": 0.04, "p_all_views": 1.0})
    (ctx, fov), _ = augment_streams(views, torch.ones(8, 6, dtype=torch.bool), cfg,
                                    torch.Generator().manual_seed(0), net)
    # sigma ~ U(0, 0.04) a view: E[sigma^2] = 0.04^2 / 3
    assert abs(float((fov - 0.5).pow(2).mean()) / (0.04 ** 2 / 3) - 1) < 0.25
    assert float((ctx - 0.5).std()) < 0.25 * float((fov - 0.5).std())  # resized: averaged down


def test_streams_supported_only_for_gray_windows_without_blur():
    from grasp_demo.model.augment import augment_streams, streams_supported
    cfg = AugmentConfig(blur=0.0)
    assert streams_supported(cfg, True, False)
    assert not streams_supported(cfg, False, False)  # colours the full view first
    assert not streams_supported(cfg, True, True)  # the patch stem reads the coloured view
    assert not streams_supported(AugmentConfig(), True, False)  # blur 1.3 by default
    views, mask = _views(S=128)
    with pytest.raises(ValueError, match="does not blur"):
        augment_streams(views, mask, AugmentConfig(), torch.Generator(), _stream_net())
