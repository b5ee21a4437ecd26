"""The configuration of a Monte Carlo study (``jaxservo study``): its factors
and its grid of conditions or its global sensitivity design, checked without
JAX or NumPy (the episodes are :mod:`jaxservo.study`'s, the runner
:mod:`jaxservo.study_runner`)."""

from __future__ import annotations

import dataclasses
import functools
import itertools
import typing
import warnings
from collections.abc import Callable
from typing import Any, Literal, NamedTuple

from jaxservo.config import Label, Note, Seed, require
from jaxservo.lens_config import LensConfig
from jaxservo.rules import DEPTH_RULES, DEPTH_SOURCES, INTERACTION_FORMS, rule_pair
from jaxservo.scenario_config import GainConfig, RunConfig

if typing.TYPE_CHECKING:
    import numpy as np

#: RunConfig fields that a study varies as factors (set them in the study, not in ``scenario``).
FACTOR_FIELDS = (
    "rounding",
    "noise_px",
    "interaction",
    "depth_source",
    "depth_rule",
    "gain",
    "latency_frames",
    "seed",
)


@dataclasses.dataclass(frozen=True)
class PoseSampling:
    """Initial camera poses relative to the desired one, in the desired camera frame.

    Attributes:
      offset_xy_m: lateral offset, uniform in ``[-offset_xy_m, offset_xy_m]`` on x and y [m].
      offset_z_m: (min, max) offset along the optical axis [m] (negative: farther away).
      tilt_deg: rotation about a uniformly random axis of the image plane, uniform
        in ``[0, tilt_deg]`` [deg].
      roll_deg: (min, max) rotation about the optical axis [deg].
      attempts: candidate poses drawn per episode; the first from which the four
        vertices are in view (and, on the arm, that inverse kinematics reaches) is
        used. An episode with none is reported with ``start_ok = false``.
    """

    offset_xy_m: float = 0.04
    offset_z_m: tuple[float, float] = (-0.2, -0.05)
    tilt_deg: float = 10.0
    roll_deg: tuple[float, float] = (-60.0, 60.0)
    attempts: int = 4

    def check(self, prefix: str = "") -> None:
        require(self.offset_xy_m >= 0, prefix + "offset_xy_m", "an offset >= 0 m", self.offset_xy_m)
        lo, hi = self.offset_z_m
        require(lo <= hi, prefix + "offset_z_m", "(min, max) with min <= max", self.offset_z_m)
        require(0 <= self.tilt_deg <= 60, prefix + "tilt_deg", "a tilt in [0, 60] deg", self.tilt_deg)
        lo, hi = self.roll_deg
        require(
            -180 <= lo <= hi <= 180, prefix + "roll_deg", "(min, max) within [-180, 180] deg", self.roll_deg
        )
        require(1 <= self.attempts <= 32, prefix + "attempts", "an integer in [1, 32]", self.attempts)


def _level(ok: Callable[[Any], bool], expected: str) -> Callable[[Any, str], None]:
    """A level check: ``require(ok(level), field, expected, level)``."""
    return lambda level, field: require(ok(level), field, expected, level)


def _gain_check(g: GainConfig, field: str) -> None:
    g.check(field + ".")


class Factor(NamedTuple):
    """One study factor: the :class:`StudyConfig` field that lists its levels, the
    check of one level, and the condition columns a level sets. Its effect on
    the episode is in :func:`condition_fields` (by column name)."""

    name: str
    check: Callable[[Any, str], None]  # (level, field name) -> None, or ConfigError
    columns: Callable[[Any], dict]  # level -> {column: plain value}
    optional: bool = False  # the field may be null (no levels, no columns)


def _names(names: tuple[str, ...]) -> Callable[[Any, str], None]:
    return _level(lambda x: x in names, "one of " + ", ".join(names))


