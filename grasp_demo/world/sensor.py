"""What the camera's sensor does to the shaded views (§3): a Gaussian blur, additive noise and
8-bit quantisation, compiled (Numba) in one pass over the pixels.

The arithmetic is numpy's float32 arithmetic, step for step (each product and sum rounded to
float32, in the same order), so the bytes are those of the numpy version it replaced."""

from __future__ import annotations

import numba as nb
import numpy as np

from .raycast import JIT

_F3 = nb.float32[:, :, ::1]
SIG = nb.void(_F3, nb.float32[::1], _F3, nb.float32, nb.uint8[:, :, ::1])


def blur_weights(sigma: float) -> np.ndarray:
    """The normalised taps of a Gaussian of ``sigma`` pixels out to 3 sigma (at least one a
    side), float32; ``[1]`` (no blur) for sigma <= 0."""
    if sigma <= 0:
        return np.ones(1, dtype=np.float32)
    rad = max(1, int(np.ceil(3 * sigma)))
    x = np.arange(-rad, rad + 1)
    k = np.exp(-0.5 * (x / sigma) ** 2)
    k /= k.sum()
    return k.astype(np.float32)


def expose(img: np.ndarray, sigma_blur: float, noise: np.ndarray | None, sigma_noise: float
           ) -> np.ndarray:
    """(V, H, W) brightness in [0, 1], float32 -> uint8 views: blurred with edge padding (rows,
    then columns), plus ``noise`` (standard normal, float32, the same shape) times
    ``sigma_noise``, times 255, rounded half to even and clipped."""
    img = np.ascontiguousarray(img, dtype=np.float32)
    out = np.empty(img.shape, dtype=np.uint8)
    noise = np.zeros((0, 0, 0), dtype=np.float32) if noise is None else noise
    _expose(img, blur_weights(sigma_blur), noise, np.float32(sigma_noise), out)
    return out


@nb.njit(SIG, **JIT)
def _expose(img, weights, noise, sigma_noise, out):
    # Each pixel's taps are added in order (acc = w0 x0, then acc += wi xi), as numpy's passes
    # over shifted images did; the loops run over a row's pixels innermost, so they vectorise.
    n_views, h, w = img.shape
    taps = len(weights)
    rad = (taps - 1) // 2
    line = np.empty(w + 2 * rad, dtype=np.float32)  # one row, edge-padded
    rows = np.empty((h, w), dtype=np.float32)
    acc = np.empty(w, dtype=np.float32)
    for v in range(n_views):
        for y in range(h):            # along each row
            for x in range(w + 2 * rad):
                line[x] = img[v, y, min(max(x - rad, 0), w - 1)]
            for x in range(w):
                rows[y, x] = weights[0] * line[x]
            for i in range(1, taps):
                for x in range(w):
                    rows[y, x] += weights[i] * line[x + i]
        for y in range(h):            # then along each column, and the rest of the sensor
            src = rows[min(max(y - rad, 0), h - 1)]
            for x in range(w):
                acc[x] = weights[0] * src[x]
            for i in range(1, taps):
                src = rows[min(max(y - rad + i, 0), h - 1)]
                for x in range(w):
                    acc[x] += weights[i] * src[x]
            for x in range(w):
                val = acc[x]
                if noise.shape[0]:
                    val += noise[v, y, x] * sigma_noise
                val = np.rint(val * np.float32(255))
                out[v, y, x] = np.uint8(min(max(val, np.float32(0)), np.float32(255)))
