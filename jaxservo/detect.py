"""Sub-pixel detection and labelling of the square's four vertices in an image
(paper section IV-B: "detected and labelled using computer vision techniques").

Pipeline (OpenCV, NumPy; no JAX):

1. grey levels, Otsu's threshold, the outer contours of the dark regions
   (``cv2.findContours``, not their holes);
2. candidates: convex quadrilaterals (``cv2.approxPolyDP``) of at least
   ``min_area_px``, away from the image border, darker inside than around;
3. sub-pixel edges: along each side, the grey-level profile across the edge
   (bilinear, ``cv2.remap``) is normalized between the square's inside and the
   plate outside, and the edge lies where the area under it says (the area is
   kept by any blur: pixel integration, multisampling, interpolation; the
   half-level cut is not, by up to 0.09 px); a total-least-squares line is fitted
   to the cuts of each side, and adjacent lines intersect at the vertices
   (perspective keeps the square's sides straight: no lens distortion); a side
   whose light ground is clipped (``DetectorConfig.saturation``) is instead
   fitted, on its pixels, by a blurred step clipped at that level;
4. labels 1-4 as the model's (:func:`jaxservo.square`: 1 a corner, 2 and 3
   its neighbours, 4 opposite 1). The image orientation of the cycle
   1 -> 2 -> 4 -> 3 is fixed by seeing the face from its front; which corner is
   vertex 1 comes from the white marker dot near it (the shipped MJCF's
   ``marker``), or, without a marker, from a reference image of the labelled
   vertices (the previous frame's, or the desired image), whichever cyclic
   labelling is nearest.

A failure is a :class:`Detection` with ``ok = False``, ``uv`` all NaN and a
``reason``; nothing is made up. Two reasons are constants, to compare with:
:data:`NO_CANDIDATE` (nothing like the square in the image) and
:data:`PARTLY_OUTSIDE` (the square touches or crosses the image border: the
target is leaving the view).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import cv2
import numpy as np

from jaxservo.detect_config import DetectorConfig as DetectorConfig  # re-exported: its old home

#: Cycle positions of the labels: going round the square, 1 -> 2 -> 4 -> 3.
CYCLE_LABELS = (0, 1, 3, 2)

#: :attr:`Detection.reason` when no candidate quadrilateral is found and no dark
#: region touches the image border either.
NO_CANDIDATE = "no dark convex quadrilateral of the minimum area away from the image border"
#: :attr:`Detection.reason` when no candidate is found away from the border but a
#: dark convex region of the minimum area touches it (within ``border_px``): the
#: square is partly outside the image (or too close to its border to be
#: measured), as when the target leaves the view.
PARTLY_OUTSIDE = "the square is partly outside the image (a dark convex region touches the image border)"
#: Smallest ratio of a region's area to its convex hull's for :data:`PARTLY_OUTSIDE`
#: (a square cut by the image's rectangle is convex).
_CUT_SOLIDITY = 0.9


class Detection(NamedTuple):
    """The result of :func:`detect_square`.

    Attributes:
      ok: the four vertices were found and labelled.
      uv: (4, 2) pixels of vertices 1-4 (NaN when not ``ok``).
      reason: why not ``ok`` ("" when ``ok``).
      label_source: ``marker`` or ``reference`` (how vertex 1 was found), or "".
      line_rms_px: (4,) rms distance of each side's edge points to its line [px].
      contrast: grey-level difference between the plate and the square.
    """

    ok: bool
    uv: np.ndarray
    reason: str
    label_source: str = ""
    line_rms_px: np.ndarray = np.full(4, np.nan)
    contrast: float = float("nan")


def _fail(reason: str) -> Detection:
    return Detection(False, np.full((4, 2), np.nan), reason)


def _grey(image: np.ndarray) -> np.ndarray:
    if image.ndim == 3:
        return cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2GRAY)
    return np.ascontiguousarray(image)


def _linear(grey: np.ndarray, gamma: float) -> np.ndarray:
    """Grey levels (uint8) as float32 levels proportional to light (0-255)."""
    if gamma == 1.0:
        return grey.astype(np.float32)
    lut = (255.0 * (np.arange(256) / 255.0) ** gamma).astype(np.float32)
    return lut[grey]


def signed_area(p: np.ndarray) -> float:
    """Shoelace sum of a polygon (n, 2) in (u, v) pixels (v down)."""
    return 0.5 * float(np.sum(p[:, 0] * np.roll(p[:, 1], -1) - np.roll(p[:, 0], -1) * p[:, 1]))


def quad_candidates(grey: np.ndarray, cfg: DetectorConfig) -> tuple[list[np.ndarray], bool]:
    """Convex quadrilaterals away from the border (cycle order, (4, 2) each), and
    whether a dark convex region of the minimum area touches the border (one
    that touches all four sides, such as an all-dark image, does not count)."""
    h, w = grey.shape
    _, binary = cv2.threshold(grey, 0, 255, cv2.THRESH_BINARY_INV + cv2.THRESH_OTSU)
    # outer boundaries only (level 0 of RETR_CCOMP): not the holes, such as the marker's
    contours, hierarchy = cv2.findContours(binary, cv2.RETR_CCOMP, cv2.CHAIN_APPROX_NONE)
    out, cut = [], False
    for c, (_, _, _, parent) in zip(contours, hierarchy[0] if hierarchy is not None else [], strict=True):
        if parent != -1:
            continue
        area = cv2.contourArea(c)
        if area < cfg.min_area_px:
            continue
        x, y = c[:, 0, 0], c[:, 0, 1]
        b = cfg.border_px
        sides = (x.min() < b, y.min() < b, x.max() > w - 1 - b, y.max() > h - 1 - b)
        if any(sides):
            hull = cv2.contourArea(cv2.convexHull(c))
            cut = cut or (not all(sides) and area >= _CUT_SOLIDITY * hull)
            continue
        poly = cv2.approxPolyDP(c, 0.03 * cv2.arcLength(c, True), True).reshape(-1, 2).astype(np.float64)
        if len(poly) != 4 or not cv2.isContourConvex(poly.astype(np.int32).reshape(-1, 1, 2)):
            continue
        out.append(poly)
    return out, cut


def _sample(grey_f: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Bilinear grey levels at (..., 2) pixel positions (u, v)."""
    flat = pts.reshape(-1, 2).astype(np.float32)
    n = len(flat)
    cols = min(n, 1024)  # cv2.remap wants maps under 32767 on a side
    rows = -(-n // cols)
    maps = np.zeros((rows * cols, 2), np.float32)
    maps[:n] = flat
    vals = cv2.remap(
        grey_f,
        maps[:, 0].reshape(rows, cols),
        maps[:, 1].reshape(rows, cols),
        cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_REPLICATE,
    )
    return vals.reshape(-1)[:n].reshape(pts.shape[:-1])


def _fit_line(points: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """Total least squares: (point on the line, unit normal, rms distance)."""
    c = points.mean(axis=0)
    _, s, vt = np.linalg.svd(points - c, full_matrices=False)
    n = vt[-1]
    return c, n, float(s[-1] / np.sqrt(len(points)))


#: Sample spacing of the cross-edge profiles [px].
_STEP = 0.25
#: The profile reaches this many edge widths (the Gaussian sigma of the blur,
#: :func:`_edge_width`) beyond the edge on either side, where it is flat to
#: within 0.1 % of the contrast, plus one pixel for the pixel box.
_BAND_SIGMAS = 3.0
#: Inside the square the profile stops this many edge widths before the marker
#: dot's rim (at ``0.45 sqrt(2) / 2 - marker_radius_fraction`` of the side from the
#: sides next to vertex 1), where the dot's light is below 0.6 % of the contrast.
_MARKER_SIGMAS = 2.5
#: Most passes that widen the band to the measured blur (:func:`_refine`).
_WIDEN_PASSES = 3
#: The refined vertices may move ``max_corner_shift_px`` plus this many blur
#: sigmas from the thresholded contour's corners, which blur rounds off.
_CORNER_SIGMAS = 1.5
#: The square's inside level is the median grey level within this fraction of the
#: side of its centre (well away from its edges and from the marker dot).
_CENTRE_FRACTION = 0.12


def _side_frame(poly: np.ndarray, k: int, centre: np.ndarray):
    """Side ``k`` of ``poly``: its ends ``a, b`` and unit outward normal ``n``."""
    a, b = poly[k], poly[(k + 1) % 4]
    t = (b - a) / np.linalg.norm(b - a)
    n = np.array([t[1], -t[0]])
    if np.dot(n, 0.5 * (a + b) - centre) < 0:
        n = -n
    return a, b, n


def _profiles(grey_f, a, b, n, r, edge_margin, count):
    """Base points (S, 2) along side a-b and their cross-edge profiles (S, R) at
    offsets ``r`` (R,) [px] along the outward normal ``n``."""
    s = np.linspace(edge_margin, 1 - edge_margin, max(8, count))
    base = a[None, :] + s[:, None] * (b - a)[None, :]
    return base, _sample(grey_f, base[:, None, :] + r[None, :, None] * n[None, None, :])


def _edge_cuts(prof, r, inside, outside):
    """Edge offsets (S,) along the normal from profiles (S, R) at offsets ``r``,
    normalized between ``inside`` and ``outside`` levels ((S,) or scalars), and
    the darkness profiles (S, R) (1 inside, 0 outside).

    The edge's offset is the area under the darkness profile: blurring a step by
    any normalized symmetric kernel (pixel box, multisampling, bilinear sampling,
    defocus) keeps that area, so the estimate is unbiased where the half-level
    cut of a box-filtered edge is off by up to 0.09 px, provided the profile
    reaches the flat levels on both sides and the levels are right."""
    dark = (outside - prof) / (outside - inside)
    cut = r[0] + np.sum(0.5 * (dark[:, 1:] + dark[:, :-1]) * np.diff(r)[None, :], axis=1)
    return cut, dark


def _gauss_tail_area(a: np.ndarray) -> np.ndarray:
    """``integral_a^inf (1 - Phi(x)) dx = phi(a) - a (1 - Phi(a))``, the standard
    normal's (``Phi`` its distribution function, ``phi`` its density)."""
    a = np.asarray(a, np.float64)
    q = 0.5 * _erfc(a / np.sqrt(2.0))
    return np.exp(-0.5 * a * a) / np.sqrt(2 * np.pi) - a * q


_erfc = np.vectorize(math.erfc, otypes=[np.float64])


def _untruncate(cut: np.ndarray, lo: float, hi: float, sigma: float, passes: int = 3) -> np.ndarray:
    """Edge offsets corrected for a profile that stops at ``lo`` < edge < ``hi``
    [px]: for a step blurred by a Gaussian of ``sigma`` at offset ``e``, the area
    cut of :func:`_edge_cuts` is ``e + sigma T((e - lo) / sigma) - sigma T((hi - e)
    / sigma)`` (``T`` :func:`_gauss_tail_area`: the tails outside the band, which
    the cut takes as fully dark below ``lo`` and fully light above ``hi``);
    solved for ``e`` by fixed-point passes. Used where the band cannot reach
    the flat levels (inside small squares, short of the marker dot)."""
    if sigma <= 0:
        return cut
    e = cut
    for _ in range(passes):
        e = cut - sigma * (_gauss_tail_area((e - lo) / sigma) - _gauss_tail_area((hi - e) / sigma))
    return e


def _edge_width(dark, r) -> float:
    """The blur's sigma [px] from darkness profiles (S, R): for a step blurred by a
    Gaussian of standard deviation sigma, ``integral dark (1 - dark) dr =
    sigma / sqrt(pi)``; the median over the profiles."""
    d = np.clip(dark, 0.0, 1.0)
    w = np.sum(0.5 * ((d * (1 - d))[:, 1:] + (d * (1 - d))[:, :-1]) * np.diff(r)[None, :], axis=1)
    return float(np.sqrt(np.pi) * np.median(w))


def _centre_level(grey_f, poly, centre, side) -> float:
    """Median grey level within :data:`_CENTRE_FRACTION` of the side of the centre."""
    rad = max(1.0, _CENTRE_FRACTION * side)
    g = np.linspace(-rad, rad, 7)
    offs = np.stack(np.meshgrid(g, g), -1).reshape(-1, 2)
    offs = offs[np.sum(offs * offs, axis=1) <= rad * rad]
    return float(np.median(_sample(grey_f, centre[None, :] + offs)))


def _refine(grey_f: np.ndarray, poly: np.ndarray, cfg: DetectorConfig):
    """Sub-pixel vertices (4, 2) of a convex quadrilateral ``poly`` (cycle order),
    or a failure reason.

    The first pass samples profiles of half-length ``band_px`` across the
    contour's sides, each normalized by its own ends, and measures the edges and
    the blur's width sigma (:func:`_edge_width`). Then up to
    :data:`_WIDEN_PASSES` passes (:func:`_fine_pass`) sample profiles centred on
    the last lines, reaching :data:`_BAND_SIGMAS` sigma plus a pixel beyond the
    edge (at least ``band_px``; inside, at most a fifth of the side and short of
    the marker dot by :data:`_MARKER_SIGMAS` sigma, the cut corrected for the
    tail left out, :func:`_untruncate`), normalized by one inside level (the
    square's centre, :func:`_centre_level`) and one outside level per side (the
    median of the profiles' outer ends), until the measured sigma stops growing.
    Under a blur of sigma 2 px the ends of a 4 px band are still on the slope:
    read as the levels, they moved the vertices by 0.6 px (median; 0.002 px now,
    docs/vision.md). Sides whose ground is saturated are then refitted by
    :func:`_clipped_pass` where their pixels show clipping
    (:data:`_CLIP_EVIDENCE`), up to :data:`_WIDEN_PASSES` times, until the
    fitted sigma no longer moves the band."""
    centre = poly.mean(axis=0)
    sides = np.linalg.norm(np.roll(poly, -1, axis=0) - poly, axis=1)
    band = min(cfg.band_px, 0.2 * sides.min())
    r = np.arange(-band, band + 1e-9, _STEP)  # along the outward normal [px]
    first, widths = [], []
    for k in range(4):
        a, b, n = _side_frame(poly, k, centre)
        base, prof = _profiles(grey_f, a, b, n, r, cfg.edge_margin, int(sides[k]))
        inside, outside = prof[:, :3].mean(axis=1), prof[:, -3:].mean(axis=1)
        good = outside - inside >= cfg.min_contrast
        if good.sum() < 4:
            return None, f"side {k + 1}: too few edge points with contrast >= {cfg.min_contrast:g}"
        idx = np.nonzero(good)[0]
        cut, dark = _edge_cuts(prof[idx], r, inside[idx, None], outside[idx, None])
        first.append(_fit_line(base[idx] + cut[:, None] * n[None, :])[:2])
        widths.append(_edge_width(dark, r))
    corners = _intersect(first)
    if isinstance(corners, str):
        return None, corners
    # The first pass's band truncates a wide blur's profile, so its sigma is low:
    # widen the band and measure again until the band covers the blur.
    sigma, lines = max(widths), first
    for _ in range(_WIDEN_PASSES):
        res = _fine_pass(grey_f, corners, sigma, cfg)
        if isinstance(res, str):
            return None, res
        lines, rms, contrast, sigma_new = res
        corners = _intersect(lines)
        if isinstance(corners, str):
            return None, corners
        if sigma_new <= 1.05 * sigma:
            break
        sigma = sigma_new
    # A saturated ground clips the light side of the edges, which biases their area
    # cuts (by 0.63 px, median, at exposure 1.3 and a blur of sigma 1.5 px): refit
    # those sides by a blurred, clipped step, on the band of the fitted sigma.
    passes = 0 if cfg.saturation is None else _WIDEN_PASSES
    level = 255.0 * (cfg.saturation / 255.0) ** cfg.gamma if passes else 255.0
    for k_pass in range(passes):
        side = float(np.min(np.linalg.norm(np.roll(corners, -1, axis=0) - corners, axis=1)))
        band = _band(side, sigma, cfg)
        fit = _clipped_pass(grey_f, corners, sigma, cfg, level)
        if fit is None:
            break
        refits, sigma_fit, cost, cost_pinned = fit
        if k_pass == 0 and cost_pinned < _CLIP_EVIDENCE * cost:
            break  # not clipped after the blur: the area cuts stand
        lines = [refits.get(k, line) for k, line in enumerate(lines)]
        corners = _intersect(lines)
        if isinstance(corners, str):
            return None, corners
        sigma = sigma_fit
        # again only if the fitted sigma moves the band (by a profile step or more)
        if np.max(np.abs(np.subtract(_band(side, sigma, cfg), band))) < _STEP:
            break
    rms = np.asarray(rms)
    if rms.max() > cfg.max_line_rms_px:
        return None, f"edge points off a straight line (rms {rms.max():.2f} px > {cfg.max_line_rms_px:g})"
    # Blur rounds the corners of the thresholded contour by about a sigma.
    shift = np.linalg.norm(corners - poly, axis=1).max()
    if shift > cfg.max_corner_shift_px + _CORNER_SIGMAS * sigma:
        return None, f"refined vertices moved {shift:.1f} px from the contour's corners"
    return (corners, rms, float(np.median(contrast))), ""


def _band(side: float, sigma: float, cfg: DetectorConfig) -> tuple[float, float]:
    """How far the profiles of :func:`_fine_pass` reach inside and outside the
    edges [px] of a square of shortest ``side`` [px] under a blur of ``sigma``
    [px] (see :func:`_refine`)."""
    reach = max(cfg.band_px, _BAND_SIGMAS * sigma + 1.0)
    marker_gap = np.inf
    if cfg.marker_fraction is not None:
        rim = (0.5 * cfg.marker_fraction - cfg.marker_radius_fraction) * side
        marker_gap = rim - _MARKER_SIGMAS * sigma
    return max(1.0, min(reach, 0.2 * side, marker_gap)), reach


def _fine_pass(grey_f, corners, sigma, cfg):
    """Edges across the sides of ``corners`` for a blur of ``sigma`` [px]: profiles
    centred on the current lines (see :func:`_refine`). Returns ``(lines, rms,
    contrast, sigma measured on these profiles)`` or a failure reason."""
    side = float(np.linalg.norm(np.roll(corners, -1, axis=0) - corners, axis=1).min())
    r_in, reach = _band(side, sigma, cfg)
    inside = _centre_level(grey_f, corners, _diagonal_centre(corners), side)
    return edge_lines(
        grey_f,
        corners,
        sigma,
        r_in=r_in,
        r_out=reach,
        inside=inside,
        edge_margin=cfg.edge_margin,
        min_contrast=cfg.min_contrast,
    )


def edge_lines(
    grey_f: np.ndarray,
    corners: np.ndarray,
    sigma: float,
    *,
    r_in: float,
    r_out: float,
    inside: float,
    edge_margin: float,
    min_contrast: float,
    width: str = "full",
):
    """The four sides of a dark convex quadrilateral on a light ground, fitted to
    sub-pixel by the edge area (:func:`_edge_cuts`): the building block of
    :func:`detect_square` and :func:`jaxservo.fiducial.detect_markers`.

    Profiles across each side of ``corners`` (4, 2) [px] (cycle order; the sides'
    middle ``1 - 2 edge_margin``) run from ``r_in`` px inside to ``r_out`` px
    outside the current line, are normalized between the dark level ``inside``
    and the median of their outer ends, and their cuts are corrected for a
    Gaussian blur of ``sigma`` [px] beyond the band (:func:`_untruncate`).
    ``width``: the blur is measured on the ``"full"`` profiles
    (:func:`_edge_width`) or on their ``"outer"`` halves only
    (:func:`_outer_width`: where the inside is not uniform).

    Returns ``(lines [(point, unit normal)] * 4, rms (4,) [px], contrast (4,),
    the measured sigma [px])``, or a failure reason (a string): a side of
    contrast below ``min_contrast``, or profiles that leave the image."""
    h, w = grey_f.shape
    r = np.arange(-r_in, r_out + 1e-9, _STEP)
    centre = corners.mean(axis=0)
    lines, rms, contrast, widths = [], [], [], []
    for k in range(4):
        a, b, n = _side_frame(corners, k, centre)
        base, prof = _profiles(grey_f, a, b, n, r, edge_margin, int(np.linalg.norm(b - a)))
        ends = np.concatenate([base + r[0] * n, base + r[-1] * n])
        if ends.min() < 0 or ends[:, 0].max() > w - 1 or ends[:, 1].max() > h - 1:
            return "partly outside the image (its edge profiles leave it)"
        outside = float(np.median(prof[:, -3:]))
        if outside - inside < min_contrast:
            return f"side {k + 1}: contrast {outside - inside:.0f} < {min_contrast:g}"
        cut, dark = _edge_cuts(prof, r, inside, outside)
        cut = _untruncate(cut, r[0], r[-1], sigma)
        c, nrm, e = _fit_line(base + cut[:, None] * n[None, :])
        lines.append((c, nrm))
        rms.append(e)
        contrast.append(outside - inside)
        widths.append(_edge_width(dark, r) if width == "full" else _outer_width(dark, r, cut))
    return lines, rms, contrast, max(widths)


def _outer_width(dark: np.ndarray, r: np.ndarray, cut: np.ndarray) -> float:
    """The blur's sigma [px] from the outer halves of darkness profiles (S, R) at
    offsets ``r`` (R,), beyond their edges ``cut`` (S,): for a step blurred by a
    Gaussian of sigma, ``integral_edge^inf dark (1 - dark) dr = sigma / (2
    sqrt(pi))`` (half of :func:`_edge_width`'s integral)."""
    d = np.clip(dark, 0.0, 1.0)
    f = d * (1 - d)
    dr = np.diff(r)
    part = np.clip((r[None, 1:] - cut[:, None]) / dr[None, :], 0.0, 1.0)  # of each step beyond the edge
    wsum = np.sum(part * 0.5 * (f[:, 1:] + f[:, :-1]) * dr[None, :], axis=1)
    return float(2.0 * np.sqrt(np.pi) * np.median(wsum))


#: Pixels of the clipped-edge fit (:func:`_clipped_pass`) are modelled as
#: boxes: integrated exactly along the axis nearer the edge's normal and by at
#: most this many midpoints along the other.
_CLIP_SUBSAMPLES = 8
#: Smallest Gaussian sigma of the clipped-edge model [px] (a sharp edge: the
#: pixel box alone).
_CLIP_MIN_SIGMA = 0.03
#: Levenberg-Marquardt iterations of the clipped-edge fit.
_CLIP_ITERATIONS = 40
#: A side's ground is saturated when the median of its pixels within a pixel of
#: the band's outer end is within this many grey levels of the clipping level.
_CLIP_TOLERANCE = 0.5
#: The clipped-edge fit's contrast ``C`` is kept below this many times the
#: clipped one (``level - inside``): beyond, the edge's mid-level is clipped and
#: the light level is not measurable (the fit would trade it for the blur).
_CLIP_MAX_GAIN = 3.0
#: The clipped-edge fit replaces a square's area cuts only where it fits the
#: pixels of its saturated sides this many times better (sum of squares) than the
#: same model with the light level at the clipping level (nothing clipped): a
#: ground that is at the clipping level but was not clipped after the blur
#: (rendered white, say, clipped before the pixel integration) keeps the area
#: cuts, which are exact there and which the fixed blur model is not (measured:
#: at most 1.08 times better on the rendered squares of
#: tests/test_render_distortion.py; at least 2.5 times at exposure 1.3 when sharp,
#: and 20 times under a blur of sigma 1.5 px, on the 24 poses of
#: experiments/detect_blur.py).
_CLIP_EVIDENCE = 2.0


def _ncdf(x: np.ndarray) -> np.ndarray:
    """The standard normal distribution function, vectorized: ``erfc`` from its
    Chebyshev fit (Numerical Recipes' ``erfcc``, relative error below 1.2e-7)."""
    z = np.abs(x) * np.sqrt(0.5)
    t = 1.0 / (1.0 + 0.5 * z)
    c = (-0.82215223, 1.48851587, -1.13520398, 0.27886807, -0.18628806, 0.09678418, 0.37409196, 1.00002368)
    poly = np.full_like(t, 0.17087277)
    for ck in c:
        poly = ck + t * poly
    tail = 0.5 * t * np.exp(-z * z - 1.26551223 + t * poly)  # 1 - Phi(|x|)
    return np.where(x >= 0, 1.0 - tail, tail)


def _light_fraction(d: np.ndarray, normal: np.ndarray, sigma: float):
    """The light fraction (P,) of pixels whose centres lie ``d`` (P,) [px] beyond
    a straight edge of unit ``normal`` (towards the light), for a step blurred by
    a Gaussian of ``sigma`` [px] and integrated over the pixel box, with its
    derivatives in ``d`` and ``sigma``.

    Along the normal the box is the sum of two uniform spreads, of half-widths
    ``a >= b`` (half the normal's larger and smaller component): the one of ``a``
    is integrated in closed form (``sigma psi(x / sigma)``, ``psi(u) = u Phi(u) +
    phi(u)`` the antiderivative of ``Phi``), the other by
    midpoints at most a quarter sigma apart (and at most :data:`_CLIP_SUBSAMPLES`)."""
    a = 0.5 * float(np.max(np.abs(normal)))
    b = 0.5 * float(np.min(np.abs(normal)))
    m = min(_CLIP_SUBSAMPLES, max(2, math.ceil(8.0 * b / sigma)))  # midpoints 1/4 sigma apart
    y = ((np.arange(m) + 0.5) / m - 0.5) * 2.0 * b
    x = d[:, None] + y[None, :]
    up, um = (x + a) / sigma, (x - a) / sigma
    cp, cm = _ncdf(up), _ncdf(um)
    pp, pm = np.exp(-0.5 * up * up), np.exp(-0.5 * um * um)
    inv = 1.0 / np.sqrt(2 * np.pi)
    frac = sigma * ((up * cp - um * cm) + inv * (pp - pm)).mean(axis=1) / (2 * a)
    d_d = (cp - cm).mean(axis=1) / (2 * a)
    d_sigma = inv * (pp - pm).mean(axis=1) / (2 * a)
    return frac, d_d, d_sigma


def _side_pixels(grey_f, a, b, n, *, r_in, r_out, edge_margin, level):
    """The pixels along side ``a``-``b`` (outward normal ``n``) of the clipped-edge
    fit: centres within the side's middle ``1 - 2 edge_margin``, from ``r_in`` px
    inside to ``r_out`` px outside. Returns ``(grey levels, offsets along the
    side from its middle, offsets along n)`` [px], or None when the side's ground
    (its pixels within a pixel of ``r_out``, median) is not at the clipping
    ``level`` (within :data:`_CLIP_TOLERANCE`)."""
    h, w = grey_f.shape
    L = float(np.linalg.norm(b - a))
    tdir = (b - a) / L
    ends = np.array([a + s * (b - a) + r * n for s in (edge_margin, 1 - edge_margin) for r in (-r_in, r_out)])
    lo = np.maximum(np.floor(ends.min(axis=0)).astype(int), 0)
    hi = np.minimum(np.ceil(ends.max(axis=0)).astype(int), [w - 1, h - 1])
    if np.any(hi <= lo):
        return None
    U, V = np.meshgrid(np.arange(lo[0], hi[0] + 1), np.arange(lo[1], hi[1] + 1))
    rel = np.stack([U.ravel(), V.ravel()], axis=1) - a[None, :]
    t, d = rel @ tdir, rel @ n
    sel = (t >= edge_margin * L) & (t <= (1 - edge_margin) * L) & (d >= -r_in) & (d <= r_out)
    y = grey_f[V.ravel()[sel], U.ravel()[sel]].astype(np.float64)
    t, d = t[sel] - 0.5 * L, d[sel]
    far = d >= r_out - 1.0
    if far.sum() < 4 or np.median(y[far]) < level - _CLIP_TOLERANCE:
        return None
    return y, t, d


def _clipped_pass(grey_f, corners, sigma, cfg, level):
    """The sides of ``corners`` whose ground is saturated, refitted by a blurred,
    clipped step: ``({side: (point, unit normal)}, sigma [px], sum of squares,
    sum of squares with the light level at level)``, or None when no side's
    ground is saturated (:func:`_side_pixels`; the band of :func:`_fine_pass`
    for a blur of ``sigma``).

    The area cut (:func:`_edge_cuts`) takes the grey level as linear in the
    dark coverage between the dark and the light level; clipping breaks that,
    as the light level is then unknown (above ``level``) and the edge's light
    side reads flat from where the blurred step passes ``level``. Instead, the
    saturated sides' pixels are fitted together by ``min(level, I + C F(d -
    e_k(t)))``: ``F`` the light fraction of a pixel box under a Gaussian blur of
    sigma (:func:`_light_fraction`), side ``k``'s edge ``e_k(t) = delta_k +
    beta_k t`` a line (``t`` along the side from its middle), the dark level
    ``I``, the contrast ``C`` and sigma shared (one ground, one lens); by
    Levenberg-Marquardt from ``delta = beta = 0``, ``I`` the centre's level, ``C
    = level - I`` and the measured sigma. Clipped pixels constrain the fit only
    where the model falls below ``level``; the unclipped slopes and the dark
    side fix the rest. The same fit with ``C = level - I`` (a light level at
    ``level``: nothing clipped) gives the second sum of squares, to tell
    clipping from a ground that is only at the level (:data:`_CLIP_EVIDENCE`);
    the free fit starts from it too, and the better of the two starts is kept."""
    side = float(np.linalg.norm(np.roll(corners, -1, axis=0) - corners, axis=1).min())
    r_in, reach = _band(side, sigma, cfg)
    inside = _centre_level(grey_f, corners, _diagonal_centre(corners), side)
    centre = corners.mean(axis=0)
    sides = []
    for k in range(4):
        a, b, n = _side_frame(corners, k, centre)
        px = _side_pixels(grey_f, a, b, n, r_in=r_in, r_out=reach, edge_margin=cfg.edge_margin, level=level)
        if px is not None:
            sides.append((k, a, b, n, *px))
    if not sides:
        return None
    m = len(sides)
    y = np.concatenate([sd[4] for sd in sides])
    lengths = [float(np.linalg.norm(sd[2] - sd[1])) for sd in sides]

    def residuals(q, pinned):
        lev_in, con, log_s = q[2 * m :]
        if pinned:  # the light level at ``level``: no clipping
            con = level - lev_in
        sig = _CLIP_MIN_SIGMA + math.exp(log_s)
        jac = np.zeros((len(y), 2 * m + 3))
        model, row = np.empty(len(y)), 0
        for j, (_, _, _, n, _, t, d) in enumerate(sides):
            frac, f_d, f_s = _light_fraction(d - q[2 * j] - q[2 * j + 1] * t, n, sig)
            rows = slice(row, row + len(d))
            model[rows] = lev_in + con * frac
            jac[rows, 2 * j] = -con * f_d
            jac[rows, 2 * j + 1] = -con * f_d * t
            jac[rows, 2 * m] = 1.0 - frac if pinned else 1.0
            jac[rows, 2 * m + 1] = 0.0 if pinned else frac
            jac[rows, 2 * m + 2] = con * f_s * math.exp(log_s)
            row += len(d)
        live = model < level  # clipped where the model is at or above the level
        return np.where(live, model, level) - y, jac * live[:, None]

    def fit(q, pinned):
        res, jac = residuals(q, pinned)
        cost, lam = float(res @ res), 1e-3
        for _ in range(_CLIP_ITERATIONS):
            A = jac.T @ jac
            step = np.linalg.solve(A + lam * np.diag(np.diag(A)) + 1e-9 * np.eye(len(q)), -(jac.T @ res))
            step[-1] = np.clip(step[-1], -2.0, 2.0)
            trial = q + step
            trial[-2] = min(max(trial[-2], 1.0), _CLIP_MAX_GAIN * max(level - inside, 1.0))
            res_t, jac_t = residuals(trial, pinned)
            cost_t = float(res_t @ res_t)
            if cost_t <= cost:
                moved = max(
                    max(abs(step[2 * j]) + abs(step[2 * j + 1]) * lengths[j] for j in range(m)),
                    abs(math.exp(trial[-1]) - math.exp(q[-1])),
                )
                q, res, jac, cost, lam = trial, res_t, jac_t, cost_t, max(lam / 3.0, 1e-9)
                if moved < 1e-4:
                    break
            elif lam > 1e8:
                break
            else:
                lam *= 4.0
        return q, cost

    start = np.zeros(2 * m + 3)
    start[2 * m :] = inside, max(level - inside, 1.0), math.log(max(sigma - _CLIP_MIN_SIGMA, 0.3))
    q_pinned, cost_pinned = fit(start, True)
    q_pinned[-2] = max(level - q_pinned[-3], 1.0)
    q, cost = min((fit(start, False), fit(q_pinned, False)), key=lambda qc: qc[1])
    lines = {}
    for j, (k, a, b, n, *_) in enumerate(sides):
        tdir = (b - a) / lengths[j]
        normal = n - q[2 * j + 1] * tdir
        lines[k] = (a + 0.5 * lengths[j] * tdir + q[2 * j] * n, normal / np.linalg.norm(normal))
    return lines, _CLIP_MIN_SIGMA + math.exp(q[-1]), cost, cost_pinned


def _intersect(lines):
    """Vertices (4, 2) where side k-1 meets side k (lines as (point, normal)), or
    a failure reason."""
    corners = np.empty((4, 2))
    for k in range(4):
        (c0, n0), (c1, n1) = lines[k - 1], lines[k]
        A = np.stack([n0, n1])
        if abs(np.linalg.det(A)) < 1e-6:
            return "two adjacent sides are parallel"
        corners[k] = np.linalg.solve(A, np.array([n0 @ c0, n1 @ c1]))
    return corners


def _diagonal_centre(p: np.ndarray) -> np.ndarray:
    """Intersection of the diagonals p0-p2 and p1-p3 (the image of the centre)."""
    d0, d1 = p[2] - p[0], p[3] - p[1]
    A = np.stack([d0, -d1], axis=1)
    s = np.linalg.solve(A, p[1] - p[0])
    return p[0] + s[0] * d0


def _marker_corner(grey_f: np.ndarray, cyc: np.ndarray, cfg: DetectorConfig) -> int | None:
    """Cycle index of the corner with the bright marker, or None if not clear-cut."""
    centre = _diagonal_centre(cyc)
    side = np.linalg.norm(np.roll(cyc, -1, axis=0) - cyc, axis=1).min()
    rad = max(0.5, 0.4 * cfg.marker_radius_fraction * side)
    offs = np.stack(np.meshgrid(np.linspace(-rad, rad, 3), np.linspace(-rad, rad, 3)), -1).reshape(-1, 2)
    spots = cyc + cfg.marker_fraction * (centre - cyc)
    level = _sample(grey_f, spots[:, None, :] + offs[None, :, :]).mean(axis=1)
    inside = _sample(grey_f, 0.5 * (cyc + centre)).reshape(-1)  # between marker and centre: dark
    outside = _sample(grey_f, cyc + 0.15 * (cyc - centre)).reshape(-1)  # on the plate
    half = 0.5 * (np.median(inside) + np.median(outside))
    bright = np.nonzero(level > half)[0]
    return int(bright[0]) if len(bright) == 1 else None


def label_cycle(cyc: np.ndarray, first: int) -> np.ndarray:
    """Vertices 1-4 (4, 2) from a cycle (4, 2) in the model's orientation whose
    entry ``first`` is vertex 1."""
    uv = np.empty((4, 2))
    for pos, label in enumerate(CYCLE_LABELS):
        uv[label] = cyc[(first + pos) % 4]
    return uv


def label_by_reference(cyc: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """The cyclic labelling of ``cyc`` nearest ``reference`` (4, 2), vertices 1-4."""
    options = [label_cycle(cyc, k) for k in range(4)]
    return min(options, key=lambda uv: float(np.sum((uv - reference) ** 2)))


def detect_square(
    image: np.ndarray,
    cfg: DetectorConfig = DetectorConfig(),  # noqa: B008 (a frozen dataclass)
    *,
    reference: np.ndarray | None = None,
) -> Detection:
    """The square's vertices 1-4 in ``image`` ((H, W, 3) RGB or (H, W) grey, uint8).

    ``reference`` (4, 2) [px]: labelled vertices to keep the labels of (the
    previous frame's) when the vertex-1 marker is absent or unclear. Exactly one
    candidate quadrilateral must be found; otherwise, or when the sub-pixel fit
    fails, the result is not ``ok`` and says why: ``reason`` is
    :data:`PARTLY_OUTSIDE` when no candidate lies away from the border but a
    dark convex region touches it, :data:`NO_CANDIDATE` when there is neither.
    """
    grey = _grey(image)
    cands, cut = quad_candidates(grey, cfg)
    if not cands:
        return _fail(PARTLY_OUTSIDE if cut else NO_CANDIDATE)
    grey_f = _linear(grey, cfg.gamma)
    found = []
    for poly in cands:
        res, why = _refine(grey_f, poly, cfg)
        if res is not None:
            found.append(res)
    if not found:
        return _fail(why)
    if len(found) > 1:
        return _fail(f"{len(found)} candidate squares in the image")
    corners, rms, contrast = found[0]
    # the model's orientation: cycle 1 -> 2 -> 4 -> 3 has a negative shoelace sum (v down)
    if signed_area(corners) > 0:
        corners, rms = corners[::-1].copy(), rms[::-1].copy()
    first = None if cfg.marker_fraction is None else _marker_corner(grey_f, corners, cfg)
    if first is not None:
        return Detection(True, label_cycle(corners, first), "", "marker", rms, contrast)
    if reference is not None:
        return Detection(
            True, label_by_reference(corners, np.asarray(reference, float)), "", "reference", rms, contrast
        )
    return _fail("vertex 1 not identified: no clear marker and no reference labels")
