"""Drawing for the app: heat-map overlays (matplotlib colormaps) and the view-share bar plot."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")  # no display; must precede pyplot

import numpy as np  # noqa: E402
from matplotlib.backends.backend_agg import FigureCanvasAgg  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402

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


def gray_rgb(gray: np.ndarray) -> np.ndarray:
    """(H, W) uint8 -> (H', W', 3) uint8, upscaled for display."""
    return upscale(np.repeat(gray[..., None], 3, axis=2))


def overlay(gray: np.ndarray, heat: np.ndarray, alpha: float = 0.55) -> np.ndarray:
    """A view with its heat map on top: (H, W) uint8 + (H, W) [0, 1] -> (H', W', 3) uint8.

    The colour's opacity follows the heat, so cold regions show the view itself.
    """
    cmap = matplotlib.colormaps[HEAT_CMAP]
    h = np.clip(heat, 0.0, 1.0)
    colour = cmap(h)[..., :3]  # (H, W, 3) float
    base = np.repeat(gray[..., None].astype(np.float64) / 255.0, 3, axis=2)
    a = (alpha * h)[..., None]
    out = base * (1 - a) + colour * a
    return upscale((out * 255).round().astype(np.uint8))


def grid(images: list[np.ndarray], captions: list[str], cols: int = 3) -> np.ndarray:
    """Tile (H, W, 3) uint8 images into one picture, each above its caption, in order.

    One picture per panel (instead of a gallery of files) keeps a predict request to a few
    downloads, which is most of its round-trip time through gradio_client.
    """
    from PIL import Image, ImageDraw, ImageFont

    font = ImageFont.load_default()
    h, w = max(i.shape[0] for i in images), max(i.shape[1] for i in images)
    bar, pad = 16, 4
    cols = max(1, min(cols, len(images)))
    rows = -(-len(images) // cols)
    canvas = Image.new("RGB", (cols * (w + pad) + pad, rows * (h + bar + pad) + pad), "white")
    draw = ImageDraw.Draw(canvas)
    for k, (img, cap) in enumerate(zip(images, captions)):
        x, y = pad + (k % cols) * (w + pad), pad + (k // cols) * (h + bar + pad)
        canvas.paste(Image.fromarray(img), (x, y))  # caption below: the page's label sits on top
        draw.text((x + 2, y + h + 2), cap[: max(8, w // 6)], fill=(20, 20, 20), font=font)
    return np.asarray(canvas)


def share_plot(share: np.ndarray, title: str = "Each view's share of the pooled features"
               ) -> np.ndarray:
    """Bar plot as an RGB image: one bar per view (in upload order), heights sum to 100 %.

    Drawn straight onto an Agg canvas (no pyplot state), which is much cheaper per request than
    handing a Figure to gr.Plot.
    """
    V = len(share)
    fig = Figure(figsize=(max(4.2, 0.55 * V + 1.6), 2.6), dpi=100)
    canvas = FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    bars = ax.bar([f"view {k + 1}" for k in range(V)], 100 * np.asarray(share), color="#4c72b0")
    ax.bar_label(bars, fmt="%.0f%%", fontsize=8)
    ax.set_ylabel("share (%)")
    ax.set_ylim(0, max(10.0, 100 * float(np.max(share)) * 1.25))
    ax.set_title(title, fontsize=9)
    ax.tick_params(axis="x", labelrotation=45 if V > 6 else 0, labelsize=8)
    width = fig.get_figwidth()  # fixed margins in inches: tight_layout would double the cost
    fig.subplots_adjust(left=0.62 / width, right=1 - 0.12 / width, top=0.78,
                        bottom=0.30 if V > 6 else 0.16)
    canvas.draw()
    return np.asarray(canvas.buffer_rgba())[..., :3].copy()
