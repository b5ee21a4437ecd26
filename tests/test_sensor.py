"""The sensor model (jaxservo.sensor) and the vertex detector under its effects.

Oracles: closed-form statistics of the noise (Poisson and Gaussian variances),
the kernels' moments, OpenCV's own JPEG codec, and synthetic images with exact
pixel coverage (jaxservo.synthetic) for the detector.

Tolerances:
  BLUR_MEDIAN_TOL  the issue's bound: median vertex error under a Gaussian blur
                   of sigma <= 2 px (or defocus of radius <= 3 px) [px].
  BLUR_MAX_TOL     the largest vertex error in those images [px] (measured
                   0.025 px at sigma 2 on 24 poses; 4x margin).
  NOISY_MEDIAN_TOL median vertex error with photon and read noise on top of a
                   sigma 1.5 blur [px].
  SATURATED_MEDIAN_TOL the issue's bound: median vertex error when the light
                   ground is saturated (exposure 1.3), sharp or under a blur of
                   sigma 1.5 px [px] (the area cut alone: 0.12 and 0.63 px).
  SATURATED_MAX_TOL the largest vertex error in those images [px] (measured
                   0.041 px sharp and 0.038 px at sigma 1.5 on 12 poses; 3.5x
                   margin).
"""

from __future__ import annotations

import dataclasses

import cv2
import jax
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import jaxservo as js
from jaxservo import config, detect, synthetic
from jaxservo.sensor import SensorModel, apply_sensor, disc_kernel, motion_kernel

BLUR_MEDIAN_TOL = 0.1
BLUR_MAX_TOL = 0.1
NOISY_MEDIAN_TOL = 0.1
SATURATED_MEDIAN_TOL = 0.1
SATURATED_MAX_TOL = 0.15


def _uniform(level: int, shape=(256, 256)) -> np.ndarray:
    return np.full(shape, level, np.uint8)


@settings(max_examples=20, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    shape=st.sampled_from([(7, 9), (32, 40), (16, 16, 3)]),
)
def test_the_default_sensor_is_ideal(seed, shape):
    img = np.random.default_rng(seed % 1000).integers(0, 256, shape).astype(np.uint8)
    model = SensorModel(seed=seed)
    assert model.ideal
    out = apply_sensor(img, model, frame=3)
    assert out.dtype == np.uint8 and np.array_equal(out, img) and out is not img


@pytest.mark.parametrize("radius", [0.7, 2.0, 3.5])
def test_disc_kernel_is_a_normalized_disc(radius):
    k = disc_kernel(radius).astype(np.float64)
    assert abs(k.sum() - 1) < 1e-6
    # The unnormalized area is pi r^2 (up to the 8 x 8 sampling of the edge pixels).
    area = k.sum() / k.max()
    assert abs(area - np.pi * radius**2) < 0.05 * np.pi * radius**2 + 0.5
    assert np.allclose(k, k.T) and np.allclose(k, k[::-1])


@pytest.mark.parametrize("motion", [(6.0, 0.0), (0.0, -4.0), (3.0, 4.0)])
def test_motion_kernel_moments(motion):
    k = motion_kernel(np.asarray(motion)).astype(np.float64)
    n = k.shape[0] // 2
    v, u = np.mgrid[-n : n + 1, -n : n + 1]
    assert abs(k.sum() - 1) < 1e-6
    assert abs((k * u).sum()) < 1e-6 and abs((k * v).sum()) < 1e-6  # centred
    L = np.hypot(*motion)
    d = np.asarray(motion) / L
    along = u * d[0] + v * d[1]
    across = -u * d[1] + v * d[0]
    # A uniform motion of length L: variance L^2 / 12 along it (+ the bilinear
    # spread, at most 1/4 px^2 per axis); none across.
    assert abs((k * along**2).sum() - L**2 / 12) < 0.3
    assert (k * across**2).sum() < 0.3


def test_blur_keeps_the_mean_level():
    img = np.zeros((120, 160), np.uint8)
    img[40:80, 50:110] = 200
    for model in (
        SensorModel(blur_sigma_px=2.0),
        SensorModel(defocus_px=3.0),
        SensorModel(exposure_time_s=0.01),
    ):
        out = apply_sensor(img, model, motion_px_per_s=np.array([500.0, 200.0]))
        assert abs(out.astype(float).mean() - img.astype(float).mean()) < 0.5, model
        assert not np.array_equal(out, img)


