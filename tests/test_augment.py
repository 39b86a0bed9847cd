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
