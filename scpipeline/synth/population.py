"""A synthetic subject population: the truck drivers of the study and their self-assessments.

The paper (Sec. "Participants and experiment design") recruited 24 subjects aged 21-28, 22 men
and 2 women; before driving each filled a driver self-ability and a driving-style assessment.
Subjects who later gave clearly worse ratings had one or more of: poor driving ability,
aggressive style, anger-prone, careless; 12 of 24 were named Group A ("sensitive"), the rest
Group B. This module draws such a population: latent traits, the per-subject parameters of
the reactive truck-driver model (docs/model.md section 8) and the noisy questionnaire scores that
``subjects.csv`` holds.

Latent traits (:func:`draw_population`)
---------------------------------------
Nine latent standard normals ``z`` per subject are drawn with the correlation matrix
:data:`LATENT_CORRELATION` (a Gaussian copula); each is mapped to its marginal through
``u = Phi(z)``:

=====================  ==============================  ==========================================
field                  marginal                        correlations of note
=====================  ==============================  ==========================================
driving_skill          Beta(4, 3), mean 0.57           -0.4 carelessness, -0.4 tau, -0.3 rho
aggressiveness         Beta(2, 4), mean 0.33           +0.5 anger, +0.5 overspeed, -0.6 g_0
anger_proneness        Beta(2, 4), mean 0.33           +0.5 aggressiveness, +0.3 overspeed
carelessness           Beta(2, 5), mean 0.29           -0.4 skill, +0.4 tau, +0.3 rho
overspeed_tendency     Normal(delta_mean, delta_sd)    +0.5 aggressiveness, -0.3 g_0
tau_detect_s           lo + (hi - lo) * Beta(2, 2)     slower noticing for careless/unskilled
rho_s                  lo + (hi - lo) * Beta(2, 2)     slower reactions for careless/unskilled
g_crit_s               lo + (hi - lo) * Beta(2, 2)     -0.4 aggressiveness (smaller gaps suffice)
g_0_s                  lo + (hi - lo) * Beta(2, 2)     -0.6 aggressiveness, -0.3 anger/overspeed
=====================  ==============================  ==========================================

``overspeed_tendency`` *is* the relative overspeed ``delta`` of docs/model.md section 8
(``v_des = limit * (1 + delta)``): its marginal stays exactly ``N(0.04, 0.08)`` and the
"shift by tendency" comes from the copula, so aggressive, anger-prone drivers tend to drive
faster. The ranges ``[lo, hi]`` come from :class:`DriverRanges` (defaults: docs/model.md section 8,
``tau_detect in [0.3, 1.0] s``, ``rho in [0.8, 2.0] s``, ``g_crit in [1.0, 3.0] s``,
``g_0 in [-1.5, 1.5] s``); the scaled Beta(2, 2) keeps every draw inside its range without
clipping. ``g_0 < 0`` is an assertive driver (goes even when slightly behind).

``sensitivity`` (how strongly a subject's ratings react to what happens, used by
:mod:`scpipeline.synth.ratings`) is a soft OR of the four Group A traits:
``s_k = sigmoid((x_k - c_k) / 0.05)`` for ``x = (1 - skill, aggressiveness, anger,
carelessness)`` with centres ``c = (0.60, 0.55, 0.55, 0.55)`` (:data:`SENSITIVE_CENTRES`), then
``a = 1 - prod(1 - s_k)`` and ``sensitivity = (0.7 + 0.9 a) * exp(N(0, 0.1))``: about 0.7 for a
"normal" driver and about 1.6 for one with any sensitive trait.

Demographics: age uniform on the integers 21-28; female with probability 2/24 (drawn, so a
population may have 0-5 women); licence obtained at ``18 + Poisson(1.0)`` (capped at the age),
``years_licensed = age - licence age``.

Self-assessments (:func:`subjects_frame`)
-----------------------------------------
Integer scores 0-10, ``round(10 * trait + bias + N(0, 1.0))`` clipped to 0-10, for
``driving_ability`` (trait ``driving_skill``, bias +0.5: drivers overrate their own skill),
``aggressive_style`` (``aggressiveness``), ``anger_proneness`` and ``careless_driving``
(``carelessness``), bias 0.

Groups (:func:`scpipeline.contract.questionnaire.derive_group`)
---------------------------------------------------------------
Group A if ``driving_ability <= 4`` or ``aggressive_style >= 6`` or ``anger_proneness >= 6``
or ``careless_driving >= 6`` (``GroupThresholds``): below / above the scale midpoint,
else B. With the distributions above about 45 % of subjects are A (mean 10.8 of 24, sd 2.4,
over 200 seeds; the paper had 12), but the count is drawn, not forced. The centres of the
``sensitivity`` soft OR are the trait levels whose expected report sits on these cut-offs
(aggressiveness 0.55 is reported as 5.5 on average, the cut-off between 5 and 6; skill
0.40 as 4.5, between 4 and 5), so Group A subjects are, on average, the ones whose
ratings react more strongly.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import pandas as pd
from scipy import special

from scpipeline.core import params as core_params

__all__ = [
    "LATENT_CORRELATION",
    "LATENT_NAMES",
    "SENSITIVE_CENTRES",
    "DriverRanges",
    "Subject",
    "draw_block_traits",
    "draw_population",
    "subjects_frame",
]

LATENT_NAMES: tuple[str, ...] = (
    "driving_skill",
    "aggressiveness",
    "anger_proneness",
    "carelessness",
    "overspeed_tendency",
    "tau_detect_s",
    "rho_s",
    "g_crit_s",
    "g_0_s",
)

# Rows and columns in the order of LATENT_NAMES. Positive definite (checked at import).
LATENT_CORRELATION: np.ndarray = np.array(
    [
        # skill  aggr  anger  care  over   tau    rho   gcrit   g0
        [1.00, -0.10, -0.20, -0.40, 0.00, -0.40, -0.30, 0.00, 0.00],  # skill
        [-0.10, 1.00, 0.50, 0.20, 0.50, 0.00, -0.10, -0.40, -0.60],  # aggressiveness
        [-0.20, 0.50, 1.00, 0.20, 0.30, 0.00, 0.00, -0.20, -0.30],  # anger
        [-0.40, 0.20, 0.20, 1.00, 0.20, 0.40, 0.30, -0.10, -0.10],  # carelessness
        [0.00, 0.50, 0.30, 0.20, 1.00, 0.00, 0.00, -0.20, -0.30],  # overspeed
        [-0.40, 0.00, 0.00, 0.40, 0.00, 1.00, 0.20, 0.00, 0.00],  # tau_detect
        [-0.30, -0.10, 0.00, 0.30, 0.00, 0.20, 1.00, 0.00, 0.00],  # rho
        [0.00, -0.40, -0.20, -0.10, -0.20, 0.00, 0.00, 1.00, 0.30],  # g_crit
        [0.00, -0.60, -0.30, -0.10, -0.30, 0.00, 0.00, 0.30, 1.00],  # g_0
    ]
)
_CHOLESKY = np.linalg.cholesky(LATENT_CORRELATION)  # raises at import if not PD

# Beta(a, b) marginals of the 0-1 traits.
_TRAIT_BETA: dict[str, tuple[float, float]] = {
    "driving_skill": (4.0, 3.0),
    "aggressiveness": (2.0, 4.0),
    "anger_proneness": (2.0, 4.0),
    "carelessness": (2.0, 5.0),
}
_PARAM_BETA = (2.0, 2.0)  # shape of the driver-model parameters inside their ranges

# Centres of the soft OR behind `sensitivity`, in trait units, for
# (1 - driving_skill, aggressiveness, anger_proneness, carelessness).
SENSITIVE_CENTRES: tuple[float, float, float, float] = (0.60, 0.55, 0.55, 0.55)
_SENSITIVE_WIDTH = 0.05
_SENSITIVITY_BASE = 0.7
_SENSITIVITY_GAIN = 0.9
_SENSITIVITY_NOISE_SD = 0.1

_AGE_RANGE = (21, 28)
_P_FEMALE = 2.0 / 24.0
_LICENCE_AGE = 18
_LICENCE_DELAY_MEAN = 1.0

# questionnaire column -> (trait, bias in score points)
_REPORTS: dict[str, tuple[str, float]] = {
    "driving_ability": ("driving_skill", 0.5),
    "aggressive_style": ("aggressiveness", 0.0),
    "anger_proneness": ("anger_proneness", 0.0),
    "careless_driving": ("carelessness", 0.0),
}
_REPORT_NOISE_SD = 1.0


@dataclass(frozen=True)
class DriverRanges:
    """Between-subject ranges of the truck-driver model (docs/model.md section 8).

    ``delta_mean`` / ``delta_sd``: relative overspeed of ``v_des``; the pairs are
    ``(low, high)`` ranges in seconds.
    """

    delta_mean: float = 0.04
    delta_sd: float = 0.08
    tau_detect_s: tuple[float, float] = (0.3, 1.0)
    rho_s: tuple[float, float] = (0.8, 2.0)
    g_crit_s: tuple[float, float] = (1.0, 3.0)
    g_0_s: tuple[float, float] = (-1.5, 1.5)
    a_run_mps2: tuple[float, float] = (0.3, 0.9)
    b_yield_mps2: tuple[float, float] = (0.0, 0.5)

    def __post_init__(self) -> None:
        if not (math.isfinite(self.delta_mean) and math.isfinite(self.delta_sd)):
            raise ValueError("delta_mean and delta_sd must be finite")
        if self.delta_sd < 0:
            raise ValueError(f"delta_sd must be >= 0, got {self.delta_sd}")
        for name in ("tau_detect_s", "rho_s", "g_crit_s", "g_0_s", "a_run_mps2", "b_yield_mps2"):
            lo, hi = getattr(self, name)
            if not (math.isfinite(lo) and math.isfinite(hi) and lo <= hi):
                raise ValueError(f"{name} must be a finite (low, high) with low <= high")

    @classmethod
    def from_params(cls, driver: core_params.DriverParams) -> DriverRanges:
        """The ranges held by the parameter tree's ``driver`` section."""
        return cls(
            delta_mean=driver.delta_mean,
            delta_sd=driver.delta_sd,
            tau_detect_s=(float(driver.tau_detect_s[0]), float(driver.tau_detect_s[1])),
            rho_s=(float(driver.rho_s[0]), float(driver.rho_s[1])),
            g_crit_s=(float(driver.g_crit_s[0]), float(driver.g_crit_s[1])),
            g_0_s=(float(driver.g_0_s[0]), float(driver.g_0_s[1])),
            a_run_mps2=(float(driver.a_run_mps2[0]), float(driver.a_run_mps2[1])),
            b_yield_mps2=(float(driver.b_yield_mps2[0]), float(driver.b_yield_mps2[1])),
        )


