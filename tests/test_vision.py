"""Rendered images and vertex detection (issue 7): the detector against synthetic
images with known sub-pixel vertices, the renderer's intrinsics against the
projection, the depth experiment and a closed-loop episode from images.

Tolerances (px unless stated):
  SYNTH_TOL    detector on synthetic squares with exact pixel coverage (8 x 8
               samples per pixel: the oracle itself is quantized to 1/16 px on an
               edge aligned with the pixel grid; typical errors are 0.003).
  SYNTH_NOISE_TOL  the same with Gaussian grey-level noise (sigma 3 of 255).
  RENDER_TOL   the issue's bound: projected vertices on the rendered corners.
  RENDER_BIAS  mean signed error over all rendered vertices (a half-pixel
               convention error or a wrong principal point would show here).
  LOOP_TRANSIENT_TOL  largest difference of the true image between the image
               loop and the same episode on MuJoCo C with exact projections,
               while the latter's error is above 5 px (the transient).
  LOOP_IMAGE_TOL   the same over the whole episode: near the goal, L_hat of the
               2 cm square is ill-conditioned (condition number ~3000), and the
               detection's sub-pixel changes (and the P3P root they pick) kick
               the camera by 1-2 px, where exact projections do not.
"""

from __future__ import annotations

import math

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxservo as js
from jaxservo import detect, render, synthetic
from jaxservo.arm import load_mj_model, make_arm
from jaxservo.arm_c import c_controller, rollout_c
from jaxservo.camera import project
from jaxservo.scenario import GainConfig, RunConfig, build_scenario
from jaxservo.vision import VisionDepthConfig, VisionServoConfig, run_vision_depth, target_poses

#: The second tier (pyproject.toml): see the README's test commands.
pytestmark = pytest.mark.tier2

SYNTH_TOL = 0.05
SYNTH_NOISE_TOL = 0.1
RENDER_TOL = 0.5
RENDER_BIAS = 0.03
LOOP_TRANSIENT_TOL = 1.0
LOOP_IMAGE_TOL = 3.0

SS = 8  # synthetic supersampling


@pytest.fixture(scope="module")
def scene():
    m = load_mj_model()
    arm = make_arm(m)
    with render.Renderer(m) as r:
        yield m, arm, r


def _synthetic(uv: np.ndarray, size=(1280, 1024), marker: np.ndarray | None = None, noise=0.0, seed=0):
    """:func:`jaxservo.synthetic.square_image` (exact pixel coverage, 8 x 8 samples
    per pixel), with optional Gaussian grey-level noise of ``noise``."""
    img = synthetic.square_image(uv, size, marker, supersample=SS).astype(np.float64)
    if noise:
        img += noise * np.random.default_rng(seed).standard_normal(img.shape)
    return np.clip(np.round(img), 0, 255).astype(np.uint8)


def _square_view(cam, key, depth_range=(0.24, 0.64), tilt=0.61):
    """Projected vertices (4, 2) of a random square pose (tilt [rad]), and of its marker circle (32, 2)."""
    R, t = js.sample_face_pose(key, cam, depth_range=depth_range, max_tilt=tilt)
    R = np.asarray(R) @ np.diag([1.0, -1.0, -1.0])
    p_o = np.asarray(js.square(0.02).vertices())
    a = np.linspace(0, 2 * np.pi, 32, endpoint=False)
    centre = p_o[0] + 0.45 * (0 - p_o[0])
    circle = centre + 0.0015 * np.stack([np.cos(a), np.sin(a), 0 * a], -1)
    proj = lambda p: np.asarray(project(cam, jnp.asarray(p @ R.T + np.asarray(t))))  # noqa: E731
    return proj(p_o), proj(circle)


def test_detector_on_synthetic_squares():
    cam = js.flea3()
    worst, worst_noisy = 0.0, 0.0
    for i in range(12):
        uv, circle = _square_view(cam, jax.random.PRNGKey(i))
        det = detect.detect_square(_synthetic(uv, marker=circle))
        assert det.ok and det.label_source == "marker", det.reason
        worst = max(worst, np.abs(det.uv - uv).max())
        if i < 4:
            noisy = detect.detect_square(_synthetic(uv, marker=circle, noise=3.0, seed=i))
            assert noisy.ok, noisy.reason
            worst_noisy = max(worst_noisy, np.abs(noisy.uv - uv).max())
    assert worst < SYNTH_TOL, worst
    assert worst_noisy < SYNTH_NOISE_TOL, worst_noisy


