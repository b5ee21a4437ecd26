"""Gradient-based gain tuning through the rollout: the configuration
(:mod:`jaxservo.tune_config`, re-exported here), the parameterisation of the
gains, the differentiable loss and its masked gradient.

The tuned parameters ``theta`` are logarithms of positive quantities
(:func:`quantities`), so every gain stays positive:

- the vision gain, ``constant`` (``log lambda``) or ``adaptive``
  (``log linf``, ``log (l0 - linf)``, ``log l0'``, so ``l0 > linf``);
- on the arm, optionally the inner PI loop: ``scale`` (``log`` of one factor
  on the scenario's ``kp`` and one on its ``ki``) or ``per_joint`` (``log kp_j``,
  ``log ki_j``);
- optionally loop values (``also_tune``): the continuity rate, the twist
  saturation limits, the arm's Jacobian damping.

A bounded quantity (:class:`BoundConfig`) has an unconstrained coordinate
mapped smoothly onto its bounds instead (box constraints by reparameterisation).
The loss is built in or the user's (:data:`LossFn`).

The loss of one episode is a sum of time integrals, each in seconds
(:func:`episode_loss`); the batch loss is their mean over the scenarios whose
loss and gradient are finite (:func:`masked_mean`). Pixel rounding passes a
straight-through gradient (:func:`jaxservo.quantize`). The functions are pure
and compiled by the caller; files, the optimizer loop and plots are in
:mod:`jaxservo.tune_runner`.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxservo.camera import normalize
from jaxservo.ibvs import Gain
from jaxservo.joint_control import PIGains
from jaxservo.scenario import GainConfig, RunConfig, Scenario
from jaxservo.sim_camera import Episode
from jaxservo.study import backend_episode, backend_rollout, camera_settings, initial_pose
from jaxservo.tune_config import (  # noqa: F401 (re-exported: their old home)
    LOOP_PARAMS,
    OPTIMIZERS,
    BaselineConfig,
    BoundConfig,
    GridConfig,
    LossConfig,
    OptimizerConfig,
    TuneConfig,
    param_names,
    quantities,
)
from jaxservo.vision_law import settling

Array = jax.Array

# --- parameters -------------------------------------------------------------------


def _bounds(cfg: TuneConfig) -> list[tuple[float | None, float | None]]:
    """(log low, log high) per entry of ``theta`` (None: unbounded that side)."""
    by = {b.param: b for b in cfg.bounds}
    log = lambda x: None if x is None else math.log(x)
    return [(log(by[n].low), log(by[n].high)) if n in by else (None, None) for n, _ in quantities(cfg)]


def _to_log(u, a, b):
    """``log x`` of the unconstrained coordinate ``u`` under the bounds ``(a, b)``
    of ``log x`` (None: none): the identity without bounds; ``a + softplus(u - a)``
    or ``b - softplus(b - u)`` with one; ``c + h tanh((u - c) / h)`` (``c, h``
    the midpoint and half-width) with both. Each has slope 1 where the bounds are
    far, so a learning rate means the same with and without them."""
    if a is None and b is None:
        return u
    if b is None:
        return a + jax.nn.softplus(u - a)
    if a is None:
        return b - jax.nn.softplus(b - u)
    c, h = 0.5 * (a + b), 0.5 * (b - a)
    return c + h * jnp.tanh((u - c) / h)


def _from_log(y: float, a, b) -> float:
    """The inverse of :func:`_to_log` (NumPy floats; ``y`` strictly inside the bounds)."""
    if a is None and b is None:
        return y
    if b is None:
        return a + math.log(math.expm1(y - a))
    if a is None:
        return b - math.log(math.expm1(b - y))
    c, h = 0.5 * (a + b), 0.5 * (b - a)
    return c + h * math.atanh((y - c) / h)


def initial_params(cfg: TuneConfig) -> np.ndarray:
    """``theta`` (P,) of the scenario's gains (float64 numpy)."""
    th = [_from_log(math.log(v), a, b) for (_, v), (a, b) in zip(quantities(cfg), _bounds(cfg), strict=True)]
    return np.asarray(th, np.float64)


