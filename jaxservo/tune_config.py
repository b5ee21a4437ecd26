"""The configuration of gain tuning (``jaxservo tune``): the tuned quantities,
the loss weights, the optimizer and the baselines it is compared with, checked
without JAX (the loss and its gradient are :mod:`jaxservo.tune`'s)."""

from __future__ import annotations

import dataclasses
import math
from typing import Literal

from jaxservo.config import Label, Seed, require
from jaxservo.scenario_config import RunConfig
from jaxservo.study_config import PoseSampling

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
      gradient: ``forward`` (``jax.jacfwd``, the default) or ``reverse``
        (``jax.grad`` with per-frame rematerialisation): the same gradient
        (to 2e-6 on configs/tune.yaml). Forward mode carries one tangent per
        parameter; reverse mode re-runs each frame and transposes MuJoCo's
        step, a program about twice as large. Measured on 2 cores (README,
        "Gain tuning"): one gradient of configs/tune.yaml (3 parameters)
        50.3 s cold / 9.5 s warm forward against 96.0 s / 17.1 s reverse; at
        13 parameters (configs/tune_per_joint.yaml) the same time per
        gradient episode (221 / 211 ms) and half the compile (49 / 94 s).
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
    gradient: Literal["reverse", "forward"] = "forward"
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


def param_names(cfg: TuneConfig) -> tuple[str, ...]:
    """Names of the entries of ``theta``: ``log_<quantity>`` (the logarithm of a
    positive quantity, :func:`quantities`) or, for a bounded one,
    ``bounded_log_<quantity>`` (the unconstrained coordinate of its logarithm,
    :class:`BoundConfig`)."""
    bounded = {b.param for b in cfg.bounds}
    return tuple(("bounded_log_" if n in bounded else "log_") + n for n, _ in quantities(cfg))