def test_detector_reports_failures_and_keeps_labels():
    cam = js.flea3()
    uv, circle = _square_view(cam, jax.random.PRNGKey(3), depth_range=(0.3, 0.3))
    for image, reason in (
        (np.full((1024, 1280), 200, np.uint8), "no dark convex quadrilateral"),
        (_synthetic(uv - uv.min(axis=0) - 20.0, marker=None), detect.PARTLY_OUTSIDE),  # cut by the border
        (_synthetic(uv, marker=None), "vertex 1 not identified"),  # no marker, no reference
    ):
        det = detect.detect_square(image)
        assert not det.ok and reason in det.reason, det.reason
        assert np.isnan(det.uv).all() and det.uv.shape == (4, 2)
    two = np.minimum(
        _synthetic(uv, marker=circle), _synthetic(uv + [400.0, 0.0], marker=circle + [400.0, 0.0])
    )
    det = detect.detect_square(two)
    assert not det.ok and "2 candidate squares" in det.reason
    with pytest.raises(js.ConfigError, match="detector.min_contrast"):
        detect.DetectorConfig(min_contrast=0).check("detector.")
    # Without a marker, labels follow the previous frame's through a turn of 120 deg.
    centre = uv.mean(axis=0)
    ref = uv
    for k in range(1, 7):
        a = math.radians(20 * k)
        rot = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
        uv_k = (uv - centre) @ rot.T + centre + [3.0 * k, -2.0 * k]
        det = detect.detect_square(_synthetic(uv_k), reference=ref)
        assert det.ok and det.label_source == "reference"
        np.testing.assert_allclose(det.uv, uv_k, atol=SYNTH_TOL)
        ref = det.uv


def test_gl_backend_and_errors(monkeypatch):
    assert render.gl_backend() in render.GL_BACKENDS
    assert render._probe("no_such_platform") is not None
    monkeypatch.delenv("MUJOCO_GL", raising=False)
    with pytest.raises(render.RenderError, match="no_such_platform"):
        render.gl_backend.__wrapped__(("no_such_platform",))
    # the fallback: the first platform that makes a context wins
    assert render.gl_backend.__wrapped__(("no_such_platform", "egl")) == "egl"
    with pytest.raises(render.RenderError, match="unknown OpenGL platform"):
        render._gl_context("glx", 8, 8)
    with pytest.raises(render.RenderError, match="supersample"):
        render.Renderer(load_mj_model(), supersample=5)


def _rendered_errors(r, arm, cam_for_projection, n_per_range=4):
    cfg = VisionDepthConfig(poses_per_range=n_per_range)
    p_o = np.asarray(js.square(0.02).vertices())
    R_w_o, t_w_o = np.asarray(arm.R_w_o[0]), np.asarray(arm.t_w_o[0])
    errs = []
    for e, rng in enumerate(cfg.depth_ranges):
        R_c_o, t_c_o = target_poses(cfg, arm, jax.random.PRNGKey(e), rng)
        for R, t in zip(R_c_o, t_c_o, strict=True):
            R_w_c = R_w_o @ R.T
            det = detect.detect_square(r.render_at(R_w_c, t_w_o - R_w_c @ t))
            assert det.ok, det.reason
            uv = np.asarray(project(cam_for_projection, jnp.asarray(p_o @ R.T + t)))
            errs.append(det.uv - uv)
    return np.asarray(errs)


