"""Training-time augmentation for robustness to renderers the model has never seen.

Works on float views (B, V, 1, H, W) in [0, 1] with a (B, V) mask; everything draws from the
generator it is given, so a run is reproducible.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
import torch.nn.functional as F


@dataclass
class AugmentConfig:
    """Ranges of the photometric and geometric perturbations, drawn per view."""

    brightness: float = 0.25     # multiply by U(1 - b, 1 + b)
    contrast: float = 0.3        # scale about the view's mean by U(1 - c, 1 + c)
    gamma: float = 0.35          # x ** exp(U(-g, g))
    noise: float = 0.04          # Gaussian noise with sigma ~ U(0, noise)
    blur: float = 1.3            # Gaussian blur with sigma ~ U(0, blur) px, half of the views
    shift: float = 0.03          # translate by up to this fraction of the size
    scale: float = 0.06          # zoom by U(1 - s, 1 + s) (0.02 tried: docs/model.md)
    hflip: float = 0.0           # mirror a view left-right with this probability (see geometric)
    p_all_views: float = 0.5     # else keep a random number 1..V of views
    shuffle_views: bool = True

    def to_dict(self) -> dict:
        return asdict(self)


def _u(n: int, lo: float, hi: float, g: torch.Generator) -> torch.Tensor:
    return lo + (hi - lo) * torch.rand(n, generator=g)


def photometric(x: torch.Tensor, cfg: AugmentConfig, g: torch.Generator) -> torch.Tensor:
    """x (N, 1, H, W) in [0, 1] -> same shape: brightness, contrast, gamma, blur, noise."""
    N = x.shape[0]
    x = x ** torch.exp(_u(N, -cfg.gamma, cfg.gamma, g)).view(N, 1, 1, 1)
    mean = x.mean(dim=(1, 2, 3), keepdim=True)
    x = (x - mean) * _u(N, 1 - cfg.contrast, 1 + cfg.contrast, g).view(N, 1, 1, 1) + mean
    x = x * _u(N, 1 - cfg.brightness, 1 + cfg.brightness, g).view(N, 1, 1, 1)
    sigma = _u(N, 0.0, cfg.blur, g) * (torch.rand(N, generator=g) < 0.5)
    x = gaussian_blur(x, sigma)
    x = x + torch.randn(x.shape, generator=g) * _u(N, 0.0, cfg.noise, g).view(N, 1, 1, 1)
    return x.clamp(0.0, 1.0)


def gaussian_blur(x: torch.Tensor, sigma: torch.Tensor, radius: int = 3) -> torch.Tensor:
    """Separable blur with a per-image sigma: x (N, 1, H, W), sigma (N,) px (0 = unchanged).

    A zero sigma's kernel is exactly a unit impulse (its other taps underflow to 0), so when no
    image is blurred, x is returned as it is: the same values without the two grouped convolutions
    (about 15 ms of a training step at batch 32, 128 px, with ``--aug blur=0``).
    """
    if not bool((sigma > 0).any()):
        return x
    N = x.shape[0]
    r = torch.arange(-radius, radius + 1, dtype=x.dtype)
    k = torch.exp(-0.5 * (r / sigma.clamp(min=1e-3).view(N, 1)) ** 2)  # (N, 2r+1)
    k = k / k.sum(dim=1, keepdim=True)
    y = x.transpose(0, 1)  # (1, N, H, W): one group per image
    y = F.conv2d(F.pad(y, (radius, radius, 0, 0), mode="replicate"), k.view(N, 1, 1, -1), groups=N)
    y = F.conv2d(F.pad(y, (0, 0, radius, radius), mode="replicate"), k.view(N, 1, -1, 1), groups=N)
    return y.transpose(0, 1)


def geometric(x: torch.Tensor, cfg: AugmentConfig, g: torch.Generator) -> torch.Tensor:
    """Small random zoom and shift (camera jitter beyond the generator's), and mirroring:
    (N, 1, H, W).

    A view mirrored left-right is a view of the scene mirrored in the plane x = 0 (the camera at
    azimuth -phi, the light mirrored too). That scene has the same w, l, h, e and g, hence the
    same label (§4), so mirroring any subset of a scene's views keeps the label exact.
    """
    N = x.shape[0]
    if cfg.hflip > 0:
        flip = (torch.rand(N, generator=g) < cfg.hflip).view(N, 1, 1, 1)
        x = torch.where(flip, x.flip(-1), x)
    s = _u(N, 1 - cfg.scale, 1 + cfg.scale, g)
    t = (torch.rand(N, 2, generator=g) * 2 - 1) * 2 * cfg.shift
    return F.grid_sample(x, zoom_grid(1 / s, t, x.shape[-2], x.shape[-1]), mode="bilinear",
                         padding_mode="border", align_corners=False)


def zoom_grid(scale: torch.Tensor, shift: torch.Tensor, H: int, W: int) -> torch.Tensor:
    """``F.affine_grid`` of the axis-aligned maps x -> scale * x + shift (no rotation), built by
    broadcasting: scale (N,), shift (N, 2) -> grid (N, H, W, 2), align_corners=False.

    The same grid as ``affine_grid`` with theta = [[scale, 0, shift_x], [0, scale, shift_y]],
    without its (N, H * W, 3) x (N, 3, 2) batched matrix product, which was the costliest op of
    the augmentation (about 16 ms of a 260 ms training step at batch 32, 128 px).
    """
    xs = (torch.arange(W, dtype=scale.dtype) * 2 + 1) / W - 1  # pixel centres in [-1, 1]
    ys = (torch.arange(H, dtype=scale.dtype) * 2 + 1) / H - 1
    N = scale.shape[0]
    gx = scale.view(N, 1, 1) * xs.view(1, 1, W) + shift[:, 0].view(N, 1, 1)  # (N, 1, W)
    gy = scale.view(N, 1, 1) * ys.view(1, H, 1) + shift[:, 1].view(N, 1, 1)  # (N, H, 1)
    return torch.stack(torch.broadcast_tensors(gx, gy), dim=-1)  # (N, H, W, 2)


def view_subsets(mask: torch.Tensor, cfg: AugmentConfig, g: torch.Generator
                 ) -> tuple[torch.Tensor, torch.Tensor]:
    """Random view order and count per scene: mask (B, V) -> (order (B, V) long, new mask (B, V)).

    Gather views with ``order`` then apply the new mask; kept views come first.
    """
    B, V = mask.shape
    keys = torch.rand(B, V, generator=g) if cfg.shuffle_views else torch.arange(V).repeat(B, 1)
    keys = keys.float().masked_fill(~mask, float("inf"))  # real views first, in random order
    order = keys.argsort(dim=1)
    n_real = mask.sum(dim=1)
    keep = torch.ceil(torch.rand(B, generator=g) * n_real).long().clamp(min=1)
    keep = torch.where(torch.rand(B, generator=g) < cfg.p_all_views, n_real, keep)
    new_mask = torch.arange(V).unsqueeze(0) < keep.unsqueeze(1)
    return order, new_mask


def augment_batch(views: torch.Tensor, mask: torch.Tensor, cfg: AugmentConfig,
                  g: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    """views (B, V, 1, H, W) float, mask (B, V) -> augmented views and mask, same shapes."""
    order, mask = view_subsets(mask, cfg, g)
    idx = order.view(*order.shape, 1, 1, 1).expand_as(views)
    views = views.gather(1, idx)
    x = views[mask]  # (N, 1, H, W), only the kept views are worth augmenting
    x = photometric(geometric(x, cfg, g), cfg, g)
    out = torch.zeros_like(views)
    out[mask] = x
    return out, mask