@pytest.mark.parametrize("level", [30, 128, 220])
def test_photon_and_read_noise_statistics(level):
    fw, rn = 2000.0, 15.0
    out = apply_sensor(_uniform(level, (400, 400)), SensorModel(full_well_e=fw, read_noise_e=rn, seed=1))
    x = level / 255.0
    # Electrons: Poisson(x fw) + N(0, rn^2); in grey levels times 255 / fw, plus
    # the uint8 quantization's 1/12.
    var = (x * fw + rn**2) * (255.0 / fw) ** 2 + 1.0 / 12.0
    got = out.astype(float)
    n = got.size
    assert abs(got.mean() - level) < 4 * np.sqrt(var / n) + 0.05
    # The sample variance's standard error is about var sqrt(2 / n).
    assert abs(got.var() - var) < 5 * var * np.sqrt(2.0 / n)


def test_noise_is_seeded_per_frame():
    img = _uniform(128, (64, 64))
    model = SensorModel(full_well_e=500.0, read_noise_e=5.0, seed=7)
    a, b = apply_sensor(img, model, frame=2), apply_sensor(img, model, frame=2)
    assert np.array_equal(a, b)
    assert not np.array_equal(a, apply_sensor(img, model, frame=3))
    assert not np.array_equal(a, apply_sensor(img, dataclasses.replace(model, seed=8), frame=2))


def test_exposure_and_gamma_map_the_levels():
    levels = np.arange(256, dtype=np.uint8).reshape(16, 16)
    out = apply_sensor(levels, SensorModel(exposure=2.0, gamma=2.2))
    x = np.clip(2.0 * np.arange(256) / 255.0, 0, 1) ** (1 / 2.2)
    expect = np.round(x * 255).astype(np.uint8).reshape(16, 16)
    assert np.abs(out.astype(int) - expect).max() <= 1  # float32 arithmetic at a rounding tie
    assert (out[levels >= 128] == 255).all()  # saturated


@pytest.mark.parametrize("shape", [(64, 80), (64, 80, 3)])
def test_jpeg_is_opencvs_codec(shape):
    rng = np.random.default_rng(0)
    img = cv2.GaussianBlur(rng.integers(0, 256, shape).astype(np.uint8), (0, 0), 2.0)
    out = apply_sensor(img, SensorModel(jpeg_quality=80))
    bgr = img if img.ndim == 2 else cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
    _, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, 80])
    ref = cv2.imdecode(buf, cv2.IMREAD_GRAYSCALE if img.ndim == 2 else cv2.IMREAD_COLOR)
    ref = ref if img.ndim == 2 else cv2.cvtColor(ref, cv2.COLOR_BGR2RGB)
    assert np.array_equal(out, ref)
    assert not np.array_equal(out, img)
    psnr = 10 * np.log10(255.0**2 / np.mean((out.astype(float) - img) ** 2))
    assert psnr > 30, psnr


_BAD = {
    "exposure": [0.0, -1.0, 1e3],
    "defocus_px": [-0.1, 50.0],
    "blur_sigma_px": [-1.0, 21.0],
    "exposure_time_s": [-0.01, 2.0],
    "full_well_e": [-5.0, 3.0, 1e9],
    "read_noise_e": [-1.0, 1e5],
    "gamma": [0.0, 0.1, 9.0],
    "jpeg_quality": [-1, 101],
    "seed": [-1, 2**33],
}


@settings(max_examples=60, deadline=None)
@given(field=st.sampled_from(sorted(_BAD)), data=st.data())
def test_bad_sensor_fields_name_the_field(field, data):
    value = data.draw(st.sampled_from(_BAD[field] + ["x", None, True, float("nan")]))
    with pytest.raises(config.ConfigError) as e:
        config.from_dict(SensorModel, {field: value}, prefix="sensor.")
    assert f"sensor.{field}" in str(e.value)


def test_read_noise_needs_a_full_well():
    with pytest.raises(config.ConfigError, match="read_noise_e"):
        config.from_dict(SensorModel, {"read_noise_e": 3.0})


@pytest.mark.parametrize("image", [np.zeros((4, 4), np.float32), np.zeros((4, 4, 3, 1), np.uint8)])
def test_bad_images_are_refused(image):
    with pytest.raises(ValueError, match="apply_sensor: image must be"):
        apply_sensor(image, SensorModel(blur_sigma_px=1.0))