def values(cfg: TuneConfig, theta: Array) -> dict[str, Array]:
    """The tuned quantities (:func:`quantities`) of ``theta`` in natural units
    (differentiable): ``exp`` of the (bounded) logarithms."""
    out = {}
    for i, ((name, _), (a, b)) in enumerate(zip(quantities(cfg), _bounds(cfg), strict=True)):
        out[name] = jnp.exp(_to_log(theta[i], a, b))
    return out


class Gains(NamedTuple):
    """The loop values that ``theta`` stands for (:func:`gains`)."""

    vision: Gain
    pi: PIGains
    loop: dict  # the also_tune values by name (RunConfig units: continuity_rate [1/s], v_max [m/s], ...)


def gains(cfg: TuneConfig, theta: Array) -> Gains:
    """The vision gain, the PI gains (6,) and the ``also_tune`` loop values of
    ``theta`` (differentiable); what is not tuned is the scenario's."""
    x = values(cfg, theta)
    if cfg.gain_form == "constant":
        vision = Gain(x["lambda"], x["lambda"], jnp.zeros_like(x["lambda"]))
    else:
        vision = Gain(x["linf"] + x["l0_minus_linf"], x["linf"], x["l0_slope"])
    kp = jnp.asarray(cfg.scenario.kp, theta.dtype)
    ki = jnp.asarray(cfg.scenario.ki, theta.dtype)
    if cfg.tune_pi == "scale":
        kp, ki = kp * x["kp_scale"], ki * x["ki_scale"]
    elif cfg.tune_pi == "per_joint":
        kp = jnp.stack([x[f"kp_{j + 1}"] for j in range(6)])
        ki = jnp.stack([x[f"ki_{j + 1}"] for j in range(6)])
    return Gains(vision, PIGains(kp, ki), {n: x[n] for n in cfg.also_tune})


def natural(cfg: TuneConfig, theta) -> dict:
    """``theta`` as the config fields it replaces (plain floats): ``gain`` (a
    :class:`GainConfig` mapping), ``kp``, ``ki`` and each ``also_tune`` field."""
    g = gains(cfg, jnp.asarray(np.asarray(theta, np.float64)))
    f = lambda x: [float(v) for v in np.atleast_1d(np.asarray(x))]
    return {
        "gain": {
            "l0": float(g.vision.l0),
            "linf": float(g.vision.linf),
            "l0_slope": float(g.vision.l0_slope),
        },
        "kp": f(g.pi.kp),
        "ki": f(g.pi.ki),
        **{n: float(v) for n, v in g.loop.items()},
    }


def tuned_scenario(cfg: TuneConfig, theta) -> RunConfig:
    """The scenario with the gains of ``theta``: run it with ``jaxservo run``."""
    n = natural(cfg, theta)
    g = n["gain"]
    gain = GainConfig(l0=max(g["l0"], g["linf"]), linf=g["linf"], l0_slope=g["l0_slope"])
    loop = {k: n[k] for k in cfg.also_tune}
    return dataclasses.replace(cfg.scenario, gain=gain, kp=tuple(n["kp"]), ki=tuple(n["ki"]), **loop)


#: How far inside a bound (in log units: 0.1 %) the searched box stops.
_BOX_INSET = 1e-3


def _log_box(cfg: TuneConfig) -> list[tuple[float, float, float, float | None, float | None]]:
    """Per quantity: (log initial, log lower, log upper) of the search box (the
    initial value times ``grid.span^[-1, 1]``, cut to the bounds), and the bounds."""
    h = math.log(cfg.grid.span)
    rows = []
    for (_, v), (a, b) in zip(quantities(cfg), _bounds(cfg), strict=True):
        y = math.log(v)
        lo = y - h if a is None else max(y - h, a + _BOX_INSET)
        hi = y + h if b is None else min(y + h, b - _BOX_INSET)
        rows.append((y, lo, hi, a, b))
    return rows


