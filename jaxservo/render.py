"""Offscreen images of the shipped scene with MuJoCo's renderer (paper section IV-B).

The eye-in-hand camera ``eye`` renders at the arm's joint angles; the world
camera ``probe`` (same fovy and resolution) renders from any camera pose, with
the robot's geoms (group 2) hidden, for experiments on the target alone. Images
are ``(height, width, 3)`` uint8 RGB, row 0 at the top, so that pixel ``(u, v)``
(the centre of the top-left pixel at (0, 0), :mod:`jaxservo.camera`) is
``image[v, u]``.

OpenGL: EGL (headless GPU or Mesa) or OSMesa. :func:`gl_backend` picks one: the
``MUJOCO_GL`` environment variable if it names one, else the first of
:data:`GL_BACKENDS` that can make a context, probed in a subprocess (the choice
is fixed once PyOpenGL is imported, so it cannot be retried in-process). The
GL context is created here, not by ``mujoco.Renderer``, so the choice does not
depend on ``MUJOCO_GL`` being set before ``import mujoco``.

Lens distortion (:func:`distortion_maps`, :func:`distort_image`, the
``lens`` option of :class:`Renderer`): MuJoCo renders a pinhole. A distorted
image is resampled from a pinhole image with the same focal length rendered
``margin_px`` wider on every side (the corners of a barrel lens see further
out than the pinhole's): output pixel ``(u, v)`` takes the pinhole render's
value at ``K (undistort(K^-1 (u, v))) + margin`` (bilinear, ``cv2.remap``), on
the supersampled grid, before the box filter. Resampling error (measured in
tests/test_render_distortion.py): with a zero lens the path reproduces the
plain render (the map is the identity shifted by whole sub-pixels) to within
1 grey level at all but ~1e-5 of the pixels (the wider frustum rounds
differently and a multisample on an edge flips), the detected square's
vertices to 0.003 px; with a barrel lens (the image corners see 28 px beyond
the pinhole's), the square's vertices (detected after ``cv2.undistort``) land
within 0.10 px (rms 0.02 px) of :func:`jaxservo.project` through the lens. The bilinear remap
blurs an edge by at most a sub-pixel before the box filter. The maps cost one
undistortion per output sub-pixel, once per renderer (a few seconds on a CPU).

This module is I/O (a GL context is state); the numerical core never imports it.
"""

from __future__ import annotations

import copy
import functools
import os
import subprocess
import sys

import mujoco
import numpy as np

from jaxservo.camera import Camera, undistort_pixels
from jaxservo.distortion import Distortion

#: OpenGL platforms tried, in order, when ``MUJOCO_GL`` does not name one.
GL_BACKENDS = ("egl", "osmesa")
#: MuJoCo camera frame (-z forward, +y up) from the paper's (z forward, y down).
_R_C_MJ = np.diag([1.0, -1.0, -1.0])
#: Geom group of the robot's links (hidden by :meth:`Renderer.render_at`).
ROBOT_GROUP = 2

_PROBE = (
    "import sys; b = sys.argv[1]; "
    "from importlib import import_module; "
    "c = import_module('mujoco.' + b).GLContext(16, 16); c.make_current(); c.free()"
)


class RenderError(RuntimeError):
    """No OpenGL platform could make a context, or the model cannot be rendered."""


def _probe(backend: str) -> str | None:
    """``None`` if ``backend`` makes a GL context in a fresh process, else its error."""
    env = dict(os.environ, MUJOCO_GL=backend, PYOPENGL_PLATFORM=backend)
    try:
        r = subprocess.run(
            [sys.executable, "-c", _PROBE, backend], env=env, capture_output=True, text=True, timeout=60
        )
    except subprocess.TimeoutExpired:
        return "timed out"
    if r.returncode == 0:
        return None
    lines = (r.stderr or r.stdout).strip().splitlines()
    return lines[-1] if lines else f"exit status {r.returncode}"


@functools.cache
def gl_backend(candidates: tuple[str, ...] = GL_BACKENDS) -> str:
    """The OpenGL platform to render with: ``MUJOCO_GL`` if it is one of
    :data:`GL_BACKENDS`, else the first of ``candidates`` that works. Raises
    :class:`RenderError` naming each failure."""
    env = os.environ.get("MUJOCO_GL", "").strip().lower()
    if env in GL_BACKENDS:
        return env
    errors = {}
    for b in candidates:
        err = _probe(b)
        if err is None:
            return b
        errors[b] = err
    raise RenderError(
        "no offscreen OpenGL platform works here ("
        + "; ".join(f"{b}: {e}" for b, e in errors.items())
        + "). Install Mesa's EGL (libegl1) or OSMesa (libosmesa6), or set MUJOCO_GL."
    )


