"""Synthetic images with exactly known sub-pixel geometry: the oracle for the
vertex detector (:mod:`jaxservo.detect`) and the sensor model
(:mod:`jaxservo.sensor`).

Each pixel ``(u, v)`` integrates the scene over ``[u - 0.5, u + 0.5] x [v - 0.5,
v + 0.5]`` (the pixel-centre convention of :mod:`jaxservo.camera`), estimated
from ``supersample x supersample`` point samples, so an edge is placed to about
``1 / (2 supersample)`` px where it runs along the pixel grid and far better
otherwise. NumPy only.
"""

from __future__ import annotations

import numpy as np

#: Grey levels of the square and of the ground around it (and of the marker dot).
DARK, LIGHT = 20.0, 230.0


def coverage(poly: np.ndarray, x0: int, y0: int, w: int, h: int, supersample: int = 8) -> np.ndarray:
    """Fraction (h, w) of each pixel of the window with top-left pixel (x0, y0)
    inside the convex polygon ``poly`` (n, 2) [px]."""
    offs = (np.arange(supersample) + 0.5) / supersample - 0.5
    xs = (x0 + np.arange(w)[:, None] + offs[None, :]).reshape(-1)
    ys = (y0 + np.arange(h)[:, None] + offs[None, :]).reshape(-1)
    X, Y = np.meshgrid(xs, ys)
    inside = np.ones(X.shape, bool)
    sign = np.sign(np.sum(poly[:, 0] * np.roll(poly[:, 1], -1) - np.roll(poly[:, 0], -1) * poly[:, 1]))
    for a, b in zip(poly, np.roll(poly, -1, axis=0), strict=True):
        inside &= sign * ((b[0] - a[0]) * (Y - a[1]) - (b[1] - a[1]) * (X - a[0])) >= 0
    return inside.reshape(h, supersample, w, supersample).mean(axis=(1, 3))


def square_image(
    uv: np.ndarray,
    size: tuple[int, int] = (1280, 1024),
    marker: np.ndarray | None = None,
    *,
    supersample: int = 8,
) -> np.ndarray:
    """A grey (H, W) uint8 image of the dark square with vertices ``uv`` (4, 2) [px]
    (label order, :func:`jaxservo.square`) on a light ground, with an optional
    light marker polygon ``marker`` (n, 2) [px] (a circle's outline) inside it.
    ``size`` = (width, height)."""
    w, h = size
    img = np.full((h, w), LIGHT)
    for poly, level in ((np.asarray(uv, np.float64)[[0, 1, 3, 2]], DARK), (marker, LIGHT)):
        if poly is None:
            continue
        poly = np.asarray(poly, np.float64)
        lo = np.maximum(np.floor(poly.min(axis=0)).astype(int) - 1, 0)
        hi = np.minimum(np.ceil(poly.max(axis=0)).astype(int) + 2, [w, h])
        if np.any(hi <= lo):
            continue
        cov = coverage(poly, lo[0], lo[1], hi[0] - lo[0], hi[1] - lo[1], supersample)
        win = img[lo[1] : hi[1], lo[0] : hi[0]]
        win[:] = win * (1 - cov) + level * cov
    return np.clip(np.round(img), 0, 255).astype(np.uint8)