#: The study factors in condition order (the last varies fastest). Adding a
#: factor: one entry here (a field of :class:`StudyConfig` of the same name),
#: its columns' effect on the episode in :func:`condition_fields`, and, for a
#: column that is a name, its vocabulary in :data:`COLUMN_NAMES`.
FACTORS = (
    Factor("rounding", _level(lambda x: isinstance(x, bool), "true or false"), lambda x: {"rounding": x}),
    Factor("noise_px", _level(lambda x: x >= 0, "a noise level >= 0 px"), lambda x: {"noise_px": x}),
    Factor("interaction", _names(INTERACTION_FORMS), lambda x: {"interaction": x}),
    Factor("depth_source", _names(DEPTH_SOURCES), lambda x: {"depth_source": x}),
    Factor(
        "depth_rule",
        _names(DEPTH_RULES),
        lambda x: {} if x is None else dict(zip(("interaction", "depth_source"), rule_pair(x), strict=True)),
        optional=True,
    ),
    Factor(
        "gain",
        _gain_check,
        lambda g: {"gain_l0": g.l0, "gain_linf": g.linf, "gain_l0_slope": g.l0_slope},
    ),
    Factor("latency_frames", _level(lambda x: x in (0, 1), "0 or 1"), lambda x: {"latency_frames": x}),
    Factor(
        "focal_error",
        _level(lambda x: -0.5 < x < 0.5, "a relative error in (-0.5, 0.5)"),
        lambda x: {"focal_error": x},
    ),
    Factor(
        "side_error",
        _level(lambda x: -0.5 < x < 0.5, "a relative error in (-0.5, 0.5)"),
        lambda x: {"side_error": x},
    ),
    Factor(
        "lens_k1_error",
        _level(lambda x: -1.0 <= x <= 1.0, "an error in [-1, 1]"),
        lambda x: {"lens_k1_error": x},
    ),
    Factor(
        "hand_eye_mm",
        _level(lambda x: 0 <= x <= 100, "an error in [0, 100] mm"),
        lambda x: {"hand_eye_mm": x},
    ),
    Factor(
        "hand_eye_deg",
        _level(lambda x: 0 <= x <= 45, "an error in [0, 45] deg"),
        lambda x: {"hand_eye_deg": x},
    ),
)

#: Condition columns whose values are names, and their vocabulary (the
#: condition arrays hold their indices).
COLUMN_NAMES = {"interaction": INTERACTION_FORMS, "depth_source": DEPTH_SOURCES}


#: The outputs a design can analyse (numeric episode columns): the success
#: flag, the settling time (censored at the episode's end when it never
#: settles), the final error and the peak speed by default.
DESIGN_OUTPUTS = (
    "converged",
    "settling_time_s",
    "final_pixel_error_px",
    "final_true_pixel_error_px",
    "peak_pixel_error_px",
    "left_image",
    "depth_error_rms",
    "depth_error_max",
    "peak_speed_m_s",
    "peak_rate_deg_s",
    "peak_torque_Nm",
    "peak_torque_fraction",
    "saturation_fraction",
)

#: Outputs the camera backend leaves null.
ARM_ONLY_OUTPUTS = ("peak_torque_Nm", "peak_torque_fraction", "saturation_fraction")


def _range_check(ok: Callable[[float], bool], expected: str) -> Callable[[tuple[float, float], str], None]:
    def check(bounds, field):
        require(len(bounds) == 2, field, "[low, high] (or leave the factor out)", list(bounds))
        lo, hi = bounds
        require(lo < hi, field, "[low, high] with low < high", list(bounds))
        require(ok(lo) and ok(hi), field, expected, list(bounds))

    return check


