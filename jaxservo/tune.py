"""Gradient-based gain tuning through the rollout: the configuration, the
parameterisation of the gains, the differentiable loss and its masked gradient.

The tuned parameters ``theta`` are logarithms, so every gain stays positive:

- the vision gain, ``constant`` (``log lambda``) or ``adaptive``
  (``log linf``, ``log (l0 - linf)``, ``log l0'``, so ``l0 > linf``);
- on the arm, optionally the inner PI loop: ``scale`` (``log`` of one factor
  on the scenario's ``kp`` and one on its ``ki``) or ``per_joint`` (``log kp_j``,
  ``log ki_j``).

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
from typing import Literal, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxservo.camera import normalize
from jaxservo.config import Label, Seed, require
from jaxservo.ibvs import Gain
from jaxservo.joint_control import PIGains
from jaxservo.scenario import GainConfig, RunConfig, Scenario
from jaxservo.sim_camera import Episode
from jaxservo.study import PoseSampling, backend_episode, backend_rollout, initial_pose
from jaxservo.vision_law import settling

Array = jax.Array

#: Names of the optax optimizers a config may ask for.
OPTIMIZERS = ("adam", "adamw", "sgd", "rmsprop", "lion", "adabelief")


@dataclasses.dataclass(frozen=True)
class LossConfig:
    """Weights of the episode loss (:func:`episode_loss`); every term is in seconds.

    Attributes:
      velocity_weight: weight of ``int |v|^2 / v_max^2 + |w|^2 / w_max^2 dt``
        (commanded camera twist, scaled by the scenario's saturation limits).
      image_weight: weight of the soft penalty for features near or outside the
        image border: ``int sum_i (d_i / image_margin_px)^2 dt`` with ``d_i`` how far
        vertex ``i`` is inside the ``image_margin_px`` band along the border (or beyond it).
      image_margin_px: width of that band [px].
      torque_weight: weight of the soft penalty for torque saturation (arm):
        ``int sum_j ((tau_cmd_j - tau_j) / tau_max_j)^2 dt``, the PI command beyond
        the torque limits.
    """

    velocity_weight: float = 0.1
    image_weight: float = 1.0
    image_margin_px: float = 40.0
    torque_weight: float = 10.0

    def check(self, prefix: str = "") -> None:
        for f in ("velocity_weight", "image_weight", "torque_weight"):
            require(getattr(self, f) >= 0, prefix + f, "a weight >= 0", getattr(self, f))
        require(self.image_margin_px > 0, prefix + "image_margin_px", "a band > 0 px", self.image_margin_px)


@dataclasses.dataclass(frozen=True)
class OptimizerConfig:
    """The optax optimizer: ``optax.NAME(learning_rate)`` on ``theta`` (log gains),
    after clipping the gradient's global norm to ``clip_norm`` (null: no clip).
    ``schedule: cosine`` decays the rate over the ``steps`` to ``final_fraction``
    of it (``optax.cosine_decay_schedule``); ``constant`` keeps it."""

    name: str = "adam"
    learning_rate: float = 0.15
    steps: int = 25
    schedule: Literal["constant", "cosine"] = "cosine"
    final_fraction: float = 0.1
    clip_norm: float | None = None

    def check(self, prefix: str = "") -> None:
        require(self.name in OPTIMIZERS, prefix + "name", "one of " + ", ".join(OPTIMIZERS), self.name)
        require(self.learning_rate > 0, prefix + "learning_rate", "a positive rate", self.learning_rate)
        require(1 <= self.steps <= 10000, prefix + "steps", "an integer in [1, 10000]", self.steps)
        require(
            0 < self.final_fraction <= 1,
            prefix + "final_fraction",
            "a fraction in (0, 1]",
            self.final_fraction,
        )
        require(
            self.clip_norm is None or self.clip_norm > 0,
            prefix + "clip_norm",
            "a positive norm or null",
            self.clip_norm,
        )


@dataclasses.dataclass(frozen=True)
class GridConfig:
    """The grid search the tuning is compared with: ``points`` values per tuned
    parameter, log-spaced from ``initial / span`` to ``initial * span`` (the
    initial gains are the grid's centre when ``points`` is odd); ``points = 0``
    skips it. Every grid point runs the training scenarios once (forward only),
    ``batch`` points at a time."""

    points: int = 5
    span: float = 4.0
    batch: int = 8

    def check(self, prefix: str = "", n_params: int = 1) -> None:
        require(self.points == 0 or self.points >= 2, prefix + "points", "0 (no grid) or >= 2", self.points)
        require(self.span > 1, prefix + "span", "a factor > 1", self.span)
        require(self.batch >= 1, prefix + "batch", "an integer >= 1", self.batch)
        require(
            self.points**n_params <= 100_000,
            prefix + "points",
            f"at most 100000 grid points over the {n_params} tuned parameters (or 0: the random"
            " search and CMA-ES baselines work at any number of parameters)",
            f"{self.points}^{n_params}",
        )


@dataclasses.dataclass(frozen=True)
class BaselineConfig:
    """The derivative-free baselines the tuning is compared with at equal compute
    (:mod:`jaxservo.tune_baselines`). Each gets the budget the gradient method
    spent, in forward-episode equivalents measured in the same run (its wall time
    without compiles over the time of one forward training episode), searches the
    grid's box (``initial * span^[-1, 1]`` per log-parameter, :class:`GridConfig`)
    on the training episodes (forward only) and its best point is evaluated on
    the held-out episodes. Both work at any number of parameters (13 with
    ``tune_pi: per_joint``, where the grid is refused).

    Attributes:
      random_search: uniform samples of the log-parameters in the box, seeded,
        ``grid.batch`` points per compiled call.
      cma: CMA-ES (the ``cma`` package) from the initial gains, one batched
        forward call per generation.
      cma_sigma0: CMA-ES's initial step size in log-parameter units (0.5: a
        factor ``e^0.5 = 1.65`` on the gains).
      cma_popsize: candidates per generation; null: cma's default
        ``4 + floor(3 ln P)`` (7 for 3 parameters, 11 for 13). The default, 8,
        is the default ``grid.batch``: when they are equal the grid, the random
        search and CMA-ES run one compiled forward program (another population
        compiles another).
      seed: seed of the random samples and of CMA-ES (cma gets ``seed + 1``: its
        seed 0 means "from the clock").
    """

    random_search: bool = True
    cma: bool = True
    cma_sigma0: float = 0.5
    cma_popsize: int | None = 8
    seed: Seed = 0

    def check(self, prefix: str = "") -> None:
        require(self.cma_sigma0 > 0, prefix + "cma_sigma0", "a step size > 0 (log units)", self.cma_sigma0)
        require(
            self.cma_popsize is None or 2 <= self.cma_popsize <= 4096,
            prefix + "cma_popsize",
            "an integer in [2, 4096] or null (cma's default)",
            self.cma_popsize,
        )


@dataclasses.dataclass(frozen=True)
class TuneConfig:
    """Gain tuning by gradient descent through the rollout. The defaults are
    ``configs/tune.yaml``: the paper's arm scenario over 15 s.

    Attributes:
      name: a label for the results.
      backend: ``camera`` (free-flying camera, one step per camera frame) or
        ``arm`` (the MJX arm at the physics rate).
      scenario: the scenario (target, desired pose, duration, rates, noise,
        rounding, depth rule, saturation); its ``gain``, ``kp`` and ``ki`` are
        the initial gains.
      poses: how the initial poses of the scenarios are sampled.
      train_episodes: scenarios in the training batch (the loss is their mean).
      heldout_episodes: scenarios of the held-out evaluation (other poses and noise).
      heldout_every: the held-out loss every this many optimizer steps and at the
        last update's theta (forward; 0: never). When > 0 the tuned gains are
        those with the lowest held-out loss among them, not the lowest training
        loss: a model selection on the held-out episodes, which the summary
        states (``tuned_selected_on``); its forward episodes count in the
        gradient method's cost.
      gain_form: ``constant`` (tune ``lambda``; the scenario's gain must be
        constant) or ``adaptive`` (tune ``l0``, ``linf``, ``l0_slope``; the
        initial gain must have ``l0 > linf`` and ``l0_slope > 0``).
      tune_pi: ``none``, ``scale`` (one factor on all ``kp``, one on all ``ki``)
        or ``per_joint`` (the twelve gains); arm backend only.
      loss: the loss weights.
      optimizer: the optax optimizer and its number of steps.
      gradient: ``reverse`` (``jax.grad`` with per-frame rematerialisation) or
        ``forward`` (``jax.jacfwd``: cheaper in memory, costlier with many
        parameters).
      grid: the grid search to compare with.
      baselines: random search and CMA-ES at the gradient method's measured
        compute (:class:`BaselineConfig`).
      seed: PRNG seed of the poses and the pixel noise.
    """

    name: Label = "tune"
    backend: Literal["camera", "arm"] = "arm"
    scenario: RunConfig = RunConfig(compare_rules=False, duration=15.0)
    poses: PoseSampling = PoseSampling(
        offset_xy_m=0.03, offset_z_m=(-0.15, -0.05), tilt_deg=8.0, roll_deg=(-45.0, 45.0)
    )
    train_episodes: int = 16
    heldout_episodes: int = 16
    heldout_every: int = 0
    gain_form: Literal["constant", "adaptive"] = "constant"
    tune_pi: Literal["none", "scale", "per_joint"] = "scale"
    loss: LossConfig = LossConfig()
    optimizer: OptimizerConfig = OptimizerConfig()
    gradient: Literal["reverse", "forward"] = "reverse"
    grid: GridConfig = GridConfig()
    baselines: BaselineConfig = BaselineConfig()
    seed: Seed = 0

    def check(self, prefix: str = "") -> None:
        p = prefix
        self.scenario.check(p + "scenario.")
        self.poses.check(p + "poses.")
        self.loss.check(p + "loss.")
        self.optimizer.check(p + "optimizer.")
        for f in ("train_episodes", "heldout_episodes"):
            require(1 <= getattr(self, f) <= 65536, p + f, "an integer in [1, 65536]", getattr(self, f))
        require(
            0 <= self.heldout_every <= 10000,
            p + "heldout_every",
            "an integer in [0, 10000]",
            self.heldout_every,
        )
        g = self.scenario.gain
        if self.gain_form == "constant":
            require(
                g.l0 == g.linf,
                p + "scenario.gain.l0",
                "l0 == linf (a constant initial gain for gain_form 'constant')",
                g.l0,
            )
        else:
            require(g.l0 > g.linf, p + "scenario.gain.l0", "l0 > linf for gain_form 'adaptive'", g.l0)
            require(
                g.l0_slope > 0,
                p + "scenario.gain.l0_slope",
                "a slope > 0 for gain_form 'adaptive'",
                g.l0_slope,
            )
        require(
            self.tune_pi == "none" or self.backend == "arm",
            p + "tune_pi",
            "'none' on the camera backend (it has no inner loop)",
            self.tune_pi,
        )
        require(
            not self.scenario.joint_limits,
            p + "scenario.joint_limits",
            "false (joint-limit constraints are not reverse-differentiable in MJX; they are flagged)",
            self.scenario.joint_limits,
        )
        require(
            self.scenario.dtype == "float64" or self.scenario.depth_method == "refine",
            p + "scenario.depth_method",
            "'refine' in float32: float32 gradients through the two-triplet P3P ('paper') are wrong"
            " near fronto-parallel views, where two roots nearly coincide (use float64 or 'refine')",
            self.scenario.depth_method,
        )
        self.grid.check(p + "grid.", len(param_names(self)))
        self.baselines.check(p + "baselines.")


# --- parameters -------------------------------------------------------------------


def param_names(cfg: TuneConfig) -> tuple[str, ...]:
    """Names of the entries of ``theta`` (all logarithms of positive gains)."""
    names = (
        ("log_lambda",) if cfg.gain_form == "constant" else ("log_linf", "log_l0_minus_linf", "log_l0_slope")
    )
    if cfg.tune_pi == "scale":
        names += ("log_kp_scale", "log_ki_scale")
    elif cfg.tune_pi == "per_joint":
        names += tuple(f"log_kp_{j + 1}" for j in range(6)) + tuple(f"log_ki_{j + 1}" for j in range(6))
    return names


def initial_params(cfg: TuneConfig) -> np.ndarray:
    """``theta`` of the scenario's gains (float64 numpy)."""
    g = cfg.scenario.gain
    if cfg.gain_form == "constant":
        th = [math.log(g.linf)]
    else:
        th = [math.log(g.linf), math.log(g.l0 - g.linf), math.log(g.l0_slope)]
    if cfg.tune_pi == "scale":
        th += [0.0, 0.0]
    elif cfg.tune_pi == "per_joint":
        th += [math.log(k) for k in cfg.scenario.kp] + [math.log(k) for k in cfg.scenario.ki]
    return np.asarray(th, np.float64)


class Gains(NamedTuple):
    """The gains that ``theta`` stands for."""

    vision: Gain
    pi: PIGains


def gains(cfg: TuneConfig, theta: Array) -> Gains:
    """The vision gain and the PI gains (6,) of ``theta`` (differentiable)."""
    e = jnp.exp(theta)
    if cfg.gain_form == "constant":
        vision, rest = Gain(e[0], e[0], jnp.zeros_like(e[0])), e[1:]
    else:
        vision, rest = Gain(e[0] + e[1], e[0], e[2]), e[3:]
    kp = jnp.asarray(cfg.scenario.kp, theta.dtype)
    ki = jnp.asarray(cfg.scenario.ki, theta.dtype)
    if cfg.tune_pi == "scale":
        kp, ki = kp * rest[0], ki * rest[1]
    elif cfg.tune_pi == "per_joint":
        kp, ki = rest[:6], rest[6:]
    return Gains(vision, PIGains(kp, ki))


def natural(cfg: TuneConfig, theta) -> dict:
    """``theta`` as the config fields it replaces (plain floats): ``gain`` (a
    :class:`GainConfig` mapping), ``kp``, ``ki``."""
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
    }


