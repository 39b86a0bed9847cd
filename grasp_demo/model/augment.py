"""Training-time augmentation for robustness to renderers the model has never seen.

Works on float views (B, V, 1, H, W) in [0, 1] with a (B, V) mask; everything draws from the
generator it is given, so a run is reproducible.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from functools import lru_cache
from typing import Protocol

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
    scale: float = 0.06          # zoom by U(1 - s, 1 + s) (0.02 tried: docs/experiments.md)
    hflip: float = 0.0           # mirror a view left-right with this probability (see geometric)
    p_all_views: float = 0.5     # else keep a random number 1..min(V, max_views) of views
    max_views: int = 12          # the most views a random subset keeps (12: any number)
    shuffle_views: bool = True

    def to_dict(self) -> dict:
        return asdict(self)


def _u(n: int, lo: float, hi: float, g: torch.Generator) -> torch.Tensor:
    return lo + (hi - lo) * torch.rand(n, generator=g)


@dataclass
class Photometric:
    """One draw of the photometric perturbation for N views, each field (N,)."""

    gamma: torch.Tensor       # exponent
    contrast: torch.Tensor    # factor about the view's mean
    brightness: torch.Tensor  # factor
    blur: torch.Tensor        # sigma in px (0: none)
    noise: torch.Tensor       # sigma of the Gaussian noise


def draw_photometric(n: int, cfg: AugmentConfig, g: torch.Generator) -> Photometric:
    return Photometric(torch.exp(_u(n, -cfg.gamma, cfg.gamma, g)),
                       _u(n, 1 - cfg.contrast, 1 + cfg.contrast, g),
                       _u(n, 1 - cfg.brightness, 1 + cfg.brightness, g),
                       _u(n, 0.0, cfg.blur, g) * (torch.rand(n, generator=g) < 0.5),
                       _u(n, 0.0, cfg.noise, g))


def apply_photometric(x: torch.Tensor, p: Photometric, g: torch.Generator,
                      mean: torch.Tensor | None = None, noise_gain: float = 1.0) -> torch.Tensor:
    """x (N, C, H, W) in [0, 1] -> same shape: gamma, contrast about ``mean`` (N, 1, 1, 1; by
    default the mean of x after the gamma), brightness, blur, noise of sigma ``noise_gain`` x
    ``p.noise``, clamped to [0, 1]."""
    N = x.shape[0]
    x = x ** p.gamma.view(N, 1, 1, 1)
    if mean is None:
        mean = x.mean(dim=(1, 2, 3), keepdim=True)
    x = (x - mean) * p.contrast.view(N, 1, 1, 1) + mean
    x = gaussian_blur(x * p.brightness.view(N, 1, 1, 1), p.blur)
    x = x + torch.randn(x.shape, generator=g) * (p.noise * noise_gain).view(N, 1, 1, 1)
    return x.clamp(0.0, 1.0)


def photometric(x: torch.Tensor, cfg: AugmentConfig, g: torch.Generator) -> torch.Tensor:
    """x (N, 1, H, W) in [0, 1] -> same shape: brightness, contrast, gamma, blur, noise."""
    return apply_photometric(x, draw_photometric(x.shape[0], cfg, g), g)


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


def draw_geometric(n: int, cfg: AugmentConfig, g: torch.Generator
                   ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """One draw of the geometric perturbation for n views: mirrored (n,) bool, zoom (n,) and
    shift (n, 2) in normalised coordinates."""
    flip = (torch.rand(n, generator=g) < cfg.hflip if cfg.hflip > 0
            else torch.zeros(n, dtype=torch.bool))
    s = _u(n, 1 - cfg.scale, 1 + cfg.scale, g)
    t = (torch.rand(n, 2, generator=g) * 2 - 1) * 2 * cfg.shift
    return flip, s, t


def geometric(x: torch.Tensor, cfg: AugmentConfig, g: torch.Generator) -> torch.Tensor:
    """Small random zoom and shift (camera jitter beyond the generator's), and mirroring:
    (N, 1, H, W).

    A view mirrored left-right is a view of the scene mirrored in the plane x = 0 (the camera at
    azimuth -phi, the light mirrored too). That scene has the same w, l, h, e and g, hence the
    same label (§4), so mirroring any subset of a scene's views keeps the label exact.
    """
    N = x.shape[0]
    flip, s, t = draw_geometric(N, cfg, g)
    if cfg.hflip > 0:
        x = torch.where(flip.view(N, 1, 1, 1), x.flip(-1), x)
    return F.grid_sample(x, zoom_grid(1 / s, t, x.shape[-2], x.shape[-1]), mode="bilinear",
                         padding_mode="border", align_corners=False)


def window_matrix(coords: torch.Tensor, size: int, resize: torch.Tensor | None = None
                  ) -> tuple[torch.Tensor, int]:
    """Bilinear sampling along one axis, then optionally a resize, as matrices over a band of
    the input: coords (N, n) where a window's n output pixels sample an axis of ``size`` input
    pixels (normalised, as ``grid_sample`` with align_corners=False and border padding reads
    them), ``resize`` (m, n) or None (identity) -> (N, m, hi - lo) weights of the input pixels
    lo..hi-1, and lo. Only the band the samples touch is kept, so a small window costs little."""
    N, n = coords.shape
    r = torch.eye(n, dtype=coords.dtype) if resize is None else resize.to(coords.dtype)
    u = (((coords + 1) * size - 1) / 2).clamp(0, size - 1)  # grid_sample's unnormalised, clipped
    i0 = u.floor().clamp(max=size - 2).long()
    w1 = (u - i0).unsqueeze(1)  # (N, 1, n)
    lo, hi = int(i0.min()), int(i0.max()) + 2
    idx = (i0 - lo).unsqueeze(1).expand(N, r.shape[0], n)
    m = coords.new_zeros(N, r.shape[0], hi - lo)
    m.scatter_add_(2, idx, r * (1 - w1))
    return m.scatter_add_(2, idx + 1, r * w1), lo


@lru_cache(maxsize=None)
def resize_matrix(src: int, dst: int) -> torch.Tensor:
    """The antialiased bilinear resize of one axis from src to dst pixels, as the model's streams
    resize (``F.interpolate``), as a (dst, src) matrix."""
    # One-hot rows, constant along the width (a width of 1 takes another path in interpolate).
    basis = torch.eye(src, dtype=torch.float64).view(src, 1, src, 1).expand(src, 1, src, src)
    w = F.interpolate(basis, size=(dst, dst), mode="bilinear", antialias=True,
                      align_corners=False)[:, 0, :, 0]  # (src, dst): weight of input j in output i
    return w.t().float().contiguous()


def pixel_centres(n: int, dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """The n pixel centres of an axis in normalised coordinates (align_corners=False)."""
    return (torch.arange(n, dtype=dtype) * 2 + 1) / n - 1


def zoom_grid(scale: torch.Tensor, shift: torch.Tensor, H: int, W: int) -> torch.Tensor:
    """``F.affine_grid`` of the axis-aligned maps x -> scale * x + shift (no rotation), built by
    broadcasting: scale (N,), shift (N, 2) -> grid (N, H, W, 2), align_corners=False.

    The same grid as ``affine_grid`` with theta = [[scale, 0, shift_x], [0, scale, shift_y]],
    without its (N, H * W, 3) x (N, 3, 2) batched matrix product, which was the costliest op of
    the augmentation (about 16 ms of a 260 ms training step at batch 32, 128 px).
    """
    gx, gy = zoom_axes(scale, shift, H, W)
    return torch.stack(torch.broadcast_tensors(gx.unsqueeze(1), gy.unsqueeze(2)), dim=-1)


def zoom_axes(scale: torch.Tensor, shift: torch.Tensor, H: int, W: int
              ) -> tuple[torch.Tensor, torch.Tensor]:
    """``zoom_grid``'s two axes, which are separable: x (N, W) depends on the column only, y
    (N, H) on the row only."""
    N = scale.shape[0]
    gx = scale.view(N, 1) * pixel_centres(W, scale.dtype) + shift[:, 0].view(N, 1)
    gy = scale.view(N, 1) * pixel_centres(H, scale.dtype) + shift[:, 1].view(N, 1)
    return gx, gy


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
    upto = n_real.clamp(max=cfg.max_views)
    keep = torch.ceil(torch.rand(B, generator=g) * upto).long().clamp(min=1)
    keep = torch.where(torch.rand(B, generator=g) < cfg.p_all_views, n_real, keep)
    new_mask = torch.arange(V).unsqueeze(0) < keep.unsqueeze(1)
    return order, new_mask


def _kept_views(views: torch.Tensor, mask: torch.Tensor, cfg: AugmentConfig,
                g: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    """views (B, V, 1, H, W), mask -> the kept views (N, 1, H, W) in the order ``new_mask[mask]``
    lists them, and the new mask (``view_subsets``)."""
    order, mask = view_subsets(mask, cfg, g)
    rows, cols = mask.nonzero(as_tuple=True)
    return views[rows, order[rows, cols]], mask


def augment_batch(views: torch.Tensor, mask: torch.Tensor, cfg: AugmentConfig,
                  g: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    """views (B, V, 1, H, W) float, mask (B, V) -> augmented views and mask, same shapes."""
    x, mask = _kept_views(views, mask, cfg, g)  # only the kept views are worth augmenting
    x = photometric(geometric(x, cfg, g), cfg, g)
    out = views.new_zeros(views.shape)
    out[mask] = x
    return out, mask


class StreamReader(Protocol):
    """What ``augment_streams`` needs of a model: ``GraspNet`` with ``resize_first``."""

    def stream_windows(self, size: int) -> list[tuple[int, int, int]]: ...


def streams_supported(cfg: AugmentConfig, resize_first: bool, patch: bool) -> bool:
    """Whether ``augment_streams`` gives a model with these settings its augmentation: its
    streams must read gray windows (``resize_first``, no patch stem), and blur, which would
    reach across a window's border, must be off."""
    return resize_first and not patch and cfg.blur == 0


def augment_streams(views: torch.Tensor, mask: torch.Tensor, cfg: AugmentConfig,
                    g: torch.Generator, reader: StreamReader
                    ) -> tuple[tuple[torch.Tensor, ...], torch.Tensor]:
    """``augment_batch`` for a model whose streams read gray windows of the views: views (B, V,
    1, H, W), mask -> each stream's input (N, 1, h, w) for the kept views, as
    ``GraspNet.stream_inputs`` makes them, and the new mask.

    The shipped model's streams read a tenth of a view's pixels (the 24 x 24 fovea and the whole
    view resized to 32 x 32), so the perturbations are made there:
    - mirroring, zoom and shift (``geometric``) and the stream's crop and antialiased resize
      are all separable linear maps of the view, so each stream's input is A_y X A_x^T with two
      small matrices a view (``window_matrix``, ``resize_matrix``): the same values as
      ``grid_sample`` on the whole view and then the crop and the resize (tested), without the
      128 x 128 intermediate;
    - gamma, contrast and brightness are per-pixel maps about the view's mean (taken over the
      first stream, the whole view), so on a crop they are what the crop of the perturbed view
      shows; on a resized stream the gamma and the clamp act after the resize instead of
      before it, and the noise has the standard deviation white noise keeps through the resize
      (``resize_noise_gain``): both differences are far below a gray level at the shipped
      ranges (tested). One photometric draw a view is shared by its streams.
    Blur is not supported (``streams_supported``).
    """
    if cfg.blur > 0:
        raise ValueError("augment_streams does not blur; use augment_batch")
    x, mask = _kept_views(views, mask, cfg, g)
    N, H, W = x.shape[0], x.shape[-2], x.shape[-1]
    flip, s, t = draw_geometric(N, cfg, g)
    gx, gy = zoom_axes(1 / s, t, H, W)  # (N, W), (N, H)
    gx = torch.where(flip.view(N, 1), -gx, gx)  # a mirrored view is sampled at -x
    windows, parts = reader.stream_windows(H), []
    for o, side, dst in windows:
        r = resize_matrix(side, dst) if dst != side else None
        (ay, y0), (ax, x0) = (window_matrix(gy[:, o:o + side], H, r),
                              window_matrix(gx[:, o:o + side], W, r))
        band = x[:, 0, y0:y0 + ay.shape[-1], x0:x0 + ax.shape[-1]]
        parts.append((ay @ band @ ax.transpose(1, 2)).unsqueeze(1))  # (N, 1, dst, dst)
    p = draw_photometric(N, cfg, g)
    mean = (parts[0] ** p.gamma.view(-1, 1, 1, 1)).mean(dim=(1, 2, 3), keepdim=True)
    return tuple(apply_photometric(part, p, g, mean, resize_noise_gain(side, dst))
                 for part, (_, side, dst) in zip(parts, windows)), mask


@lru_cache(maxsize=None)
def resize_noise_gain(src: int, dst: int) -> float:
    """The standard deviation white noise keeps when a src x src image is resized to dst x dst
    (antialiased bilinear, as the model's streams are), averaged over the output pixels."""
    if src == dst:
        return 1.0
    w = resize_matrix(src, dst).double()  # (dst, src)
    return float((w ** 2).sum(dim=1).mean())  # per axis; the 2-D std is its product's root