def _gl_context(backend: str, width: int, height: int):
    if backend not in GL_BACKENDS:
        raise RenderError(f"unknown OpenGL platform {backend!r}; expected one of {GL_BACKENDS}")
    platform = os.environ.get("PYOPENGL_PLATFORM")
    if platform and platform.lower() != backend:
        raise RenderError(f"PYOPENGL_PLATFORM={platform!r} is set, which conflicts with {backend!r}")
    if backend == "egl":
        from mujoco.egl import GLContext
    else:
        from mujoco.osmesa import GLContext
    try:
        ctx = GLContext(width, height)
        ctx.make_current()
    except Exception as e:  # PyOpenGL raises several types
        raise RenderError(f"could not make a {backend} OpenGL context: {e}") from e
    return ctx


def mujoco_camera(m: mujoco.MjModel, name: str = "eye", lens: Distortion | None = None) -> Camera:
    """The :class:`jaxservo.Camera` that MuJoCo's camera ``name`` renders: square
    pixels of ``f = (H / 2) / tan(fovy / 2)`` px, the principal point at the image
    centre ``((W - 1) / 2, (H - 1) / 2)``, and ``lens`` as its distortion (what a
    :class:`Renderer` with that lens produces). Float64 NumPy intrinsics."""
    cam = m.camera(name).id
    w, h = (int(x) for x in m.cam_resolution[cam])
    f = (h / 2.0) / np.tan(np.radians(float(m.cam_fovy[cam])) / 2.0)
    return Camera(float(f), float(f), (w - 1) / 2.0, (h - 1) / 2.0, w, h, distortion=lens)


def lens_margin(camera: Camera) -> int:
    """The smallest margin [px] (plus 2 for the interpolation) that a pinhole render
    with ``camera``'s ``K`` needs on every side to cover the distorted image: the
    largest distance by which the undistorted border pixels leave the image.
    Raises :class:`RenderError` if the undistortion does not converge on the
    border (a lens that folds over inside the image)."""
    w, h = camera.width, camera.height
    u = np.arange(-0.5, w, 0.5)
    v = np.arange(-0.5, h, 0.5)
    border = np.concatenate(
        [
            np.stack([u, np.full_like(u, -0.5)], -1),
            np.stack([u, np.full_like(u, h - 0.5)], -1),
            np.stack([np.full_like(v, -0.5), v], -1),
            np.stack([np.full_like(v, w - 0.5), v], -1),
        ]
    )
    src = _undistorted_pixels(camera, border)
    out = max(
        -0.5 - src[:, 0].min(),
        src[:, 0].max() - (w - 0.5),
        -0.5 - src[:, 1].min(),
        src[:, 1].max() - (h - 0.5),
    )
    return int(np.ceil(max(out - 1e-6, 0.0))) + 2  # 1e-6: rounding of a zero lens


def _undistorted_pixels(camera: Camera, uv: np.ndarray) -> np.ndarray:
    """Pixels ``uv`` (n, 2) of the distorted ``camera`` -> the pinhole pixels (same
    ``K``) of their undistorted rays, float64 where JAX has it (else float32,
    here: a few 1e-4 px). Raises :class:`RenderError` where it did not converge."""
    import jax
    import jax.numpy as jnp

    dtype = jnp.float64 if jax.config.jax_enable_x64 else jnp.float32
    cam = camera.astype(dtype)
    xy, ok = undistort_pixels(cam, jnp.asarray(uv, dtype))
    if not bool(np.all(np.asarray(ok))):
        raise RenderError("the lens's undistortion does not converge inside the image (it folds over)")
    xy = np.asarray(xy, np.float64)
    K = np.asarray(cam.K, np.float64)
    return np.stack([K[0, 0] * xy[:, 0] + K[0, 2], K[1, 1] * xy[:, 1] + K[1, 2]], -1)