def tuned_scenario(cfg: TuneConfig, theta) -> RunConfig:
    """The scenario with the gains of ``theta``: run it with ``jaxservo run``."""
    n = natural(cfg, theta)
    g = n["gain"]
    gain = GainConfig(l0=max(g["l0"], g["linf"]), linf=g["linf"], l0_slope=g["l0_slope"])
    return dataclasses.replace(cfg.scenario, gain=gain, kp=tuple(n["kp"]), ki=tuple(n["ki"]))


def search_box(cfg: TuneConfig) -> tuple[np.ndarray, np.ndarray]:
    """The box (lower, upper) (P,) of ``theta`` that the grid, the random search
    and CMA-ES search: the initial ``theta`` plus or minus ``log grid.span``."""
    th0 = initial_params(cfg)
    h = math.log(cfg.grid.span)
    return th0 - h, th0 + h


def grid_points(cfg: TuneConfig) -> np.ndarray:
    """The grid search's ``theta`` (G, P): ``points`` log-spaced values per
    parameter within a factor ``span`` of the initial gains (last one fastest)."""
    th0 = initial_params(cfg)
    axis = np.linspace(-math.log(cfg.grid.span), math.log(cfg.grid.span), cfg.grid.points)
    mesh = np.meshgrid(*[t + axis for t in th0], indexing="ij")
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