def search_box(cfg: TuneConfig) -> tuple[np.ndarray, np.ndarray]:
    """The box (lower, upper) (P,) of ``theta`` that the grid, the random search
    and CMA-ES search: each quantity within a factor ``grid.span`` of its initial
    value and inside its bounds (by 0.1 %), as ``theta`` coordinates."""
    rows = _log_box(cfg)
    lo = np.asarray([_from_log(r[1], r[3], r[4]) for r in rows])
    hi = np.asarray([_from_log(r[2], r[3], r[4]) for r in rows])
    return lo, hi


def grid_points(cfg: TuneConfig) -> np.ndarray:
    """The grid search's ``theta`` (G, P): ``points`` log-spaced values per
    quantity over its search box (:func:`search_box`; the initial gains are the
    centre when ``points`` is odd and no bound cuts the box), last one fastest."""
    axes = []
    for _, lo, hi, a, b in _log_box(cfg):
        axes.append([_from_log(float(y), a, b) for y in np.linspace(lo, hi, cfg.grid.points)])
    mesh = np.meshgrid(*axes, indexing="ij")
    return np.stack([m.reshape(-1) for m in mesh], axis=1)


# --- scenarios --------------------------------------------------------------------


class Scenarios(NamedTuple):
    """A batch of episodes (B leading) of one scenario from sampled initial poses,
    with their noise keys and ``ok`` (an initial pose was found)."""

    episodes: Episode | object  # Episode (camera) or ArmEpisode (arm), batched
    keys: Array  # (B,) PRNG keys of the pixel noise
    ok: Array  # (B,) bool


def scenarios(cfg: TuneConfig, sc: Scenario, split: int, n: int) -> Scenarios:
    """``n`` episodes of split ``split`` (0: training, 1: held-out). Episode ``j``
    draws its initial pose and noise from ``fold_in(fold_in(key(seed), split), j)``,
    so the training batch is the same at every step (a deterministic loss)."""
    arm = cfg.backend == "arm"
    base = jax.random.fold_in(jax.random.key(cfg.seed), split)

    def one(j):
        k_pose, k_noise = jax.random.split(jax.random.fold_in(base, j))
        offset, R_off, q0, ok = initial_pose(sc, k_pose, cfg.poses, arm=arm)
        return backend_episode(cfg.backend, sc, offset, R_off, q0), k_noise, ok

    eps, keys, ok = jax.vmap(one)(jnp.arange(n))
    return Scenarios(eps, keys, ok)


# --- the loss ---------------------------------------------------------------------


class LossTerms(NamedTuple):
    """One episode's loss, its terms (each a time integral [s]) and outcome."""

    loss: Array
    feature: Array  # int |e|^2 / |e(0)|^2 dt
    velocity: Array  # int |v|^2/v_max^2 + |w|^2/w_max^2 dt
    image: Array  # int sum_i (d_i / margin)^2 dt
    torque: Array  # int sum_j ((tau_cmd - tau) / tau_max)^2 dt (arm)
    settled: Array  # the exact image's largest vertex error ends inside settle_px
    settling_time: Array  # [s] (inf if not settled)
    final_error_px: Array  # the exact image's largest vertex error at the end [px]


def _image_excess(camera, uv: Array, margin: float) -> Array:
    """(T,) sum over vertices of (depth into the border band / margin)^2."""
    u, v = uv[..., 0], uv[..., 1]
    w, h = camera.width - 1.0, camera.height - 1.0
    relu = jax.nn.relu
    d = relu(margin - u) + relu(u - (w - margin)) + relu(margin - v) + relu(v - (h - margin))
    return jnp.sum((d / margin) ** 2, axis=-1)


class EpisodeResult(NamedTuple):
    """What a user-supplied loss sees of one episode (:func:`episode_loss`).

    ``history`` is the rollout's per-frame record (F frames leading; the names of
    :data:`jaxservo.vision_law.FRAME_FIELDS`: ``uv``, ``uv_exact`` (F, n, 2) [px],
    ``v_c`` (F, 6) [m/s, rad/s], ``pixel_error``, ``true_pixel_error`` (F,) [px],
    ``z_est``, ``z_true`` (F, n) [m], ``visible`` (F,), and on the arm
    ``torque_excess``, ``tau_peak``, ...); ``frame_dt`` its frame period [s];
    ``uv_star`` (n, 2) the desired image [px]; ``terms`` the built-in loss and
    its terms (:class:`LossTerms`, the weights of :class:`LossConfig`);
    ``gains`` the loop values of ``theta`` (:class:`Gains`)."""

    history: Any
    frame_dt: float
    uv_star: Array
    terms: LossTerms
    gains: Gains


