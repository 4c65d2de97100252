"""The parameter tree: every default of the model in one set of frozen dataclasses.

Each section is named after a part of the model (``cab``, ``visibility``, ``game`` ...).
Every field carries the rule it must satisfy; :func:`from_dict` builds a validated tree
from a (possibly partial) nested mapping and raises :class:`ParamError` naming the field
and the broken rule. No I/O happens here: reading and writing TOML lives in
:mod:`scpipeline.common.paramfile`.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

__all__ = [
    "MIN_DT_S",
    "AEBParams",
    "AVParams",
    "CabParams",
    "DriverParams",
    "GameParams",
    "MetricsParams",
    "ParamError",
    "Params",
    "PopulationParams",
    "RSSParams",
    "ScenarioParams",
    "StudyParams",
    "VisibilityParams",
    "fit_bounds",
    "fit_choices",
    "from_dict",
    "replace",
    "to_dict",
]


class ParamError(ValueError):
    """An invalid parameter value; ``field`` is the dotted path, ``rule`` the broken rule."""

    def __init__(self, field_path: str, rule: str, value: object = None) -> None:
        self.field = field_path
        self.rule = rule
        self.value = value
        super().__init__(f"parameter {field_path} = {value!r} is invalid: must be {rule}")


Check = Callable[[Any], bool]


def _p(
    default: Any,
    check: Check | None = None,
    rule: str = "",
    doc: str = "",
    fit: tuple[float, float] | None = None,
) -> Any:
    """A field with a default, a validity check and the rule in words; ``fit``: the bounds
    of a population-fit parameter (of its value, or of both ends of a range)."""
    return field(default=default, metadata={"check": check, "rule": rule, "doc": doc, "fit": fit})


def _reading(default: str, options: tuple[str, ...], doc: str) -> Any:
    """A categorical field whose value is one reading of the paper among ``options``: the
    population fit chooses among them (:func:`fit_choices`)."""
    return field(
        default=default,
        metadata={
            "check": _one_of(*options),
            "rule": "one of " + ", ".join(options),
            "doc": doc,
            "fit": None,
            "choices": options,
        },
    )


def _finite(x: Any) -> bool:
    return isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x)


def _pos(x: Any) -> bool:
    return _finite(x) and x > 0


def _nonneg(x: Any) -> bool:
    return _finite(x) and x >= 0


def _neg(x: Any) -> bool:
    return _finite(x) and x < 0


def _unit(x: Any) -> bool:
    return _finite(x) and 0 <= x <= 1


def _float_or_nan(x: Any) -> bool:
    return isinstance(x, int | float) and not isinstance(x, bool) and not math.isinf(x)


def _int(x: Any) -> bool:
    return isinstance(x, int) and not isinstance(x, bool)


def _one_of(*options: str) -> Check:
    return lambda x: x in options


def _range_pair(x: Any) -> bool:
    return (
        isinstance(x, list | tuple) and len(x) == 2 and all(_finite(v) for v in x) and x[0] <= x[1]
    )


#: The smallest integration step accepted (s): 0.1 ms is far below any vehicle dynamics.
MIN_DT_S = 1e-4

POS = (_pos, "a finite number > 0")
NONNEG = (_nonneg, "a finite number >= 0")
NEG = (_neg, "a finite number < 0")
UNIT = (_unit, "a number in [0, 1]")
FINITE = (_finite, "a finite number")
PAIR = (_range_pair, "a pair [low, high] of finite numbers with low <= high")
BOOL = (lambda x: isinstance(x, bool), "true or false")
STR = (lambda x: isinstance(x, str), "a string")
INT = (_int, "an integer")
FLOAT_OR_NAN = (_float_or_nan, "a number (nan: not known)")
#: The smallest integration step accepted, s.
DT_MIN_S = 1e-4


class _Section:
    """Mixin: field-level validation in ``__post_init__`` plus cross-field rules."""

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):  # type: ignore[arg-type]
            check = f.metadata.get("check")
            value = getattr(self, f.name)
            if isinstance(value, list):
                object.__setattr__(self, f.name, tuple(value))
                value = tuple(value)
            if check is not None and not check(value):
                raise ParamError(f.name, f.metadata.get("rule", "valid"), value)
        self._cross_check()

    def _cross_check(self) -> None:
        """Rules that involve several fields of the section."""


@dataclass(frozen=True)
class ScenarioParams(_Section):
    """Scenario geometry and protocol (docs/model.md sections 1 and 7.1)."""

    lane_width: float = _p(3.5, *POS, doc="lane width c, m; the conflict area is c x c")
    av_length: float = _p(4.6, *POS, doc="AV length, m")
    av_width: float = _p(1.8, *POS, doc="AV width, m")
    hv_length: float = _p(12.0, *POS, doc="HV (tractor + semitrailer) length, m")
    hv_width: float = _p(2.5, *POS, doc="HV width, m")
    spawn_distance_m: float = _p(120.0, *POS, doc="HV distance to the conflict area at spawn")
    av_spawn_distance_m: float = _p(120.0, *POS, doc="AV distance to the conflict area at spawn")
    switch_on_distance_m: float = _p(100.0, *POS, doc="HV distance at which the decider starts")
    post_end_s: float = _p(6.0, *NONNEG, doc="time simulated after the interaction ends, s")
    dt: float = _p(
        0.02,
        lambda x: _finite(x) and x >= MIN_DT_S,
        f"a finite number >= {MIN_DT_S} s (a smaller step only costs time: 60 s of "
        "simulation would take millions of steps)",
        doc="integration step, s (50 Hz)",
    )
    decision_period_s: float = _p(0.1, *POS, doc="decision step, s (10 Hz)")
    hv_vmax_margin_kmh: float = _p(
        15.0, *NONNEG, doc="HV v_max in the game = speed limit + this margin, km/h"
    )
    failed_overspeed_kmh: float = _p(
        15.0, *NONNEG, doc="an interaction fails when the HV exceeds the limit by more, km/h"
    )
    max_duration_s: float = _p(60.0, *POS, doc="hard cap on one rollout from its first step, s")

    def _cross_check(self) -> None:
        if self.dt < DT_MIN_S:
            raise ParamError("dt", f">= {DT_MIN_S} s", self.dt)
        if self.switch_on_distance_m > self.spawn_distance_m:
            raise ParamError(
                "switch_on_distance_m",
                "<= spawn_distance_m",
                self.switch_on_distance_m,
            )
        ratio = self.decision_period_s / self.dt
        if abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
            raise ParamError("decision_period_s", "a whole multiple of dt", self.decision_period_s)

    @property
    def decision_every(self) -> int:
        """Integration steps per decision step."""
        return round(self.decision_period_s / self.dt)


@dataclass(frozen=True)
class CabParams(_Section):
    """Truck cab geometry for the blind zone (Eq. 1, docs/model.md section 2)."""

    w: float = _p(2.5, *POS, doc="cab width, m")
    w_e: float = _p(0.75, *POS, doc="eye point to the cab's left side, m")
    l_e: float = _p(1.3, *POS, doc="eye point to the cab front, m")
    h_e: float = _p(2.45, *POS, doc="eye height above ground, m")
    h_sm: float = _p(1.75, *POS, doc="side-window sill height, m")
    h_fm: float = _p(
        2.0,
        *POS,
        doc="windshield lower edge height, m (sets L_front: 5.8 m at 2.0, 13.9 m at 2.24)",
        fit=(1.9, 2.3),
    )
    cab_length: float = _p(2.3, *POS, doc="cab length (side bands of the blind zone), m")
    reference_point: str = _p(
        "front_center",
        _one_of("front_center", "center", "nearest_corner"),
        "one of front_center, center, nearest_corner",
        doc="which point of the AV decides 'in the blind zone'",
    )

    def _cross_check(self) -> None:
        if self.h_e <= self.h_sm:
            raise ParamError("h_e", f"> h_sm ({self.h_sm})", self.h_e)
        if self.h_e <= self.h_fm:
            raise ParamError("h_e", f"> h_fm ({self.h_fm})", self.h_e)
        if not self.w_e < self.w:
            raise ParamError("w_e", f"in (0, w) = (0, {self.w})", self.w_e)


@dataclass(frozen=True)
class VisibilityParams(_Section):
    """Visibility probability F(theta) (Eqs. 2-4, docs/model.md section 3)."""

    omega_left: float = _p(0.0, *UNIT, doc="attention probability, left")
    omega_center: float = _p(0.17, *UNIT, doc="attention probability, centre")
    omega_right: float = _p(0.83, *UNIT, doc="attention probability, right")
    mu_left_deg: float = _p(-45.0, *FINITE, doc="head angle, left, deg (positive = right)")
    mu_center_deg: float = _p(0.0, *FINITE, doc="head angle, centre, deg")
    mu_right_deg: float = _p(45.0, *FINITE, doc="head angle, right, deg")
    a_c_deg: float = _p(60.0, *POS, doc="central sub-field full width A_c, deg")
    a_max_deg: float = _p(120.0, *POS, doc="scanned front field full width A_max, deg")
    xi: float = _p(1.0, *POS, doc="compensation coefficient xi, in (0, 1]")
    p_min: float = _p(0.3, *POS, doc="visibility at the peripheral edge, in (0, 1]")

    def _cross_check(self) -> None:
        total = self.omega_left + self.omega_center + self.omega_right
        if abs(total - 1.0) > 1e-9:
            raise ParamError(
                "omega_right", "such that omega_left + omega_center + omega_right = 1", total
            )
        if self.xi > 1:
            raise ParamError("xi", "in (0, 1]", self.xi)
        if self.p_min > 1:
            raise ParamError("p_min", "in (0, 1]", self.p_min)
        if not self.a_c_deg < self.a_max_deg <= 360:
            raise ParamError(
                "a_max_deg", f"in (a_c_deg, 360] = ({self.a_c_deg}, 360]", self.a_max_deg
            )

    @property
    def omega(self) -> tuple[float, float, float]:
        return (self.omega_left, self.omega_center, self.omega_right)

    @property
    def mu_deg(self) -> tuple[float, float, float]:
        return (self.mu_left_deg, self.mu_center_deg, self.mu_right_deg)


@dataclass(frozen=True)
class GameParams(_Section):
    """The decision game (Table 1, Eqs. 5-13, docs/model.md section 4)."""

    alpha: float = _p(0.6, *NONNEG, doc="safety weight")
    beta: float = _p(0.4, *NONNEG, doc="efficiency weight")
    gamma: float = _p(0.3, *NONNEG, doc="social-fitness weight (SC only)")
    lambda_: float = _p(0.2, *UNIT, doc="reciprocal-altruism weight lambda (SC only)")
    horizon_s: float = _p(2.0, *POS, doc="prediction horizon T_h, s")
    av_yield_accel: float = _p(-2.0, *NEG, doc="AV acceleration under Yield, m/s^2")
    av_go_accel: float = _p(1.0, *NONNEG, doc="AV acceleration under Not Yield, m/s^2")
    hv_yield_accel: float = _p(-2.5, *NEG, doc="HV acceleration under Yield, m/s^2")
    hv_go_accel: float = _p(0.0, *NONNEG, doc="HV acceleration under Not Yield, m/s^2")
    d_safe: float = _p(3.5, *NONNEG, doc="extra distance beyond the conflict area for dt_saf, m")
    v_lead_floor: float = _p(0.1, *POS, doc="floor on the leader's speed in dt_rsk, m/s")
    visibility_at: str = _p(
        "predicted",
        _one_of("predicted", "current"),
        "one of predicted, current",
        doc="F per profile at predicted positions, or F at the present positions",
    )
    t_vis_s: float = _p(4.0, *POS, doc="look-ahead cap for predicted visibility, s")
    hv_safety_form: str = _p(
        "blend", _one_of("blend", "paper"), "one of blend, paper", doc="Eq. 11 form"
    )
    efficiency_form: str = _p(
        "intended",
        _one_of("intended", "paper"),
        "one of intended, paper",
        doc="Eqs. 9/12: the intended decreasing form, or as printed (constant)",
    )
    table1_form: str = _p(
        "corrected",
        _one_of("corrected", "paper"),
        "one of corrected, paper",
        doc="Table 1 cell (AV Yield, HV Not Yield): (U10) corrected, or (U11) as printed",
    )
    yield_cmd_min: float = _p(-0.5, *NEG, doc="weakest Yield command, m/s^2")
    yield_cmd_gain: float = _p(3.0, *POS, doc="Yield command -gain*(1-u_go)/2, m/s^2")
    go_cmd_gain: float = _p(1.5, *NONNEG, doc="Not Yield command gain*(1+u_go)/2, m/s^2")
    mixed_yield_threshold: float = _p(
        0.5, *UNIT, doc="with no pure NE the AV yields if P(yield) >= this"
    )


@dataclass(frozen=True)
class AVParams(_Section):
    """AV dynamics and lower-level controller (docs/model.md section 5)."""

    tau_s: float = _p(0.2, *POS, doc="first-order lag of the actual acceleration, s")
    accel_min: float = _p(-5.0, *NEG, doc="maximum braking, m/s^2")
    accel_max: float = _p(3.5, *POS, doc="maximum acceleration, m/s^2")
    commit_inside: bool = _p(
        True,
        *BOOL,
        doc="once inside the conflict area the AV does not brake (AEB still overrides)",
    )


@dataclass(frozen=True)
class AEBParams(_Section):
    """Automated emergency braking and the danger threshold (docs/model.md sections 7.2 and 9)."""

    horizon_s: float = _p(2.0, *POS, doc="AEB engages when min(t_AV, t_HV) <= this, s")
    tta_threshold_s: float = _p(
        0.83, *POS, doc="... and |t_AV - t_HV| < this; also the danger TTA threshold, s"
    )
    decel: float = _p(-5.0, *NEG, doc="AEB command, m/s^2")
    trigger: str = _reading(
        "predictive",
        ("predictive", "at_end"),
        doc="when AEB acts: predictive (constant-speed arrival times, from switch-on) or "
        "at_end (the TTA at the end of the interaction, then through the post-end time)",
    )


@dataclass(frozen=True)
class RSSParams(_Section):
    """RSS baseline (Table 2, docs/model.md section 6). Braking values are positive magnitudes."""

    rho_av: float = _p(0.5, *POS, doc="AV response time, s")
    rho_hv: float = _p(2.0, *POS, doc="HV response time, s")
    a_av: float = _p(3.5, *NONNEG, doc="AV max acceleration during rho, m/s^2")
    a_hv: float = _p(3.0, *NONNEG, doc="HV max acceleration during rho, m/s^2")
    b_av: float = _p(3.0, *POS, doc="AV minimum braking, m/s^2")
    b_hv: float = _p(4.43, *POS, doc="HV minimum braking, m/s^2")
    B_av: float = _p(5.0, *POS, doc="AV maximum braking, m/s^2")
    B_hv: float = _p(8.0, *POS, doc="HV maximum braking, m/s^2")
    priority: str = _p(
        "av", _one_of("av", "hv", "same"), "one of av, hv, same", doc="who has right of way"
    )
    tolerance_m: float = _p(1e-3, *NONNEG, doc="distance tolerance at the rule bounds, m")
    tolerance_s: float = _p(1e-3, *NONNEG, doc="time tolerance at the rule bounds, s")
    go_accel: float = _p(1.5, *NONNEG, doc="AV command when free to go, m/s^2")
    brake_accel: float = _p(-3.0, *NEG, doc="AV command when it must brake, m/s^2")
    response: str = _reading(
        "blame_time",
        ("blame_time", "per_step"),
        doc="proper response: blame_time (ad-rss, the rule at the last safe step) or "
        "per_step (brake at every Dangerous step)",
    )
    priority_rule: str = _reading(
        "fixed",
        ("fixed", "first_arrival"),
        doc="right of way: fixed (rss.priority) or first_arrival (the vehicle with the "
        "smaller constant-speed arrival time at each check; a tie keeps rss.priority)",
    )
    not_to_go: str = _reading(
        "brake",
        ("brake", "stop_and_wait"),
        doc="'Not to Go': brake (drive on once safe again) or stop_and_wait (an AV that came "
        "to rest while it had to brake waits until the truck has entered the conflict area)",
    )

    def _cross_check(self) -> None:
        if self.b_av > self.B_av:
            raise ParamError("b_av", f"<= B_av ({self.B_av})", self.b_av)
        if self.b_hv > self.B_hv:
            raise ParamError("b_hv", f"<= B_hv ({self.B_hv})", self.b_hv)
        if not self.B_av >= -self.brake_accel >= self.b_av:
            raise ParamError("brake_accel", "in [-B_av, -b_av]", self.brake_accel)


@dataclass(frozen=True)
class DriverParams(_Section):
    """The reactive truck-driver model (docs/model.md section 8). Ranges are per-subject draws."""

    k_v: float = _p(0.3, *POS, doc="speed-keeping gain, 1/s")
    accel_min: float = _p(-2.0, *NEG, doc="speed-keeping braking bound, m/s^2")
    accel_max: float = _p(1.2, *POS, doc="speed-keeping acceleration bound, m/s^2")
    delta_mean: float = _p(0.04, *FINITE, doc="mean relative overspeed of v_des", fit=(-0.10, 0.20))
    delta_sd: float = _p(
        0.08, *NONNEG, doc="between-subject sd of the relative overspeed", fit=(0.0, 0.20)
    )
    noise_sigma: float = _p(0.15, *NONNEG, doc="OU throttle-noise sd, m/s^2")
    noise_tau_s: float = _p(2.0, *POS, doc="OU throttle-noise time constant, s")
    perception_period_s: float = _p(0.1, *POS, doc="awareness draw period, s")
    tau_detect_s: tuple[float, float] = _p(
        (0.3, 1.0), *PAIR, doc="detection time range, s", fit=(0.1, 3.0)
    )
    rho_s: tuple[float, float] = _p((0.8, 2.0), *PAIR, doc="reaction time range, s")
    reevaluate_s: float = _p(0.5, *POS, doc="re-evaluation period after the first decision, s")
    comfortable_decel: float = _p(2.5, *POS, doc="comfortable-stop deceleration, m/s^2")
    seen_yield_accel: float = _p(
        -1.0, *NEG, doc="perceived AV acceleration at or below this reads as yielding"
    )
    perceived_lag_s: float = _p(0.5, *NONNEG, doc="lag of the perceived AV acceleration, s")
    g_crit_s: tuple[float, float] = _p(
        (1.0, 3.0), *PAIR, doc="critical gap range, s", fit=(0.5, 5.0)
    )
    g_0_s: tuple[float, float] = _p(
        (-1.5, 1.5), *PAIR, doc="assertiveness range, s", fit=(-3.0, 3.0)
    )
    stop_margin_m: float = _p(2.0, *NONNEG, doc="yielding stops this far before the area, m")
    yield_decel_max: float = _p(4.43, *POS, doc="strongest planned yielding braking, m/s^2")
    min_stop_distance_m: float = _p(0.5, *POS, doc="floor of the stopping distance, m")
    hard_decel: float = _p(8.0, *POS, doc="hard braking limit, m/s^2")
    a_run_mps2: tuple[float, float] = _p(
        (0.3, 0.9),
        *PAIR,
        doc="run-up acceleration range a_run (also the speed-keeping bound), m/s^2",
        fit=(0.05, 1.5),
    )
    b_yield_mps2: tuple[float, float] = _p(
        (0.0, 0.5),
        *PAIR,
        doc="comfortable yielding deceleration range b_yield, m/s^2",
        fit=(0.0, 3.0),
    )
    run_up_bound: bool = _p(
        True, *BOOL, doc="speed keeping accelerates at most min(accel_max, a_run)"
    )
    speeding_p: float = _p(
        0.0,
        *UNIT,
        doc="probability that one interaction of a slow block is driven over the limit",
        fit=(0.0, 0.4),
    )
    speeding_kmh: tuple[float, float] = _p(
        (10.0, 25.0), *PAIR, doc="range of the speeding interaction's excess over the limit, km/h"
    )
    speeding_limit_max_kmh: float = _p(
        30.0, *NONNEG, doc="speeding happens in blocks whose limit is at most this, km/h"
    )
    confirmations: int = _p(
        2,
        lambda x: isinstance(x, int) and not isinstance(x, bool) and x >= 1,
        "an integer >= 1",
        doc="evaluations in a row needed to change mind",
    )

    def _cross_check(self) -> None:
        if self.a_run_mps2[0] <= 0:
            raise ParamError("a_run_mps2", "a range of accelerations > 0", self.a_run_mps2)
        if self.b_yield_mps2[0] < 0:
            raise ParamError("b_yield_mps2", "a range of decelerations >= 0", self.b_yield_mps2)
        if self.speeding_kmh[0] < 0:
            raise ParamError("speeding_kmh", "a range of speeds >= 0 km/h", self.speeding_kmh)


@dataclass(frozen=True)
class StudyParams(_Section):
    """The study protocol of a synthetic study (docs/model.md section 7.1)."""

    approach: str = _p(
        "run_up",
        _one_of("run_up", "timed"),
        "one of run_up, timed",
        doc="run_up: the truck starts at rest run_up_m before its spawn point; "
        "timed: it spawns at its drawn speed",
    )
    run_up_m: float = _p(
        150.0, *POS, doc="run-up distance D_run before the spawn point, m", fit=(50.0, 300.0)
    )


@dataclass(frozen=True)
class PopulationParams(_Section):
    """Which driver population is in force, and the fit that produced it (docs/model.md
    section 8.1); the fit's fields are empty (nan, -1) when the population was not fitted."""

    name: str = _p("default", *STR, doc="population name (a population file sets it)")
    fit_target: str = _p("", *STR, doc="the Table 3 fitted to (paper, or a store)")
    fit_command: str = _p("", *STR, doc="the command that produced the fit")
    fit_seed: int = _p(-1, *INT, doc="the fit's base seed (-1: not fitted)")
    fit_replicates: int = _p(0, *INT, doc="replicate studies per evaluation")
    fit_evaluations: int = _p(0, *INT, doc="parameter sets evaluated")
    fit_deviance: float = _p(math.nan, *FLOAT_OR_NAN, doc="Poisson deviance on held-out seeds")
    fit_p_value: float = _p(math.nan, *FLOAT_OR_NAN, doc="parametric-bootstrap p-value")
    fit_heldout_seeds: str = _p("", *STR, doc="held-out seeds of the validation, comma-separated")
    fit_code_version: str = _p("", *STR, doc="scpipeline version of the fit")

    def __eq__(self, other: object) -> bool:
        # nan (not fitted) equals nan here, so that a tree read back from TOML equals itself.
        if not isinstance(other, PopulationParams):
            return NotImplemented
        return all(
            _same(getattr(self, f.name), getattr(other, f.name)) for f in dataclasses.fields(self)
        )

    def __hash__(self) -> int:
        return hash(tuple(str(getattr(self, f.name)) for f in dataclasses.fields(self)))