def episode_loss(cfg: TuneConfig, sc: Scenario, theta: Array, episode, key: Array) -> LossTerms:
    """The loss of one episode (:class:`LossTerms`) under the gains of ``theta``.

    ``loss = feature + velocity_weight velocity + image_weight image + torque_weight
    torque`` (:class:`LossConfig`); integrals are sums over the camera frames
    times the frame period, the torque one over physics steps. The feature and
    image terms use the exact image of the true camera pose at each frame (no
    rounding, no noise): the loss measures where the camera is, not the
    quantization and noise floor of what it measures. The controller still acts
    on the measured image (rounded, noisy), so the gradient flows through the
    measurement (rounding by its straight-through gradient).
    """
    g = gains(cfg, theta)
    s, lc = cfg.scenario, cfg.loss
    cam = sc.arm.camera
    arm = cfg.backend == "arm"
    ep = episode._replace(gain=g.vision, pi=g.pi) if arm else episode._replace(gain=g.vision)
    r, dt = backend_rollout(cfg.backend, sc, s, ep, key, remat=cfg.gradient == "reverse")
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
    settled, t_settle = settling(true_err, s.settle_px, dt)
    return LossTerms(
        loss=loss,
        feature=feature,
        velocity=velocity,
        image=image,
        torque=torque,
        settled=settled,
        settling_time=t_settle,
        final_error_px=true_err[-1],
    )