# --------------------------------------------------------------------------- detection


def _views(n: int):
    cam = js.flea3()
    out = []
    for i in range(n):
        R, t = js.sample_face_pose(jax.random.PRNGKey(i), cam, depth_range=(0.24, 0.64), max_tilt=0.61)
        R = np.asarray(R) @ np.diag([1.0, -1.0, -1.0])
        p_o = np.asarray(js.square(0.02).vertices())
        a = np.linspace(0, 2 * np.pi, 32, endpoint=False)
        centre = 0.55 * p_o[0]  # 0.45 of the way from vertex 1 to the centre
        circle = centre + 0.0015 * np.stack([np.cos(a), np.sin(a), 0 * a], -1)
        proj = lambda p: np.asarray(js.project(cam, p @ R.T + np.asarray(t)))  # noqa: E731
        out.append((proj(p_o), proj(circle)))
    return out


@pytest.fixture(scope="module")
def views():
    return [(uv, synthetic.square_image(uv, marker=c)) for uv, c in _views(12)]


def _errors(views, model: SensorModel, cfg: detect.DetectorConfig | None = None) -> np.ndarray:
    errs = []
    for i, (uv, img) in enumerate(views):
        det = detect.detect_square(apply_sensor(img, model, frame=i), cfg or detect.DetectorConfig())
        assert det.ok and det.label_source == "marker", (model, i, det.reason)
        errs.append(np.linalg.norm(det.uv - uv, axis=1))
    return np.concatenate(errs)


@pytest.mark.parametrize(
    "model",
    [SensorModel(blur_sigma_px=s) for s in (1.0, 1.5, 2.0)] + [SensorModel(defocus_px=3.0)],
    ids=["sigma1", "sigma1.5", "sigma2", "defocus3"],
)
def test_detector_is_unbiased_under_blur(views, model):
    e = _errors(views, model)
    assert np.median(e) < BLUR_MEDIAN_TOL, np.median(e)
    assert e.max() < BLUR_MAX_TOL, e.max()


@pytest.mark.parametrize("sigma", [0.0, 1.5], ids=["sharp", "sigma1.5"])
def test_detector_fits_a_saturated_ground(views, sigma):
    # Exposure 1.3: the ground (230) clips at 255 after the blur, so the grey level
    # is not linear in the dark coverage on the edges' light side.
    model = SensorModel(exposure=1.3, blur_sigma_px=sigma)
    e = _errors(views, model)
    assert np.median(e) < SATURATED_MEDIAN_TOL, np.median(e)
    assert e.max() < SATURATED_MAX_TOL, e.max()
    if sigma > 0:
        # Without the clipped-edge fit the same images are off by more than the
        # bound (so the test can fail).
        blind = _errors(views, model, detect.DetectorConfig(saturation=None))
        assert np.median(blind) > 3 * SATURATED_MEDIAN_TOL, np.median(blind)
    with pytest.raises(js.ConfigError, match="detector.saturation"):
        detect.DetectorConfig(saturation=256.0).check("detector.")


def test_detector_under_blur_and_noise(views):
    model = SensorModel(blur_sigma_px=1.5, full_well_e=5000.0, read_noise_e=10.0, seed=3)
    e = _errors(views, model)
    assert np.median(e) < NOISY_MEDIAN_TOL, np.median(e)


def test_detector_linearizes_a_known_gamma(views):
    model = SensorModel(gamma=2.2, blur_sigma_px=1.5)
    errs = []
    for i, (uv, img) in enumerate(views):
        det = detect.detect_square(apply_sensor(img, model, frame=i), detect.DetectorConfig(gamma=2.2))
        assert det.ok, det.reason
        errs.append(np.linalg.norm(det.uv - uv, axis=1))
    assert np.median(np.concatenate(errs)) < BLUR_MEDIAN_TOL
    # Not told, the same images are off by more than the bound (so the test can fail).
    blind = [
        detect.detect_square(apply_sensor(img, model, frame=i)).uv - uv for i, (uv, img) in enumerate(views)
    ]
    assert np.median(np.linalg.norm(np.concatenate(blind), axis=1)) > 3 * BLUR_MEDIAN_TOL