@dataclass(frozen=True)
class Subject:
    """One simulated truck driver: demographics, latent traits and driver-model parameters.

    Traits in [0, 1] (higher = more of it); ``overspeed_tendency`` is the relative overspeed
    ``delta`` (``v_des = limit * (1 + delta)``); times in seconds; ``g_0_s < 0`` means
    assertive; ``sensitivity`` multiplies the experience effects on the ratings.
    """

    subject_id: str
    age: int
    sex: str  # "M" or "F"
    years_licensed: int
    driving_skill: float
    aggressiveness: float
    anger_proneness: float
    carelessness: float
    overspeed_tendency: float
    tau_detect_s: float
    rho_s: float
    g_crit_s: float
    g_0_s: float
    sensitivity: float


def _subject_ids(n: int) -> list[str]:
    width = max(2, len(str(n)))
    return [f"S{i:0{width}d}" for i in range(1, n + 1)]


def _sigmoid(x: np.ndarray) -> np.ndarray:
    return np.asarray(special.expit(x), dtype=float)


def draw_population(
    rng: np.random.Generator, n_subjects: int = 24, driver: DriverRanges | None = None
) -> list[Subject]:
    """Draw ``n_subjects`` subjects ``S01``, ``S02``, ... (distributions: module docstring).

    All randomness comes from ``rng``; the same generator state gives the same population.
    """
    if isinstance(n_subjects, bool) or not isinstance(n_subjects, int) or n_subjects < 1:
        raise ValueError(f"n_subjects must be an integer >= 1, got {n_subjects!r}")
    ranges = driver if driver is not None else DriverRanges()
    n = n_subjects

    z = rng.standard_normal((n, len(LATENT_NAMES))) @ _CHOLESKY.T
    u = np.asarray(special.ndtr(z), dtype=float)
    col = {name: i for i, name in enumerate(LATENT_NAMES)}

    values: dict[str, np.ndarray] = {}
    for name, (a, b) in _TRAIT_BETA.items():
        values[name] = np.asarray(special.betaincinv(a, b, u[:, col[name]]), dtype=float)
    values["overspeed_tendency"] = (
        ranges.delta_mean + ranges.delta_sd * z[:, col["overspeed_tendency"]]
    )
    for name in ("tau_detect_s", "rho_s", "g_crit_s", "g_0_s"):
        lo, hi = getattr(ranges, name)
        unit = np.asarray(special.betaincinv(*_PARAM_BETA, u[:, col[name]]), dtype=float)
        values[name] = np.clip(lo + (hi - lo) * unit, lo, hi)

    x = np.stack(
        [
            1.0 - values["driving_skill"],
            values["aggressiveness"],
            values["anger_proneness"],
            values["carelessness"],
        ],
        axis=1,
    )
    s = _sigmoid((x - np.asarray(SENSITIVE_CENTRES)) / _SENSITIVE_WIDTH)
    any_sensitive = 1.0 - np.prod(1.0 - s, axis=1)
    sensitivity = (_SENSITIVITY_BASE + _SENSITIVITY_GAIN * any_sensitive) * np.exp(
        rng.normal(0.0, _SENSITIVITY_NOISE_SD, n)
    )

    ages = rng.integers(_AGE_RANGE[0], _AGE_RANGE[1] + 1, n)
    female = rng.random(n) < _P_FEMALE
    licence_age = np.minimum(_LICENCE_AGE + rng.poisson(_LICENCE_DELAY_MEAN, n), ages)
    years = ages - licence_age

    out: list[Subject] = []
    for i, sid in enumerate(_subject_ids(n)):
        out.append(
            Subject(
                subject_id=sid,
                age=int(ages[i]),
                sex="F" if female[i] else "M",
                years_licensed=int(years[i]),
                driving_skill=float(values["driving_skill"][i]),
                aggressiveness=float(values["aggressiveness"][i]),
                anger_proneness=float(values["anger_proneness"][i]),
                carelessness=float(values["carelessness"][i]),
                overspeed_tendency=float(values["overspeed_tendency"][i]),
                tau_detect_s=float(values["tau_detect_s"][i]),
                rho_s=float(values["rho_s"][i]),
                g_crit_s=float(values["g_crit_s"][i]),
                g_0_s=float(values["g_0_s"][i]),
                sensitivity=float(sensitivity[i]),
            )
        )
    return out


