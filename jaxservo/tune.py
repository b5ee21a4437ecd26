"""Gradient-based gain tuning through the rollout: the configuration, the
parameterisation of the gains, the differentiable loss and its masked gradient.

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
from typing import Any, Literal, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxservo.camera import normalize
from jaxservo.config import Label, Seed, require
from jaxservo.ibvs import Gain
from jaxservo.joint_control import PIGains
from jaxservo.scenario import GainConfig, RunConfig, Scenario
from jaxservo.sim_camera import Episode
from jaxservo.study import PoseSampling, backend_episode, backend_rollout, camera_settings, initial_pose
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


#: Loop values besides the gains that ``TuneConfig.also_tune`` may add to the
#: tuned parameters, by the :class:`jaxservo.RunConfig` field each replaces: the
#: continuity term's rate [1/s] (the scenario must have one), the twist
#: saturation [m/s], [deg/s], and the arm's largest damping of its camera
#: Jacobian's inverse (arm only).
LOOP_PARAMS = ("continuity_rate", "v_max", "w_max_deg", "damping_max")


@dataclasses.dataclass(frozen=True)
class BoundConfig:
    """A box constraint on one tuned quantity, in its natural units, kept by
    reparameterisation (no projection, no penalty): ``log x`` is a smooth map of
    an unconstrained coordinate onto ``(log low, log high)`` with slope 1 away
    from the bounds (see :func:`jaxservo.tune.param_names`).

    Attributes:
      param: the quantity (a name of :func:`jaxservo.tune.quantities`: ``lambda``,
        ``linf``, ``l0_minus_linf``, ``l0_slope``, ``kp_scale``, ``ki_scale``,
        ``kp_1`` ... ``ki_6``, or an ``also_tune`` name).
      low, high: the bounds (> 0; null: none on that side); the initial value
        must lie strictly inside.
    """

    param: str = "lambda"
    low: float | None = None
    high: float | None = None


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
      also_tune: loop values tuned with the gains (:data:`LOOP_PARAMS`), each
        from the scenario's value; ``damping_max`` on the arm only,
        ``continuity_rate`` when the scenario has one. The velocity term of the
        loss stays scaled by the scenario's (initial) saturation limits.
      bounds: box constraints on tuned quantities (:class:`BoundConfig`); the
        grid, the random search and CMA-ES search inside them too.
      early_stop: stop when the held-out loss has not improved for this many
        held-out evaluations in a row (0: never; needs ``heldout_every > 0``).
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
    also_tune: tuple[Literal["continuity_rate", "v_max", "w_max_deg", "damping_max"], ...] = ()
    bounds: tuple[BoundConfig, ...] = ()
    early_stop: int = 0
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
        self._check_loop(p)
        self._check_bounds(p)
        self.grid.check(p + "grid.", len(param_names(self)))
        self.baselines.check(p + "baselines.")

    def _check_loop(self, p: str) -> None:
        require(0 <= self.early_stop <= 10000, p + "early_stop", "an integer in [0, 10000]", self.early_stop)
        require(
            self.early_stop == 0 or self.heldout_every > 0,
            p + "early_stop",
            "0 unless heldout_every > 0 (it stops on the held-out loss)",
            self.early_stop,
        )
        for i, name in enumerate(self.also_tune):
            f = f"{p}also_tune[{i}]"
            require(name not in self.also_tune[:i], f, "each loop value once", name)
            require(
                name != "damping_max" or self.backend == "arm",
                f,
                "not damping_max on the camera backend (it has no Jacobian to invert)",
                name,
            )
            require(
                name != "continuity_rate" or self.scenario.continuity_rate is not None,
                f,
                "not continuity_rate while scenario.continuity_rate is null (set the initial rate there)",
                name,
            )

    def _check_bounds(self, p: str) -> None:
        q = dict(quantities(self))
        seen: list[str] = []
        for i, b in enumerate(self.bounds):
            f = f"{p}bounds[{i}]."
            require(b.param in q, f + "param", "a tuned quantity: " + ", ".join(q), b.param)
            require(b.param not in seen, f + "param", "each quantity bounded once", b.param)
            seen.append(b.param)
            require(b.low is not None or b.high is not None, f + "low", "a bound on at least one side", b.low)
            for side in ("low", "high"):
                x = getattr(b, side)
                require(x is None or (math.isfinite(x) and x > 0), f + side, "a bound > 0 or null", x)
            if b.low is not None and b.high is not None:
                require(b.low < b.high, f + "high", f"a bound above low ({b.low:g})", b.high)
            v = q[b.param]
            require(b.low is None or b.low < v, f + "low", f"a bound below the initial value {v:g}", b.low)
            require(
                b.high is None or v < b.high, f + "high", f"a bound above the initial value {v:g}", b.high
            )


# --- parameters -------------------------------------------------------------------


def quantities(cfg: TuneConfig) -> tuple[tuple[str, float], ...]:
    """The tuned quantities in natural units, in ``theta``'s order: ``(name,
    initial value)``. Names: ``lambda`` (constant form) or ``linf``,
    ``l0_minus_linf``, ``l0_slope`` (adaptive); ``kp_scale``, ``ki_scale``
    (``tune_pi: scale``) or ``kp_1`` ... ``kp_6``, ``ki_1`` ... ``ki_6``
    (``per_joint``); then the ``also_tune`` names (:data:`LOOP_PARAMS`). Every
    one is positive."""
    s, g = cfg.scenario, cfg.scenario.gain
    if cfg.gain_form == "constant":
        q = [("lambda", g.linf)]
    else:
        q = [("linf", g.linf), ("l0_minus_linf", g.l0 - g.linf), ("l0_slope", g.l0_slope)]
    if cfg.tune_pi == "scale":
        q += [("kp_scale", 1.0), ("ki_scale", 1.0)]
    elif cfg.tune_pi == "per_joint":
        q += [(f"kp_{j + 1}", k) for j, k in enumerate(s.kp)] + [
            (f"ki_{j + 1}", k) for j, k in enumerate(s.ki)
        ]
    q += [(name, getattr(s, name)) for name in cfg.also_tune]
    return tuple((n, float(v)) for n, v in q)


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


def param_names(cfg: TuneConfig) -> tuple[str, ...]:
    """Names of the entries of ``theta``: ``log_<quantity>`` (the logarithm of a
    positive quantity, :func:`quantities`) or, for a bounded one,
    ``bounded_log_<quantity>`` (the unconstrained coordinate of its logarithm,
    :class:`BoundConfig`)."""
    bounded = {b.param for b in cfg.bounds}
    return tuple(("bounded_log_" if n in bounded else "log_") + n for n, _ in quantities(cfg))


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
        per = jax.value_and_grad(one, has_aux=True)
        ((_, terms), grads) = jax.vmap(per, in_axes=(None, 0, 0))(theta, batch.episodes, batch.keys)
    else:
        per = jax.jacfwd(one, has_aux=True)
        grads, terms = jax.vmap(per, in_axes=(None, 0, 0))(theta, batch.episodes, batch.keys)
    loss, grad, used = masked_mean(terms.loss, grads, batch.ok)
    return Evaluation(loss=loss, grad=grad, used=used, terms=terms, grads=grads)