def _same(a: Any, b: Any) -> bool:
    both_nan = isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b)
    return bool(both_nan or a == b)


@dataclass(frozen=True)
class MetricsParams(_Section):
    """Outcome metrics and speed bins (docs/model.md section 9)."""

    full_stop_speed: float = _p(0.1, *NONNEG, doc="lagging speed below this is a full stop, m/s")
    full_stop_rule: str = _p(
        "courtesy",
        _one_of("courtesy", "any"),
        "one of courtesy, any",
        doc="full stop: courtesy = lagging vehicle stopped and AEB never engaged; any = stopped",
    )
    speed_bin_edges_kmh: tuple[float, ...] = _p(
        (10.0, 30.0, 40.0, 50.0, 70.0),
        lambda x: (
            isinstance(x, tuple | list)
            and len(x) == 5
            and all(_finite(v) for v in x)
            and all(a < b for a, b in itertools.pairwise(x))
        ),
        "five increasing edges (Low, LowMid, Mid, High)",
        doc="bin edges of the initial speed, km/h",
    )
    bins_open_ended: bool = _p(
        True,
        *BOOL,
        doc="speeds below the first edge count as Low, above the last as High",
    )


@dataclass(frozen=True)
class Params:
    """The whole parameter tree."""

    scenario: ScenarioParams = field(default_factory=ScenarioParams)
    cab: CabParams = field(default_factory=CabParams)
    visibility: VisibilityParams = field(default_factory=VisibilityParams)
    game: GameParams = field(default_factory=GameParams)
    av: AVParams = field(default_factory=AVParams)
    aeb: AEBParams = field(default_factory=AEBParams)
    rss: RSSParams = field(default_factory=RSSParams)
    driver: DriverParams = field(default_factory=DriverParams)
    metrics: MetricsParams = field(default_factory=MetricsParams)
    study: StudyParams = field(default_factory=StudyParams)
    population: PopulationParams = field(default_factory=PopulationParams)