@dataclasses.dataclass(frozen=True)
class DesignFactors:
    """The continuous factors a design samples, each ``[low, high]`` (uniform),
    or left out (``[]``: not sampled, the study's single grid level holds). Their
    effect is that of the grid factor of the same name (:class:`StudyConfig`),
    except ``gain`` and ``latency_prob``.

    Attributes:
      noise_px: pixel noise sigma [px].
      focal_error: relative error of the controller's focal lengths.
      side_error: relative error of the controller's face sides.
      lens_k1_error: error of the controller's ``k1``.
      hand_eye_mm, hand_eye_deg: size of the hand-eye error [mm], [deg].
      gain: a constant vision gain ``lambda`` (``l0 = linf = lambda``, no slope).
      latency_prob: the probability that an episode has the one-frame vision
        latency (``latency_frames = 1``): the scenario's latency is on or off
        for a whole episode, so each episode draws it, ``u < latency_prob``
        with ``u`` uniform per random draw (:func:`jaxservo.gsa.blocks`: the
        rows the estimator compares share ``u``). A per-frame latency
        probability is not modelled.
    """

    noise_px: tuple[float, ...] = ()
    focal_error: tuple[float, ...] = ()
    side_error: tuple[float, ...] = ()
    lens_k1_error: tuple[float, ...] = ()
    hand_eye_mm: tuple[float, ...] = ()
    hand_eye_deg: tuple[float, ...] = ()
    gain: tuple[float, ...] = ()
    latency_prob: tuple[float, ...] = ()

    def check(self, prefix: str = "") -> None:
        checks = {
            "noise_px": _range_check(lambda x: 0 <= x <= 50, "a range within [0, 50] px"),
            "focal_error": _range_check(lambda x: -0.5 < x < 0.5, "a range within (-0.5, 0.5)"),
            "side_error": _range_check(lambda x: -0.5 < x < 0.5, "a range within (-0.5, 0.5)"),
            "lens_k1_error": _range_check(lambda x: -1.0 <= x <= 1.0, "a range within [-1, 1]"),
            "hand_eye_mm": _range_check(lambda x: 0 <= x <= 100, "a range within [0, 100] mm"),
            "hand_eye_deg": _range_check(lambda x: 0 <= x <= 45, "a range within [0, 45] deg"),
            "gain": _range_check(lambda x: 0 < x <= 100, "a range of gains within (0, 100]"),
            "latency_prob": _range_check(lambda x: 0 <= x <= 1, "a range of probabilities within [0, 1]"),
        }
        for name, bounds in self.bounds().items():
            checks[name](bounds, prefix + name)
        require(
            len(self.bounds()) >= 1,
            prefix.rstrip("."),
            "at least one factor with [low, high]: one of "
            + ", ".join(f.name for f in dataclasses.fields(self)),
            Note("none"),
        )

    def bounds(self) -> dict[str, tuple[float, float]]:
        """The sampled factors (field order), name -> (low, high)."""
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if getattr(self, f.name)}


@dataclasses.dataclass(frozen=True)
class DesignConfig:
    """A global sensitivity design: continuous factors sampled instead of a grid,
    one episode per design row (its factor values and one of the study's random
    draws: initial pose, hand-eye directions, noise), analysed by
    :mod:`jaxservo.gsa` into ``indices.json``.

    Attributes:
      method: ``sobol`` (Saltelli's sampling, first-order and total Sobol'
        indices; ``samples (D + 2)`` episodes for ``D`` factors) or ``morris``
        (``samples`` trajectories, ``samples (D + 1)`` episodes; mu*, sigma).
      samples: Sobol' base samples N (a power of 2), or Morris trajectories.
      factors: the sampled factors and their ranges.
      levels: Morris grid levels (even).
      seed: seed of the design (the Sobol' scrambling, the Morris trajectories)
        and of the bootstrap; the episodes' draws use the study's ``seed``.
      bootstrap: bootstrap resamples of the confidence intervals.
      conf_level: their confidence level.
      outputs: episode columns analysed (:data:`DESIGN_OUTPUTS`); booleans as 0/1,
        a settling time that never came as the episode's duration.
    """

    method: Literal["sobol", "morris"] = "sobol"
    samples: int = 64
    factors: DesignFactors = DesignFactors(noise_px=(0.0, 1.0))
    levels: int = 4
    seed: Seed = 0
    bootstrap: int = 200
    conf_level: float = 0.95
    outputs: tuple[str, ...] = ("converged", "settling_time_s", "final_true_pixel_error_px", "peak_speed_m_s")

    def check(self, prefix: str = "") -> None:
        p = prefix
        self.factors.check(p + "factors.")
        if self.method == "sobol":
            ok = 2 <= self.samples <= 2**20 and self.samples & (self.samples - 1) == 0
            require(ok, p + "samples", "a power of 2 in [2, 2**20] (Sobol' base samples)", self.samples)
        else:
            require(
                2 <= self.samples <= 10**6,
                p + "samples",
                "an integer in [2, 10**6] (trajectories)",
                self.samples,
            )
        require(
            2 <= self.levels <= 64 and self.levels % 2 == 0,
            p + "levels",
            "an even integer in [2, 64]",
            self.levels,
        )
        require(10 <= self.bootstrap <= 10**5, p + "bootstrap", "an integer in [10, 10**5]", self.bootstrap)
        require(0.5 <= self.conf_level < 1, p + "conf_level", "a level in [0.5, 1)", self.conf_level)
        require(
            len(self.outputs) >= 1, p + "outputs", "a non-empty list of episode columns", list(self.outputs)
        )
        for i, name in enumerate(self.outputs):
            require(name in DESIGN_OUTPUTS, f"{p}outputs[{i}]", "one of " + ", ".join(DESIGN_OUTPUTS), name)
        require(
            len(set(self.outputs)) == len(self.outputs), p + "outputs", "each output once", list(self.outputs)
        )
        rows = self.n_rows
        require(
            rows <= 10**7, p + "samples", f"at most 10**7 episodes in all (got {rows} rows)", self.samples
        )

    @property
    def n_rows(self) -> int:
        """Episodes of the design (:func:`jaxservo.gsa.n_rows`)."""
        from jaxservo import gsa

        return gsa.n_rows(self.method, self.samples, len(self.factors.bounds()))