#: A user-supplied episode loss: ``loss_fn(result) -> ()`` (finite where the
#: episode counts; differentiable in ``result``'s arrays). It replaces
#: :attr:`LossTerms.loss`; the built-in terms are still computed and written.
LossFn = Callable[[EpisodeResult], Array]


def tuned_loop(cfg: TuneConfig, sc: Scenario, g: Gains, episode, *, remat: bool):
    """The episode and the loop settings with the values of ``g``: the gains
    in the episode, the ``also_tune`` values in the episode (``mu``) or the
    settings (twist saturation, the arm's Jacobian damping). Returns
    ``(episode, settings)`` for :func:`jaxservo.study.backend_rollout`."""
    s = cfg.scenario
    arm = cfg.backend == "arm"
    ep = episode._replace(gain=g.vision, pi=g.pi) if arm else episode._replace(gain=g.vision)
    if "continuity_rate" in g.loop:
        ep = ep._replace(mu=g.loop["continuity_rate"])
    settings = (s.settings() if arm else camera_settings(s))._replace(remat=remat)
    vision = settings.vision
    if "v_max" in g.loop:
        vision = vision._replace(v_max=g.loop["v_max"])
    if "w_max_deg" in g.loop:
        vision = vision._replace(w_max=g.loop["w_max_deg"] * (math.pi / 180.0))
    settings = settings._replace(vision=vision)
    if "damping_max" in g.loop:
        settings = settings._replace(damping_max=g.loop["damping_max"])
    return ep, settings


def episode_loss(
    cfg: TuneConfig, sc: Scenario, theta: Array, episode, key: Array, loss_fn: LossFn | None = None
) -> LossTerms:
    """The loss of one episode (:class:`LossTerms`) under the loop values of ``theta``.

    ``loss = feature + velocity_weight velocity + image_weight image + torque_weight
    torque`` (:class:`LossConfig`), or ``loss_fn(EpisodeResult)`` when given;
    integrals are sums over the camera frames times the frame period, the torque
    one over physics steps. The feature and image terms use the exact image of
    the true camera pose at each frame (no rounding, no noise): the loss measures
    where the camera is, not the quantization and noise floor of what it
    measures. The controller still acts on the measured image (rounded, noisy),
    so the gradient flows through the measurement (rounding by its
    straight-through gradient).
    """
    g = gains(cfg, theta)
    s, lc = cfg.scenario, cfg.loss
    cam = sc.arm.camera
    arm = cfg.backend == "arm"
    ep, settings = tuned_loop(cfg, sc, g, episode, remat=cfg.gradient == "reverse")
    r, dt = backend_rollout(cfg.backend, sc, s, ep, key, settings=settings)
    h = r.history
    uv, v, true_err = h.uv_exact, h.v_c, h.true_pixel_error
    torque = jnp.sum(h.torque_excess) if arm else jnp.zeros((), uv.dtype)
    e = normalize(cam, uv) - normalize(cam, ep.uv_star)[None]
    e2 = jnp.sum(e * e, axis=(1, 2))
    floor = 1.0 / (cam.fx * cam.fx)  # 1 px^2, so a start at the goal stays finite
    feature = jnp.sum(e2) * dt / (e2[0] + floor)
    velocity = dt * jnp.sum(
        jnp.sum(v[:, :3] ** 2, axis=1) / s.v_max**2
        + jnp.sum(v[:, 3:] ** 2, axis=1) / math.radians(s.w_max_deg) ** 2
    )
    image = dt * jnp.sum(_image_excess(cam, uv, lc.image_margin_px))
    loss = feature + lc.velocity_weight * velocity + lc.image_weight * image + lc.torque_weight * torque
    st = settling(true_err, s.settle_px, dt, s.settle_dwell_s)
    terms = LossTerms(
        loss=loss,
        feature=feature,
        velocity=velocity,
        image=image,
        torque=torque,
        settled=st.settled,
        settling_time=st.time,
        final_error_px=true_err[-1],
    )
    if loss_fn is not None:
        custom = jnp.asarray(loss_fn(EpisodeResult(h, dt, ep.uv_star, terms, g)), loss.dtype)
        if custom.shape != ():
            raise ValueError(f"loss_fn must return a scalar per episode, got shape {custom.shape}")
        terms = terms._replace(loss=custom)
    return terms