# TOML keys that differ from Python attribute names.
_ALIASES = {"lambda": "lambda_"}
_REVERSE_ALIASES = {v: k for k, v in _ALIASES.items()}


def to_dict(params: Params) -> dict[str, dict[str, Any]]:
    """The tree as nested plain values (tuples become lists), keyed as in TOML."""
    out: dict[str, dict[str, Any]] = {}
    for sec in dataclasses.fields(params):
        section = getattr(params, sec.name)
        values: dict[str, Any] = {}
        for f in dataclasses.fields(section):
            v = getattr(section, f.name)
            values[_REVERSE_ALIASES.get(f.name, f.name)] = list(v) if isinstance(v, tuple) else v
        out[sec.name] = values
    return out


def field_docs() -> dict[str, dict[str, str]]:
    """Per section and key, the field's documentation and rule (for `params show`)."""
    out: dict[str, dict[str, str]] = {}
    for sec in dataclasses.fields(Params):
        cls = sec.default_factory
        out[sec.name] = {
            _REVERSE_ALIASES.get(f.name, f.name): f"{f.metadata.get('doc', '')}".strip()
            for f in dataclasses.fields(cls)  # type: ignore[arg-type]
        }
    return out


def fit_bounds() -> dict[str, tuple[float, float]]:
    """The population fit's free parameters (docs/model.md section 8.1) and their bounds:
    dotted name -> ``(low, high)``, of the value, or of both ends of a range parameter."""
    out: dict[str, tuple[float, float]] = {}
    for sec in dataclasses.fields(Params):
        for f in dataclasses.fields(sec.default_factory):  # type: ignore[arg-type]
            bounds = f.metadata.get("fit")
            if bounds is not None:
                out[f"{sec.name}.{_REVERSE_ALIASES.get(f.name, f.name)}"] = bounds
    return out


