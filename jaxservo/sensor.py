"""A camera sensor applied to ideal (rendered or synthetic) images: exposure,
optical blur (defocus, a Gaussian point spread, motion over the exposure),
photon and read noise, gamma, 8-bit quantization and JPEG compression.

The ideal image's grey levels are taken as linear irradiance, 255 = full scale.
:func:`apply_sensor` runs the stages in the order a camera does (docs/vision.md):

1. exposure: ``x = exposure * image / 255`` (linear, may exceed 1);
2. optics, in the linear domain: defocus (a uniform disc of radius
   ``defocus_px``), a Gaussian of ``blur_sigma_px``, and motion blur (a line of
   ``motion_px`` = the image displacement over the exposure time, box-averaged);
3. photons: ``Poisson(x * full_well_e)`` electrons (none when ``full_well_e``
   is 0), plus Gaussian read noise of ``read_noise_e`` electrons;
4. saturation and gamma: ``y = clip(e / full_well, 0, 1) ** (1 / gamma)``;
5. quantization to uint8, then JPEG at ``jpeg_quality`` (0: none) through
   OpenCV's encoder and decoder.

Each call draws its noise from ``numpy.random.default_rng([seed, frame])``, so
every frame of an episode has its own, reproducible noise. NumPy and OpenCV,
no JAX: images are not part of the compiled studies (docs/vision.md).
"""

from __future__ import annotations

import cv2
import numpy as np

from jaxservo.sensor_config import SensorModel as SensorModel  # re-exported: its old home

#: Sub-steps per pixel of the motion-blur line kernel (its box average).
_MOTION_SUBSTEPS = 4


def disc_kernel(radius: float) -> np.ndarray:
    """A normalized uniform disc of ``radius`` [px] (the defocus point spread), its
    edge pixels weighted by their coverage (8 x 8 samples per pixel)."""
    n = int(np.ceil(radius))
    ss = 8
    offs = (np.arange(ss) + 0.5) / ss - 0.5
    x = (np.arange(-n, n + 1)[:, None] + offs[None, :]).reshape(-1)
    X, Y = np.meshgrid(x, x)
    k = (X * X + Y * Y <= radius * radius).reshape(2 * n + 1, ss, 2 * n + 1, ss).mean(axis=(1, 3))
    return (k / k.sum()).astype(np.float32)


def motion_kernel(motion_px: np.ndarray) -> np.ndarray:
    """The box average along a displacement ``motion_px`` (2,) = (du, dv) [px]: a
    point moving uniformly over the exposure, as bilinear weights of
    :data:`_MOTION_SUBSTEPS` samples per pixel of path, centred on the kernel."""
    motion = np.asarray(motion_px, np.float64)
    length = float(np.hypot(*motion))
    n = int(np.ceil(0.5 * length)) + 1
    k = np.zeros((2 * n + 1, 2 * n + 1))
    steps = max(2, int(np.ceil(length * _MOTION_SUBSTEPS)))
    for t in (np.arange(steps) + 0.5) / steps - 0.5:  # midpoints of equal time steps
        u, v = n + t * motion[0], n + t * motion[1]
        i0, j0 = int(np.floor(v)), int(np.floor(u))
        fv, fu = v - i0, u - j0
        for di, wv in ((0, 1 - fv), (1, fv)):
            for dj, wu in ((0, 1 - fu), (1, fu)):
                k[i0 + di, j0 + dj] += wv * wu
    return (k / k.sum()).astype(np.float32)


def _filter(x: np.ndarray, kernel: np.ndarray) -> np.ndarray:
    return cv2.filter2D(x, -1, kernel, borderType=cv2.BORDER_REPLICATE)


def apply_sensor(
    image: np.ndarray,
    model: SensorModel,
    *,
    frame: int = 0,
    motion_px_per_s: np.ndarray | None = None,
) -> np.ndarray:
    """The image ``image`` ((H, W) or (H, W, 3) uint8, linear irradiance) as the
    sensor ``model`` records it: the same shape, uint8.

    ``motion_px_per_s`` (2,): the image velocity (du/dt, dv/dt) [px/s] during the
    exposure, taken as uniform over the image (the blur of a point moving at it
    for ``model.exposure_time_s``); ``frame`` picks the frame's noise."""
    image = np.asarray(image)
    if image.dtype != np.uint8 or image.ndim not in (2, 3):
        raise ValueError(
            f"apply_sensor: image must be (H, W) or (H, W, 3) uint8, got {image.dtype} {image.shape}"
        )
    if model.ideal:
        return image.copy()
    x = image.astype(np.float32) * np.float32(model.exposure / 255.0)
    if model.defocus_px > 0:
        x = _filter(x, disc_kernel(model.defocus_px))
    if model.blur_sigma_px > 0:
        x = cv2.GaussianBlur(x, (0, 0), model.blur_sigma_px, borderType=cv2.BORDER_REPLICATE)
    if model.exposure_time_s > 0 and motion_px_per_s is not None:
        motion = np.asarray(motion_px_per_s, np.float64) * model.exposure_time_s
        if np.all(np.isfinite(motion)) and np.hypot(*motion) > 1e-3:
            x = _filter(x, motion_kernel(motion))
    if model.full_well_e > 0:
        rng = np.random.default_rng([int(model.seed), int(frame)])
        electrons = rng.poisson(np.maximum(x, 0.0).astype(np.float64) * model.full_well_e)
        if model.read_noise_e > 0:
            electrons = electrons + rng.normal(0.0, model.read_noise_e, electrons.shape)
        x = (electrons / model.full_well_e).astype(np.float32)
    y = np.clip(x, 0.0, 1.0)
    if model.gamma != 1.0:
        y = y ** np.float32(1.0 / model.gamma)
    out = np.clip(np.round(y * 255.0), 0, 255).astype(np.uint8)
    if model.jpeg_quality > 0:
        # OpenCV's codec reads colour images as BGR: convert, so its YCbCr is right.
        bgr = out if out.ndim == 2 else cv2.cvtColor(out, cv2.COLOR_RGB2BGR)
        ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, int(model.jpeg_quality)])
        if not ok:  # pragma: no cover - OpenCV's encoder does not fail on uint8 images
            raise RuntimeError("apply_sensor: OpenCV could not encode the JPEG")
        dec = cv2.imdecode(buf, cv2.IMREAD_GRAYSCALE if out.ndim == 2 else cv2.IMREAD_COLOR)
        out = dec if out.ndim == 2 else cv2.cvtColor(dec, cv2.COLOR_BGR2RGB)
    return out