def batch_terms(cfg: TuneConfig, sc: Scenario, theta: Array, batch: Scenarios) -> LossTerms:
    """:func:`episode_loss` of every episode of ``batch`` (B leading)."""
    return jax.vmap(lambda ep, k: episode_loss(cfg, sc, theta, ep, k))(batch.episodes, batch.keys)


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


def loss_and_grad(cfg: TuneConfig, sc: Scenario, theta: Array, batch: Scenarios) -> Evaluation:
    """The masked mean loss over ``batch`` and its gradient with respect to
    ``theta``, by ``cfg.gradient`` mode, from per-episode gradients (so an episode
    whose gradient is not finite is left out, not the batch)."""

    def one(th, ep, k):
        t = episode_loss(cfg, sc, th, ep, k)
        return t.loss, t

    if cfg.gradient == "reverse":
        per = jax.value_and_grad(one, has_aux=True)
        ((_, terms), grads) = jax.vmap(per, in_axes=(None, 0, 0))(theta, batch.episodes, batch.keys)
    else:
        per = jax.jacfwd(one, has_aux=True)
        grads, terms = jax.vmap(per, in_axes=(None, 0, 0))(theta, batch.episodes, batch.keys)
    loss, grad, used = masked_mean(terms.loss, grads, batch.ok)
    return Evaluation(loss=loss, grad=grad, used=used, terms=terms, grads=grads)