@functools.lru_cache(maxsize=4)
def _design_conditions(cfg: StudyConfig) -> tuple[dict, ...]:
    """:meth:`StudyConfig.design_conditions`, once per config (the runner asks per chunk)."""
    return tuple(cfg.design_conditions())


@functools.lru_cache(maxsize=8)
def design_rows(design: DesignConfig) -> tuple[np.ndarray, np.ndarray]:
    """The design matrix ``(rows, D)`` of ``design`` (:func:`jaxservo.gsa.sample`)
    and each row's random-draw index (:func:`jaxservo.gsa.blocks`), read-only."""
    from jaxservo import gsa

    bounds = design.factors.bounds()
    X = gsa.sample(design.method, bounds, design.samples, levels=design.levels, seed=design.seed)
    draws = gsa.blocks(design.method, design.samples, len(bounds))
    X.flags.writeable = False
    draws.flags.writeable = False
    return X, draws


@dataclasses.dataclass(frozen=True)
class StudyConfig:
    """A Monte Carlo study (``configs/sensitivity.yaml``). Saved with its results.

    Attributes:
      name: a label for the results.
      backend: ``camera`` (free-flying camera) or ``arm`` (the MJX arm).
      scenario: the base scenario (target, desired pose, duration, rates, inner
        loop, saturation); its factor fields (:data:`FACTOR_FIELDS`) are set by
        the study's lists instead.
      episodes_per_condition: initial poses per condition.
      poses: how the initial poses are sampled.
      rounding, noise_px, interaction, depth_source, gain, latency_frames:
        factor levels (:data:`FACTORS`); ``interaction`` x ``depth_source``
        separates the form of ``L_hat`` from the depth error.
      depth_rule: deprecated (one release): null, or a list of legacy rule names
        (:data:`jaxservo.ibvs.LEGACY_RULES`), one factor whose levels are their
        ``(interaction, depth_source)`` pairs (then leave ``interaction`` and
        ``depth_source`` at their defaults).
      focal_error: relative error of the controller's focal lengths (0.01: 1 % long).
      side_error: relative error of the controller's face sides.
      lens_k1_error: error of the controller's first radial distortion
        coefficient ``k1`` (added to its nominal lens's: the calibrated one if
        ``scenario.calibration`` is given, else the true ``scenario.lens``, or
        an ideal lens when that is null): a calibration error of the lens.
        Every error factor is relative to the controller's nominal model.
      hand_eye_mm, hand_eye_deg: size of the hand-eye error (translation [mm],
        rotation [deg]), in a random direction per pose.
      chunk_size: episodes per device per chunk (bounds memory; the unit saved).
      seed: PRNG seed of poses, hand-eye directions and pixel noise.
      design: null (the grid), or a global sensitivity design
        (:class:`DesignConfig`): its rows are the conditions, one episode each
        (``episodes_per_condition`` is then left out), its factors are
        sampled in their ranges and every factor list must hold one level
        (the fixed value of the factors it does not sample; those it samples
        stay at their defaults). The runner also writes the indices.
    """

    name: Label = "study"
    backend: Literal["camera", "arm"] = "camera"
    scenario: RunConfig = RunConfig(compare_rules=False)
    episodes_per_condition: int = 64
    poses: PoseSampling = PoseSampling()
    rounding: tuple[bool, ...] = (True,)
    noise_px: tuple[float, ...] = (0.0,)
    interaction: tuple[str, ...] = ("paper",)
    depth_source: tuple[str, ...] = ("estimated",)
    depth_rule: tuple[str, ...] | None = None
    gain: tuple[GainConfig, ...] = (GainConfig(),)
    latency_frames: tuple[int, ...] = (0,)
    focal_error: tuple[float, ...] = (0.0,)
    side_error: tuple[float, ...] = (0.0,)
    lens_k1_error: tuple[float, ...] = (0.0,)
    hand_eye_mm: tuple[float, ...] = (0.0,)
    hand_eye_deg: tuple[float, ...] = (0.0,)
    chunk_size: int = 256
    seed: Seed = 0
    design: DesignConfig | None = None

    def __post_init__(self):
        if self.depth_rule is not None:
            warnings.warn(
                "study field 'depth_rule' is deprecated: list 'interaction' and 'depth_source' levels"
                " (docs/model.md section 2 maps each old name to its pair)",
                FutureWarning,
                stacklevel=3,
            )

    def check(self, prefix: str = "") -> None:
        p = prefix
        base = RunConfig(compare_rules=False)
        for f in FACTOR_FIELDS:
            require(
                getattr(self.scenario, f) == getattr(base, f),
                f"{p}scenario.{f}",
                f"its default (a study sets '{f}' as a factor: use the study's field)",
                getattr(self.scenario, f),
            )
        require(
            1 <= self.episodes_per_condition <= 10**7,
            p + "episodes_per_condition",
            "an integer in [1, 10**7]",
            self.episodes_per_condition,
        )
        require(1 <= self.chunk_size <= 65536, p + "chunk_size", "an integer in [1, 65536]", self.chunk_size)
        for factor in FACTORS:
            levels = getattr(self, factor.name)
            if levels is None and factor.optional:
                continue
            require(len(levels) >= 1, p + factor.name, "a non-empty list of levels", levels)
            for i, level in enumerate(levels):
                factor.check(level, f"{p}{factor.name}[{i}]")
        if self.depth_rule is not None:
            for f in ("interaction", "depth_source"):
                require(
                    getattr(self, f) == getattr(StudyConfig, f),
                    p + f,
                    "its default when the deprecated 'depth_rule' is given (give one or the other)",
                    getattr(self, f),
                )
        self.scenario.check(p + "scenario.")
        self.poses.check(p + "poses.")
        if self.design is not None:
            self._check_design(p)

    def _check_design(self, p: str) -> None:
        self.design.check(p + "design.")
        require(
            self.episodes_per_condition == StudyConfig.episodes_per_condition,
            p + "episodes_per_condition",
            "its default when a design is given (one episode per design row: leave it out)",
            self.episodes_per_condition,
        )
        if self.backend == "camera":
            for i, name in enumerate(self.design.outputs):
                require(
                    name not in ARM_ONLY_OUTPUTS,
                    f"{p}design.outputs[{i}]",
                    "an output of the camera backend (the torque columns are the arm's)",
                    name,
                )
        sampled = self.design.factors.bounds()
        for factor in FACTORS:
            levels = getattr(self, factor.name)
            if levels is None:
                continue
            require(
                len(levels) == 1,
                p + factor.name,
                "one level when a design is given (the design samples its factors; the list fixes the others)",
                levels,
            )
        for name in sampled:
            grid = "latency_frames" if name == "latency_prob" else name
            require(
                getattr(self, grid) == getattr(StudyConfig, grid),
                p + grid,
                f"its default: design.factors.{name} samples it",
                getattr(self, grid),
            )

    @property
    def conditions(self) -> list[dict]:
        """The conditions in order (the last factor varies fastest), as plain dicts
        of the condition columns (:data:`CONDITION_COLUMNS`); with a design, one
        per design row (see :meth:`design_conditions`)."""
        if self.design is not None:
            return list(_design_conditions(self))
        return self._grid()

    def _grid(self) -> list[dict]:
        levels = [getattr(self, f.name) or (None,) for f in FACTORS]
        out = []
        for combo in itertools.product(*levels):
            row = {}
            for factor, level in zip(FACTORS, combo, strict=True):
                row.update(factor.columns(level))
            out.append(row)
        return out

    def design_conditions(self) -> list[dict]:
        """One condition per design row: the grid's single condition with the
        row's sampled factors (:class:`DesignFactors`) set, each with the
        design's columns (:meth:`design_columns`) too."""
        X, draws = design_rows(self.design)
        names = list(self.design.factors.bounds())
        base = self._grid()[0]
        u = None
        if "latency_prob" in names:  # one uniform per random draw (shared as the draws are)
            import numpy as np

            u = np.random.default_rng([self.seed, 0x1A7E]).random(int(draws.max()) + 1)[draws]
        rows = []
        for r in range(X.shape[0]):
            row = dict(base)
            for name, x in zip(names, X[r].tolist(), strict=True):
                if name == "gain":
                    row.update(gain_l0=x, gain_linf=x, gain_l0_slope=0.0)
                elif name == "latency_prob":
                    row["latency_frames"] = int(u[r] < x)
                else:
                    row[name] = x
                if name in DESIGN_COLUMNS:
                    row[name] = x
            rows.append(row)
        return rows

    @property
    def design_columns(self) -> tuple[str, ...]:
        """Columns of the design's sampled values that are not condition columns
        (:data:`DESIGN_COLUMNS`, ``gain`` and ``latency_prob``) in the table."""
        if self.design is None:
            return ()
        return tuple(n for n in self.design.factors.bounds() if n in DESIGN_COLUMNS)

    @property
    def per_condition(self) -> int:
        """Episodes per condition: ``episodes_per_condition``, or 1 with a design."""
        return 1 if self.design is not None else self.episodes_per_condition

    def pose_index(self, episodes: np.ndarray) -> np.ndarray:
        """The random-draw (initial pose) index of each episode: ``episode % E``
        on a grid, the design row's draw (:func:`jaxservo.gsa.blocks`) with a design."""
        import numpy as np

        episodes = np.asarray(episodes)
        if self.design is None:
            return episodes % self.episodes_per_condition
        return design_rows(self.design)[1][episodes // self.per_condition]

    def base_scenario(self) -> RunConfig:
        """The scenario the study's episodes start from: ``scenario``, with an
        ideal lens (all coefficients 0, numerically the pinhole) when the lens
        error is studied and ``scenario.lens`` is null, so that the controller's
        camera can carry the erroneous lens."""
        studied = any(x != 0 for x in self.lens_k1_error)
        studied |= self.design is not None and bool(self.design.factors.lens_k1_error)
        if self.scenario.lens is None and studied:
            return dataclasses.replace(self.scenario, lens=LensConfig())
        return self.scenario

    @property
    def n_episodes(self) -> int:
        if self.design is not None:
            return self.design.n_rows
        return len(self.conditions) * self.episodes_per_condition


#: Condition columns of the episode table, in order.
CONDITION_COLUMNS = tuple(StudyConfig().conditions[0])
#: Design factors that set condition columns other than their name, and their
#: own column in a design study's table (their sampled value).
DESIGN_COLUMNS = {
    "gain": "design factor: the constant gain lambda sampled (gain_l0 = gain_linf = lambda)",
    "latency_prob": "design factor: the latency probability sampled (latency_frames: the episode's draw)",
}
