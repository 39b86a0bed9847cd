"""Drawing for the app: heat-map overlays (matplotlib colormaps) and the view-share bar plot."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")  # no display; must precede pyplot

import numpy as np  # noqa: E402

HEAT_CMAP = "inferno"
DISPLAY = 256  # px: views are upscaled to at least this (nearest-neighbour, no smoothing)


def upscale(img: np.ndarray, size: int = DISPLAY) -> np.ndarray:
    k = max(1, size // img.shape[0])
    return np.repeat(np.repeat(img, k, axis=0), k, axis=1)


def fit(gray: np.ndarray, side: int = 2 * DISPLAY) -> np.ndarray:
    """A view shrunk (box filter) so its longest side is at most ``side``: a preview of a large
    view costs the page a thumbnail, not the whole image."""
    from PIL import Image

    k = -(-max(gray.shape) // side)
    return gray if k <= 1 else np.asarray(Image.fromarray(gray).reduce(k))


def overlay(gray: np.ndarray, heat: np.ndarray, alpha: float = 0.8,
            gamma: float = 0.6) -> np.ndarray:
    """A view with its heat map on top: (H, W) uint8 + (H, W) [0, 1] -> (H', W', 3) uint8.

    The colour's opacity follows the heat (``alpha * heat ** gamma``: weak heat still shows),
    so cold regions show the view itself.
    """
    cmap = matplotlib.colormaps[HEAT_CMAP]
    h = np.clip(heat, 0.0, 1.0)
    colour = cmap(h)[..., :3]  # (H, W, 3) float
    base = np.repeat(gray[..., None].astype(np.float64) / 255.0, 3, axis=2)
    a = (alpha * h ** gamma)[..., None]
    out = base * (1 - a) + colour * a
    return upscale((out * 255).round().astype(np.uint8))


CAPTION_PX = 20  # caption height on the full-size picture; still legible when shown smaller


def _font(px: int):
    from PIL import ImageFont
    try:
        return ImageFont.load_default(size=px)
    except (TypeError, OSError):  # a Pillow without FreeType: the small bitmap font
        return ImageFont.load_default()


def columns(n: int) -> int:
    """Tiles a row for n views: one row up to 3, two rows up to 6, then rows of 4."""
    return n if n <= 3 else 2 if n == 4 else 3 if n <= 6 else 4


def _scale_bar(width: int, label: str):
    """The heat colour scale as a strip with its ends and meaning written under it."""
    from PIL import Image, ImageDraw

    cmap = matplotlib.colormaps[HEAT_CMAP]
    strip = (cmap(np.linspace(0, 1, width))[:, :3] * 255).astype(np.uint8)
    bar = Image.new("RGB", (width, 18 + CAPTION_PX + 10), "white")
    bar.paste(Image.fromarray(np.repeat(strip[None], 18, axis=0)), (0, 0))
    draw, font = ImageDraw.Draw(bar), _font(CAPTION_PX - 4)
    y = 22
    draw.text((0, y), "0: no effect", fill=(20, 20, 20), font=font)
    right = "1: strongest"
    draw.text((width - draw.textlength(right, font=font), y), right, fill=(20, 20, 20), font=font)
    draw.text(((width - draw.textlength(label, font=font)) / 2, y), label, fill=(20, 20, 20),
              font=font)
    return bar


def grid(images: list[np.ndarray], captions: list[str], cols: int | None = None,
         scale: str | None = None) -> np.ndarray:
    """Tile (H, W, 3) uint8 images into one picture, each above its caption, in order; with
    ``scale`` the heat colour scale (so labelled) goes under the tiles.

    One picture per panel (instead of a gallery of files) keeps a predict request to a few
    downloads, which is most of its round-trip time through gradio_client.
    """
    from PIL import Image, ImageDraw

    font = _font(CAPTION_PX)
    h, w = max(i.shape[0] for i in images), max(i.shape[1] for i in images)
    bar, pad = CAPTION_PX + 8, 6
    cols = max(1, min(cols or columns(len(images)), len(images)))
    rows = -(-len(images) // cols)
    width = cols * (w + pad) + pad
    strip = _scale_bar(width - 2 * pad, scale) if scale else None
    height = rows * (h + bar + pad) + pad + (strip.height + pad if strip else 0)
    canvas = Image.new("RGB", (width, height), "white")
    draw = ImageDraw.Draw(canvas)
    for k, (img, cap) in enumerate(zip(images, captions)):
        x, y = pad + (k % cols) * (w + pad), pad + (k // cols) * (h + bar + pad)
        canvas.paste(Image.fromarray(img), (x, y))  # caption below: the page's label sits on top
        draw.text((x + 2, y + h + 3), cap, fill=(20, 20, 20), font=font)
    if strip:
        canvas.paste(strip, (pad, rows * (h + bar + pad) + pad))
    return np.asarray(canvas)


def effects_frame(effects: np.ndarray | None):
    """The leave-one-out effects as the page's bar plot reads them: one row per view (in upload
    order) with the drop in log p and whether the view supported or argued against the token."""
    import pandas as pd

    if effects is None:
        return pd.DataFrame({"view": [], "drop in log p": [], "effect": []})
    vals = [float(e) for e in effects]
    return pd.DataFrame({"view": [f"view {k + 1}" for k in range(len(vals))],
                         "drop in log p": vals,
                         "effect": [("supported it" if v >= 0 else "argued against it")
                                    for v in vals]})