def draw_block_traits(
    rng: np.random.Generator, n_subjects: int, n_blocks: int, driver: DriverRanges
) -> tuple[np.ndarray, np.ndarray]:
    """The run-up acceleration ``a_run`` and the comfortable yielding deceleration
    ``b_yield`` (m/s^2) of every subject in every block, ``(n_subjects, n_blocks)`` each,
    uniform in their ranges (docs/model.md section 8). A generator of its own (not the one
    of :func:`draw_population`), so that adding these draws changed no other draw."""
    u = rng.random((2, n_subjects, n_blocks))
    (a_lo, a_hi), (b_lo, b_hi) = driver.a_run_mps2, driver.b_yield_mps2
    return a_lo + (a_hi - a_lo) * u[0], b_lo + (b_hi - b_lo) * u[1]


def subjects_frame(subjects: Sequence[Subject], rng: np.random.Generator) -> pd.DataFrame:
    """The self-assessment table (``subjects.csv``): one row per subject.

    Columns: subject_id, age, sex, years_licensed, driving_ability, aggressive_style,
    anger_proneness, careless_driving (integer scores 0-10, noisy reports of the traits; see
    the module docstring). No group column: that is derived by the contract's
    ``derive_group``.
    """
    n = len(subjects)
    data: dict[str, object] = {
        "subject_id": pd.array([s.subject_id for s in subjects], dtype="str"),
        "age": pd.array([s.age for s in subjects], dtype="Int64"),
        "sex": pd.array([s.sex for s in subjects], dtype="str"),
        "years_licensed": pd.array([s.years_licensed for s in subjects], dtype="Int64"),
    }
    for column, (trait, bias) in _REPORTS.items():
        true = np.array([getattr(s, trait) for s in subjects], dtype=float)
        noisy = 10.0 * true + bias + rng.normal(0.0, _REPORT_NOISE_SD, n)
        data[column] = np.clip(np.rint(noisy), 0, 10).astype(np.int64)
    return pd.DataFrame(data)
