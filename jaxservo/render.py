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
    """

    def __init__(
        self,
        m: mujoco.MjModel,
        *,
        camera: str = "eye",
        probe: str = "probe",
        backend: str | None = None,
        supersample: int = 1,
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
        # the offscreen buffer holds the supersampled image
        self._m.vis.global_.offwidth = max(self._m.vis.global_.offwidth, supersample * self.width)
        self._m.vis.global_.offheight = max(self._m.vis.global_.offheight, supersample * self.height)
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
        W, H = supersample * self.width, supersample * self.height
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