def test_rendered_corners_match_the_intrinsics(scene):
    """MuJoCo's fovy -> f = (H / 2) / tan(fovy / 2), principal point ((W-1)/2, (H-1)/2):
    the projected vertices land on the detected corners of rendered images."""
    m, arm, r = scene
    cam_pos = m.cam_pos.copy()
    err = _rendered_errors(r, arm, arm.camera)
    assert np.abs(err).max() < RENDER_TOL
    assert np.abs(err.reshape(-1, 2).mean(axis=0)).max() < RENDER_BIAS
    np.testing.assert_array_equal(m.cam_pos, cam_pos)  # the caller's model is untouched
    # The check has power: a focal length 1 % off, or the principal point at W/2, fails it.
    wrong_f = js.Camera(arm.camera.fx * 1.01, arm.camera.fy * 1.01, arm.camera.cx, arm.camera.cy, 1280, 1024)
    assert np.abs(_rendered_errors(r, arm, wrong_f, 1)).max() > RENDER_TOL
    half = js.Camera(arm.camera.fx, arm.camera.fy, 640.0, 512.0, 1280, 1024)
    assert np.abs(_rendered_errors(r, arm, half, 1).reshape(-1, 2).mean(axis=0)).min() > RENDER_BIAS
    # The eye-in-hand camera (MJCF camera "eye") agrees with the eye site's pose.
    sc = build_scenario(RunConfig(rounding=False))
    det = detect.detect_square(r.render(np.asarray(sc.q_star)))
    assert det.ok
    np.testing.assert_allclose(det.uv, np.asarray(sc.episode.uv_star), atol=RENDER_TOL)


def test_vision_depth_experiment(scene):
    m, arm, r = scene
    cfg = VisionDepthConfig(poses_per_range=8, supersample=1)
    res = run_vision_depth(cfg, r, arm)
    assert len(res["experiments"]) == 3
    for ex in res["experiments"]:
        assert ex["detected"] == ex["poses"] == 8 and not ex["failures"]
        px = ex["pixel_error"]
        assert px["rounding_model"]["rms_per_coordinate_px"] > 0.15  # uniform rounding: 0.29 expected
        assert px["detection"]["rms_per_coordinate_px"] < px["rounding_model"]["rms_per_coordinate_px"] / 3
        for name in ("detected", "rounded"):
            row = ex["depth"][name]
            assert row["valid_rate"] == 1.0
            assert row["triplet_difference"]["max"] < 0.05
        assert ex["depth"]["exact"]["depth_error"]["max"] < 1e-9
        assert ex["depth"]["detected"]["depth_error"]["rms"] < ex["depth"]["rounded"]["depth_error"]["rms"]


def _short_scenario(**kw) -> RunConfig:
    """The paper's arm scenario from nearer (5 cm back, 15 deg about the axis) at
    lambda = 2: settles in about 2.5 s."""
    base = dict(
        initial_offset=(0.01, -0.01, -0.05),
        initial_rotation_deg=(2.0, -2.0, 15.0),
        gain=GainConfig(2.0, 2.0),
        compare_rules=False,
    )
    return RunConfig(**{**base, **kw})


