"""Pinhole camera model (paper section II-A), with optional lens distortion.

Frame convention (used everywhere in jaxservo): the camera frame has z forward
along the optical axis, x right and y down (OpenCV / ViSP). Pixel coordinates
``uv = (u, v)`` have u to the right, v down, and the centre of the top-left
pixel at (0, 0); the image covers [-0.5, width - 0.5] x [-0.5, height - 0.5].

MuJoCo cameras look along their -z axis with +y up. A point or vector in a
MuJoCo camera frame maps to this frame by ``R_cv_mj = diag(1, -1, -1)``, applied
to points and to both halves of a twist (:func:`mujoco_to_camera`).

A camera may carry a Brown-Conrady lens (:class:`jaxservo.Distortion`, OpenCV's
model): :func:`project` distorts the normalized point before applying ``K``,
and :func:`normalize`, :func:`ray` and :func:`undistort_pixels` undistort
(docs/model.md section 1). Without one (``distortion=None``) every function is
the pinhole's, the same program as before distortion existed.

All functions broadcast over leading axes of their point arguments and are pure,
so they ``jit`` and ``vmap``; the library never calls ``jit`` itself.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from jaxservo._checks import check_positive_int, check_shape
from jaxservo._linalg import where_needed
from jaxservo.distortion import COEFFICIENTS, Distortion, distort, undistort

Array = jax.Array

#: Rotation from a MuJoCo camera frame (-z forward, +y up) to the camera frame
#: used here (z forward, y down). It is its own inverse.
R_CV_MJ = ((1.0, 0.0, 0.0), (0.0, -1.0, 0.0), (0.0, 0.0, -1.0))


@dataclasses.dataclass(frozen=True)
class Camera:
    """Pinhole intrinsics and an optional lens distortion, a frozen pytree.

    ``fx, fy, cx, cy`` (pixels) are traced leaves, so a batch of cameras can be
    ``vmap``-ed over and differentiated; ``width, height`` (pixels) are static.
    No skew. ``distortion`` is a :class:`jaxservo.Distortion` (OpenCV's
    Brown-Conrady model, traced leaves too, of the intrinsics' dtype: see
    :meth:`astype`) or ``None``, the ideal pinhole (docs/model.md section 1).
    Add one with ``dataclasses.replace(camera, distortion=...)``.

    ``width`` and ``height`` must be positive ints (``ValueError`` otherwise).
    The intrinsics are not checked here (they may be traced): the depth solvers
    answer ``valid = False`` unless ``fx, fy > 0``, all four are finite, and so
    are the distortion coefficients.
    """

    fx: Array | float
    fy: Array | float
    cx: Array | float
    cy: Array | float
    width: int = dataclasses.field(default=1280, metadata=dict(static=True))
    height: int = dataclasses.field(default=1024, metadata=dict(static=True))
    distortion: Distortion | None = None

    def __post_init__(self):
        # Only the static fields: pytree transformations rebuild cameras through
        # this constructor with traced (or placeholder) leaves, but keep these.
        check_positive_int("Camera", "width", self.width)
        check_positive_int("Camera", "height", self.height)

    @property
    def K(self) -> Array:
        """The (3, 3) intrinsic matrix."""
        fx, fy, cx, cy = (jnp.asarray(t) for t in (self.fx, self.fy, self.cx, self.cy))
        zero, one = jnp.zeros_like(fx), jnp.ones_like(fx)
        return jnp.stack([jnp.stack([fx, zero, cx]), jnp.stack([zero, fy, cy]), jnp.stack([zero, zero, one])])

    @property
    def dist_coeffs(self) -> Array:
        """OpenCV's ``distCoeffs`` (8,): ``(k1, k2, p1, p2, k3, k4, k5, k6)``, zeros for a
        pinhole; with :attr:`K` the arguments of ``cv2.projectPoints`` and the like."""
        fx = jnp.asarray(self.fx)
        if self.distortion is None:
            return jnp.zeros((len(COEFFICIENTS),), fx.dtype)
        return jnp.stack([jnp.asarray(getattr(self.distortion, n), fx.dtype) for n in COEFFICIENTS])

    def astype(self, dtype) -> Camera:
        """The same camera with its intrinsics and distortion cast to ``dtype``."""
        cast = lambda t: jnp.asarray(t, dtype)  # noqa: E731
        dist = None if self.distortion is None else self.distortion.astype(dtype)
        return dataclasses.replace(
            self, fx=cast(self.fx), fy=cast(self.fy), cx=cast(self.cx), cy=cast(self.cy), distortion=dist
        )


jax.tree_util.register_dataclass(
    Camera, data_fields=["fx", "fy", "cx", "cy", "distortion"], meta_fields=["width", "height"]
)

#: Pixel pitch of the FLEA3 FL3-U3-13E4C-C sensor (e2v EV76C560, 1/1.8"), metres.
FLEA3_PIXEL_PITCH = 5.3e-6
#: Focal length of the lens assumed for the paper's camera, metres.
FLEA3_LENS_FOCAL = 12e-3


def flea3(dtype=None) -> Camera:
    """The paper's camera: Point Grey FLEA3 FL3-U3-13E4C-C, 1280 x 1024 pixels.

    The paper does not give the lens. We assume a 12 mm C-mount lens, the usual
    choice for this 1/1.8" sensor at a working distance of 0.2-0.7 m, and the
    sensor's 5.3 um pixel pitch (e2v EV76C560 data sheet), so
    ``f = 12 mm / 5.3 um = 2264.2`` px (fx = fy, square pixels). The principal
    point is the image centre, (639.5, 511.5) in the pixel-centre convention.
    A 2 cm square then spans 181 px at 0.25 m and 70 px at 0.65 m.
    """
    f = FLEA3_LENS_FOCAL / FLEA3_PIXEL_PITCH
    cam = Camera(fx=f, fy=f, cx=639.5, cy=511.5, width=1280, height=1024)
    return cam.astype(dtype if dtype is not None else jnp.asarray(1.0).dtype)


def project(camera: Camera, p_c: Array, *, z_min: float = 1e-9) -> Array:
    """Perspective projection, ``(..., 3)`` camera-frame points [m] -> ``(..., 2)`` px.

    Pinhole: ``u = fx x / z + cx``, ``v = fy y / z + cy``. With a distortion,
    ``(x / z, y / z)`` is distorted first (:func:`jaxservo.distort`), as
    ``cv2.projectPoints`` does. Depths below ``z_min`` are clamped so the result
    stays finite; use :func:`in_view` to mask them.
    """
    check_shape("project", "p_c", p_c, (..., 3))
    z = p_c[..., 2]
    z_safe = jnp.where(z > z_min, z, z_min)
    if camera.distortion is not None:
        xy = jnp.stack([p_c[..., 0] / z_safe, p_c[..., 1] / z_safe], axis=-1)
        return _pixels(camera, distort(camera.distortion, xy))
    u = camera.fx * p_c[..., 0] / z_safe + camera.cx
    v = camera.fy * p_c[..., 1] / z_safe + camera.cy
    return jnp.stack([u, v], axis=-1)


def _pixels(camera: Camera, xy: Array) -> Array:
    """``K`` applied to (distorted) normalized coordinates (..., 2)."""
    u = camera.fx * xy[..., 0] + camera.cx
    v = camera.fy * xy[..., 1] + camera.cy
    return jnp.stack([u, v], axis=-1)


def _pinhole_normalize(camera: Camera, uv: Array) -> Array:
    """``K^-1`` applied to pixels (..., 2): the (distorted) normalized coordinates."""
    x = (uv[..., 0] - camera.cx) / camera.fx
    y = (uv[..., 1] - camera.cy) / camera.fy
    return jnp.stack([x, y], axis=-1)


def undistort_pixels(camera: Camera, uv: Array) -> tuple[Array, Array]:
    """Pixels ``(..., 2)`` -> ``(xy (..., 2), converged (...) bool)``: undistorted
    normalized image coordinates, ``K^-1`` then :func:`jaxservo.undistort` (Newton;
    ``converged`` as there). A pinhole gives ``X = (u - cx) / fx``,
    ``Y = (v - cy) / fy`` and ``converged`` all True."""
    check_shape("undistort_pixels", "uv", uv, (..., 2))
    xy_d = _pinhole_normalize(camera, uv)
    if camera.distortion is None:
        return xy_d, jnp.ones(xy_d.shape[:-1], bool)
    return undistort(camera.distortion, xy_d)


def normalize(camera: Camera, uv: Array) -> Array:
    """Pixels ``(..., 2)`` -> undistorted normalized image coordinates ``xy = (X, Y)``,
    ``(..., 2)``: ``X = (u - cx) / fx``, ``Y = (v - cy) / fy`` for a pinhole, then
    undistorted for a camera with a distortion (docs/model.md section 1). The
    convergence flag of the undistortion is dropped: use :func:`undistort_pixels`
    where a strongly distorted lens may fold over."""
    check_shape("normalize", "uv", uv, (..., 2))
    if camera.distortion is not None:
        return undistort_pixels(camera, uv)[0]
    return _pinhole_normalize(camera, uv)


def denormalize(camera: Camera, xy: Array) -> Array:
    """Undistorted normalized coordinates ``(..., 2)`` -> pixels ``(..., 2)``:
    distorted (:func:`jaxservo.distort`) if the camera has a distortion, then
    ``u = fx X + cx``, ``v = fy Y + cy``; the inverse of :func:`normalize`."""
    check_shape("denormalize", "xy", xy, (..., 2))
    if camera.distortion is not None:
        xy = distort(camera.distortion, xy)
    return _pixels(camera, xy)


def ray(camera: Camera, uv: Array) -> Array:
    """Pixels ``(..., 2)`` -> rays ``m = (X, Y, 1)``, ``(..., 3)``, so that ``p_c = z m``;
    ``(X, Y)`` are undistorted (:func:`normalize`, which drops the convergence flag:
    see :func:`undistort_pixels`)."""
    check_shape("ray", "uv", uv, (..., 2))
    xy = normalize(camera, uv)
    return jnp.concatenate([xy, jnp.ones_like(xy[..., :1])], axis=-1)


def quantize(uv: Array) -> Array:
    """Round pixels ``(..., 2)`` to integers (the paper's measurement, docs/model.md
    section 1: uniform error on [-0.5, 0.5] px, rms 0.29 px), with a
    straight-through (identity) gradient."""
    check_shape("quantize", "uv", uv, (..., 2))
    return uv + jax.lax.stop_gradient(jnp.round(uv) - uv)


def pixel_noise(key: Array, uv: Array, sigma: Array | float) -> Array:
    """``uv`` ``(..., 2)`` [px] plus i.i.d. Gaussian noise of standard deviation ``sigma`` [px]
    drawn from ``key``."""
    check_shape("pixel_noise", "uv", uv, (..., 2))
    sigma = jnp.asarray(sigma, uv.dtype)
    if jnp.ndim(sigma) != 0:
        return uv + sigma * jax.random.normal(key, uv.shape, uv.dtype)
    # Drawn only where sigma != 0 (under vmap: when some element has noise), so a
    # batch of exact or rounded pixels does not pay for the generator.
    noise = where_needed(
        sigma == 0, jnp.zeros_like(uv), lambda k, s: s * jax.random.normal(k, uv.shape, uv.dtype), key, sigma
    )
    return uv + noise


def in_view(camera: Camera, p_c: Array, *, z_min: float = 1e-3, margin: float = 0.0) -> Array:
    """Mask ``(...)``: the point is at least ``z_min`` m in front of the camera and
    projects inside the image, ``margin`` px away from its border."""
    check_shape("in_view", "p_c", p_c, (..., 3))
    uv = project(camera, p_c)
    u, v = uv[..., 0], uv[..., 1]
    inside = (
        (u >= -0.5 + margin)
        & (u <= camera.width - 0.5 - margin)
        & (v >= -0.5 + margin)
        & (v <= camera.height - 0.5 - margin)
    )
    return (p_c[..., 2] >= z_min) & inside


def mujoco_to_camera(x_mj: Array) -> Array:
    """Vectors ``(..., 3)`` in a MuJoCo camera frame -> the z-forward, y-down frame.

    Applies ``R_cv_mj = diag(1, -1, -1)``; works for points and for either half
    of a twist. The same function converts back (the rotation is an involution).
    """
    check_shape("mujoco_to_camera", "x_mj", x_mj, (..., 3))
    return _scale_last(x_mj, (1.0, -1.0, -1.0))


camera_to_mujoco = mujoco_to_camera


def twist_mujoco_to_camera(v_mj: Array) -> Array:
    """Twists ``(..., 6)`` = (linear, angular) from a MuJoCo camera frame to ours."""
    check_shape("twist_mujoco_to_camera", "v_mj", v_mj, (..., 6))
    return _scale_last(v_mj, (1.0, -1.0, -1.0, 1.0, -1.0, -1.0))


def rotation_mujoco_to_camera(R_w_mj: Array) -> Array:
    """Camera orientation ``R_w_mj`` (MuJoCo ``cam_xmat``, (..., 3, 3)) -> ``R_w_c``."""
    check_shape("rotation_mujoco_to_camera", "R_w_mj", R_w_mj, (..., 3, 3))
    return _scale_last(R_w_mj, (1.0, -1.0, -1.0))


def _scale_last(x: Array, signs: tuple[float, ...]) -> Array:
    s = jnp.asarray(signs, x.dtype)
    return x * s.reshape((1,) * (x.ndim - 1) + s.shape)