def distortion_maps(camera: Camera, margin_px: int, supersample: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """``cv2.remap`` maps from a pinhole render to ``camera``'s distorted image.

    The pinhole render has ``camera``'s ``fx, fy``, its principal point moved to
    ``(cx + margin_px, cy + margin_px)`` and size ``(W + 2 margin_px, H + 2 margin_px)``,
    times ``supersample``; the output is the distorted image at ``supersample``
    times ``(W, H)`` (box-filter it down, :func:`distort_image`). Returns
    ``(map_x, map_y)``, float32 ``(s H, s W)``: sub-pixel ``(i, j)`` of the output
    (centre ``((j + 0.5) / s - 0.5, (i + 0.5) / s - 0.5)`` in output pixels) reads
    the render at ``(map_x, map_y)`` (its sub-pixel coordinates). Computed once per
    camera (one undistortion per output sub-pixel). Raises :class:`RenderError` if
    a source point falls outside the render (margin too small: :func:`lens_margin`).
    """
    s, m = int(supersample), int(margin_px)
    if s < 1 or m < 0:
        raise RenderError(f"supersample must be >= 1 and margin_px >= 0, got {supersample!r}, {margin_px!r}")
    W, H = s * camera.width, s * camera.height
    jj, ii = np.meshgrid(np.arange(W), np.arange(H))
    uv = np.stack([(jj.ravel() + 0.5) / s - 0.5, (ii.ravel() + 0.5) / s - 0.5], -1)
    src = _undistorted_pixels(camera, uv) + m  # pixels of the margin render
    src = s * (src + 0.5) - 0.5  # its sub-pixels
    lo, hi_x, hi_y = -0.5, s * (camera.width + 2 * m) - 0.5, s * (camera.height + 2 * m) - 0.5
    if src[:, 0].min() < lo or src[:, 1].min() < lo or src[:, 0].max() > hi_x or src[:, 1].max() > hi_y:
        raise RenderError(
            f"margin_px={m} is too small for this lens (it needs {lens_margin(camera)}: lens_margin)"
        )
    map_x = src[:, 0].reshape(H, W).astype(np.float32)
    map_y = src[:, 1].reshape(H, W).astype(np.float32)
    return map_x, map_y


def distort_image(pinhole_image: np.ndarray, maps: tuple[np.ndarray, np.ndarray], supersample: int = 1):
    """The distorted image ``(H, W, ...)`` uint8 from a supersampled margin render and
    :func:`distortion_maps`: bilinear ``cv2.remap`` (border: edge pixels), then the
    ``s x s`` box filter (``cv2.INTER_AREA``) when ``supersample = s > 1``."""
    import cv2

    map_x, map_y = maps
    out = cv2.remap(pinhole_image, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    if supersample > 1:
        H, W = map_x.shape
        return cv2.resize(out, (W // supersample, H // supersample), interpolation=cv2.INTER_AREA)
    return out


class Renderer:
    """Offscreen renderer of one MuJoCo model's cameras (a context manager).

    It keeps its own copy of the model and its own ``MjData``: rendering never
    changes the caller's. ``camera`` is the eye-in-hand camera's name and
    ``probe`` the world camera's (see the module docstring); both have the same
    resolution. Sites are hidden. ``supersample = s`` renders ``s`` times the
    resolution and averages each ``s x s`` block (a box filter over the pixel,
    as a sensor integrates), on top of the model's multisampling
    (``<quality offsamples>``; 4 here, which alone quantizes an edge nearly
    aligned with the pixel grid to about a quarter pixel).

    ``lens``: a :class:`jaxservo.Distortion`; images are then those of
    :attr:`camera` (MuJoCo's pinhole intrinsics with that lens): the renderer sets
    the cameras' fovy and resolution in its model copy to render a pinhole
    ``margin_px`` wider on every side (default :func:`lens_margin`) and resamples
    it (:func:`distort_image`, see the module docstring). ``None``: MuJoCo's pinhole.
    """

    def __init__(
        self,
        m: mujoco.MjModel,
        *,
        camera: str = "eye",
        probe: str = "probe",
        backend: str | None = None,
        supersample: int = 1,
        lens: Distortion | None = None,
        margin_px: int | None = None,
    ):
        if supersample not in (1, 2, 3, 4):
            raise RenderError(f"supersample must be 1, 2, 3 or 4, got {supersample!r}")
        self._m = copy.copy(m)
        self.supersample = supersample
        self._d = mujoco.MjData(self._m)
        self._eye = self._m.camera(camera).id
        self._probe = self._m.camera(probe).id
        self.width, self.height = (int(x) for x in self._m.cam_resolution[self._eye])
        for cam in (self._eye, self._probe):
            w, h = (int(x) for x in self._m.cam_resolution[cam])
            if (w, h) != (self.width, self.height):
                raise RenderError(f"cameras {camera!r} and {probe!r} have different resolutions")
            if abs(self._m.cam_fovy[cam] - self._m.cam_fovy[self._eye]) > 1e-9:
                raise RenderError(f"cameras {camera!r} and {probe!r} have different fovy")
        #: The jaxservo camera model of the images (intrinsics from fovy, and ``lens``).
        self.camera = mujoco_camera(self._m, camera, lens)
        self.margin_px = 0
        self._maps = None
        if lens is not None:
            self.margin_px = lens_margin(self.camera) if margin_px is None else int(margin_px)
            self._maps = distortion_maps(self.camera, self.margin_px, supersample)
            f = float(self.camera.fy)
            fovy = 2.0 * np.degrees(np.arctan((self.height / 2.0 + self.margin_px) / f))
            for cam in (self._eye, self._probe):
                self._m.cam_fovy[cam] = fovy
                self._m.cam_resolution[cam] = (
                    self.width + 2 * self.margin_px,
                    self.height + 2 * self.margin_px,
                )
        rw, rh = self.width + 2 * self.margin_px, self.height + 2 * self.margin_px
        # the offscreen buffer holds the supersampled (margin) render
        self._m.vis.global_.offwidth = max(self._m.vis.global_.offwidth, supersample * rw)
        self._m.vis.global_.offheight = max(self._m.vis.global_.offheight, supersample * rh)
        self.backend = backend or gl_backend()
        self._gl = _gl_context(self.backend, self._m.vis.global_.offwidth, self._m.vis.global_.offheight)
        self._con = mujoco.MjrContext(self._m, mujoco.mjtFontScale.mjFONTSCALE_100)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self._con)
        self._scn = mujoco.MjvScene(self._m, maxgeom=1000)
        self._pert = mujoco.MjvPerturb()
        self._opt_eye = mujoco.MjvOption()
        self._opt_eye.sitegroup[:] = 0
        self._opt_probe = mujoco.MjvOption()
        self._opt_probe.sitegroup[:] = 0
        self._opt_probe.geomgroup[ROBOT_GROUP] = 0
        W, H = supersample * rw, supersample * rh
        self._rgb = np.zeros((H, W, 3), np.uint8)
        self._viewport = mujoco.MjrRect(0, 0, W, H)

    def __enter__(self) -> Renderer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        """Free the GL context (idempotent)."""
        if getattr(self, "_gl", None) is not None:
            self._con.free()
            self._gl.free()
            self._gl = None

    def _draw(self, cam_id: int, opt) -> np.ndarray:
        if self._gl is None:
            raise RenderError("the renderer is closed")
        self._gl.make_current()
        mujoco.mj_kinematics(self._m, self._d)
        mujoco.mj_comPos(self._m, self._d)
        mujoco.mj_camlight(self._m, self._d)
        cam = mujoco.MjvCamera()
        cam.type = mujoco.mjtCamera.mjCAMERA_FIXED
        cam.fixedcamid = cam_id
        mujoco.mjv_updateScene(self._m, self._d, opt, self._pert, cam, mujoco.mjtCatBit.mjCAT_ALL, self._scn)
        mujoco.mjr_render(self._viewport, self._scn, self._con)
        mujoco.mjr_readPixels(self._rgb, None, self._viewport, self._con)
        image = np.flipud(self._rgb)
        if self._maps is not None:
            return distort_image(image, self._maps, self.supersample)
        if self.supersample > 1:  # box filter: pixel (u, v) averages its s x s sub-pixels
            import cv2

            return cv2.resize(image, (self.width, self.height), interpolation=cv2.INTER_AREA)
        return image.copy()

    def render(self, q: np.ndarray) -> np.ndarray:
        """The eye-in-hand camera's image at joint angles ``q`` (nq,) [rad]."""
        self._d.qpos[:] = np.asarray(q, np.float64)
        return self._draw(self._eye, self._opt_eye)

    def render_at(self, R_w_c: np.ndarray, t_w_c: np.ndarray) -> np.ndarray:
        """The probe camera's image from the camera pose ``(R_w_c (3, 3), t_w_c (3,))``
        (paper frame: z forward, y down) in the world, robot hidden."""
        R_w_mj = np.asarray(R_w_c, np.float64) @ _R_C_MJ
        quat = np.zeros(4)
        mujoco.mju_mat2Quat(quat, R_w_mj.reshape(-1))
        self._m.cam_pos[self._probe] = np.asarray(t_w_c, np.float64)
        self._m.cam_quat[self._probe] = quat
        return self._draw(self._probe, self._opt_probe)