def batch_terms(
    cfg: TuneConfig, sc: Scenario, theta: Array, batch: Scenarios, loss_fn: LossFn | None = None
) -> LossTerms:
    """:func:`episode_loss` of every episode of ``batch`` (B leading)."""
    return jax.vmap(lambda ep, k: episode_loss(cfg, sc, theta, ep, k, loss_fn))(batch.episodes, batch.keys)


def masked_mean(losses: Array, grads: Array, ok: Array) -> tuple[Array, Array, Array]:
    """Mean loss and gradient over the episodes (B,) with ``ok`` whose loss and
    gradient (B, P) are finite. Returns ``(loss, grad (P,), used (B,) bool)``;
    with no usable episode the loss is NaN and the gradient zero."""
    used = ok & jnp.isfinite(losses) & jnp.all(jnp.isfinite(grads), axis=-1)
    n = jnp.sum(used)
    w = used.astype(losses.dtype) / jnp.maximum(n, 1)
    loss = jnp.where(n > 0, jnp.sum(jnp.where(used, losses, 0.0) * w), jnp.nan)
    grad = jnp.sum(jnp.where(used[:, None], grads, 0.0) * w[:, None], axis=0)
    return loss, grad, used


class Evaluation(NamedTuple):
    """The batch loss and gradient at ``theta`` (:func:`loss_and_grad`)."""

    loss: Array  # () mean over the used episodes
    grad: Array  # (P,)
    used: Array  # (B,) episodes in the mean (start found, finite loss and gradient)
    terms: LossTerms  # per episode (B,)
    grads: Array  # (B, P) per-episode gradients


def loss_and_grad(
    cfg: TuneConfig, sc: Scenario, theta: Array, batch: Scenarios, loss_fn: LossFn | None = None
) -> Evaluation:
    """The masked mean loss over ``batch`` and its gradient with respect to
    ``theta``, by ``cfg.gradient`` mode, from per-episode gradients (so an episode
    whose gradient is not finite is left out, not the batch)."""

    def one(th, ep, k):
        t = episode_loss(cfg, sc, th, ep, k, loss_fn)
        return t.loss, t

    if cfg.gradient == "reverse":
        # The gradient of the batch's summed loss with respect to one copy of
        # theta per episode: row i is episode i's own gradient (no term mixes
        # episodes), and vmap runs inside the differentiation, so the rollout's
        # scans are batched once (on the forward trace, jaxservo._scan.tie)
        # instead of each derived scan (linearized, transposed) being batched
        # afterwards. Tracing configs/tune.yaml's gradient (AMD EPYC, 2 cores):
        # 30.4 s with vmap outside value_and_grad, 25.1 s inside, 18.2 s with
        # the carries' tangents nonzero from the start (tie's other branch).
        thetas = jnp.broadcast_to(theta, batch.keys.shape[:1] + jnp.shape(theta))

        def total(ths):
            terms = jax.vmap(lambda th, ep, k: one(th, ep, k)[1])(ths, batch.episodes, batch.keys)
            return jnp.sum(terms.loss), terms

        (_, terms), grads = jax.value_and_grad(total, has_aux=True)(thetas)
    else:
        per = jax.jacfwd(one, has_aux=True)
        grads, terms = jax.vmap(per, in_axes=(None, 0, 0))(theta, batch.episodes, batch.keys)
    loss, grad, used = masked_mean(terms.loss, grads, batch.ok)
    return Evaluation(loss=loss, grad=grad, used=used, terms=terms, grads=grads)