def test_servo_from_images_matches_the_c_loop(scene, tmp_path):
    """A short episode with images in the loop follows the same episode on MuJoCo C
    fed exact projections (the detection error is a few hundredths of a pixel)."""
    from jaxservo import vision_runner

    m, arm, r = scene
    sc_cfg = _short_scenario(
        duration=4.0,
        rounding=False,
        settle_px=2.0,  # near the goal, sub-pixel changes kick the ill-conditioned L_hat by ~1 px
    )
    # Supersampled 2x (the shipped config's default): with the renderer's 4x
    # multisampling alone, the nearly pixel-aligned edges near the goal are
    # quantized to quarter-pixel coverage steps, the vertices move by up to 0.3 px
    # from frame to frame, and the kicks they give the ill-conditioned L_hat decide
    # when a 2 px band is entered for good (settling 2.4-3.2 s against the C loop's
    # 2.2 s, depending on the detector's details); 2x: 0.16 px, 2.21 s.
    cfg = VisionServoConfig(scenario=sc_cfg, supersample=2, compare_mjx=False, strip_frames=4)
    res = vision_runner.run_servo_job(cfg, tmp_path)
    s, h = res["summary"], res["history"]
    assert s["detection_failures"] == 0 and h["detected"].all()
    assert s["settled"] and s["settling_time_s"] < 3.5
    assert s["detection_error_px"]["max_vertex"] < RENDER_TOL
    # the same episode on MuJoCo C with exact projections
    sc = build_scenario(sc_cfg)
    settings = sc_cfg.settings()
    c = rollout_c(
        load_mj_model(timestep=sc_cfg.physics_dt),
        sc.arm,
        c_controller(sc.arm, sc.target, settings),
        sc.episode,
        jax.random.key(0),
        frames=len(h["t"]),
        settings=settings,
    )
    diff = np.linalg.norm(h["uv_exact"] - c.uv, axis=-1).max(axis=-1)
    c_err = np.linalg.norm(c.uv - np.asarray(sc.episode.uv_star), axis=-1).max(axis=-1)
    print(
        f"transient {diff[c_err > 5.0].max():.3f} px, episode {diff.max():.3f} px,"
        f" joints {np.abs(h['q'] - c.q).max():.2e} rad"
    )
    assert diff[c_err > 5.0].max() < LOOP_TRANSIENT_TOL
    assert diff.max() < LOOP_IMAGE_TOL
    assert np.abs(h["q"] - c.q).max() < 0.02  # 8e-3 rad seen: the same ill-conditioned direction
    c_st = js.vision_law.settling(
        jnp.asarray(c_err), sc_cfg.settle_px, s["frame_dt_s"], sc_cfg.settle_dwell_s
    )
    assert bool(c_st.settled) and abs(float(c_st.time) - s["settling_time_s"]) < 0.5
    for name in ("strip.png", "camera.mp4", "summary.json", "history.npz", "images_vs_mjx.png"):
        assert (tmp_path / name).stat().st_size > 0
    assert cv2.imread(str(tmp_path / "strip.png")).shape[1] == 4 * 400
    video = cv2.VideoCapture(str(tmp_path / "camera.mp4"))
    assert int(video.get(cv2.CAP_PROP_FRAME_COUNT)) == len(h["t"])


@pytest.mark.parametrize(
    "job,yaml_text,field",
    [
        ("servo", "supersample: 5\n", "supersample"),
        ("servo", "scenario: {target: cuboid}\n", "scenario.target"),
        ("depth", "detector: {marker_fraction: 1.5}\n", "detector.marker_fraction"),
        ("depth", "depth_ranges: [[0.5, 0.3]]\n", "depth_ranges[0]"),
    ],
)
def test_vision_command_names_a_bad_field(tmp_path, capsys, job, yaml_text, field):
    from jaxservo.cli import main

    p = tmp_path / "bad.yaml"
    p.write_text(yaml_text)
    assert main(["vision", job, "--config", str(p), "--out", str(tmp_path / "o")]) == 2
    assert f"'{field}'" in capsys.readouterr().err


class _Blinking:
    """A renderer whose eye camera shows a blank image at the loop's frames in
    ``blank``, or always; the first two calls are the desired and initial images."""

    def __init__(self, renderer, blank=None):
        self.r, self.blank, self.calls = renderer, blank, -3

    def render(self, q):
        self.calls += 1
        image = self.r.render(q)
        if self.blank is None or self.calls in self.blank:
            return np.full_like(image, 200)
        return image


def test_servo_counts_failed_detections_and_stops_the_arm(scene):
    from jaxservo.vision import servo_from_images

    m, arm, r = scene
    sc_cfg = _short_scenario(duration=1.0)
    cfg = VisionServoConfig(scenario=sc_cfg, supersample=1, compare_mjx=False)
    s, h = servo_from_images(cfg, _Blinking(r, blank={10, 11, 12}))
    assert s["detection_failures"] == 3
    np.testing.assert_array_equal(np.nonzero(~h["detected"])[0], [10, 11, 12])
    assert np.isnan(h["uv"][10:13]).all() and not np.isnan(h["uv"][9]).any()
    np.testing.assert_array_equal(h["v_c"][10:13], 0.0)  # no command without an image
    assert np.isinf(h["pixel_error"][10:13]).all()
    with pytest.raises(js.ConfigError, match="scenario.desired_depth"):
        servo_from_images(cfg, _Blinking(r))