def fit_choices() -> dict[str, tuple[str, ...]]:
    """The readings the population fit chooses among (docs/model.md section 11): dotted
    name -> the allowed values, the default first."""
    out: dict[str, tuple[str, ...]] = {}
    for sec in dataclasses.fields(Params):
        for f in dataclasses.fields(sec.default_factory):  # type: ignore[arg-type]
            choices = f.metadata.get("choices")
            if choices is not None:
                name = f"{sec.name}.{_REVERSE_ALIASES.get(f.name, f.name)}"
                default = str(f.default)
                out[name] = (default, *(c for c in choices if c != default))
    return out


def _coerce(section: str, key: str, default: Any, value: Any) -> Any:
    """Accept ints for floats (TOML writes 2 for 2.0); refuse anything else of the wrong kind."""
    if isinstance(default, bool):
        return value
    if isinstance(default, float) and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    if isinstance(default, tuple) and isinstance(value, list):
        return tuple(
            float(v) if isinstance(v, int) and not isinstance(v, bool) else v for v in value
        )
    return value


def from_dict(data: Mapping[str, Any], base: Params | None = None) -> Params:
    """Build a validated tree from a partial nested mapping over ``base`` (the defaults).

    Unknown sections or keys and invalid values raise :class:`ParamError` with the dotted
    field name.
    """
    base = base or Params()
    sections = {f.name: f for f in dataclasses.fields(Params)}
    new_sections: dict[str, Any] = {}
    for sec_name, values in data.items():
        if sec_name not in sections:
            raise ParamError(sec_name, f"a known section ({', '.join(sections)})", "?")
        if not isinstance(values, Mapping):
            raise ParamError(sec_name, "a table of key = value", values)
        current = getattr(base, sec_name)
        known = {f.name: f for f in dataclasses.fields(current)}
        changes: dict[str, Any] = {}
        for key, value in values.items():
            attr = _ALIASES.get(key, key)
            if attr not in known:
                names = ", ".join(_REVERSE_ALIASES.get(n, n) for n in known)
                raise ParamError(
                    f"{sec_name}.{key}", f"a known key of [{sec_name}] ({names})", value
                )
            changes[attr] = _coerce(sec_name, key, getattr(current, attr), value)
        try:
            new_sections[sec_name] = dataclasses.replace(current, **changes)
        except ParamError as err:
            key = _REVERSE_ALIASES.get(err.field, err.field)
            raise ParamError(f"{sec_name}.{key}", err.rule, err.value) from None
    return dataclasses.replace(base, **new_sections)


def replace(params: Params, dotted: Mapping[str, Any]) -> Params:
    """Override fields by dotted name, e.g. ``{"visibility.p_min": 0.5}``."""
    nested: dict[str, dict[str, Any]] = {}
    for name, value in dotted.items():
        if "." not in name:
            raise ParamError(name, "a dotted name section.key", value)
        sec, key = name.split(".", 1)
        nested.setdefault(sec, {})[key] = value
    return from_dict(nested, base=params)
