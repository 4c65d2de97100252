"""The response model: how a subject rates one interaction on the paper's 8 items (0-10).

The ratings come only from what the truck driver experienced in the interaction (the columns
of the simulator's experience table), never from the algorithm's name: a rating difference
between algorithms must be earned by a difference in behaviour.

Experience components (:func:`experience_components`), one value per interaction
-------------------------------------------------------------------------------
=========  ================================================================================
``threat``  ``close_call + 1.0 * danger + 1.5 * collision`` (0 to 3.5). ``close_call`` is the
           larger of ``exp(-TTA / 1.5 s)`` (valid TTA >= 0; a full stop, TTA = -1, gives 0) and
           ``exp(-PET / 2.0 s)`` (finite PET >= 0; PET < 0 gives 1, PET = inf gives 0); 0 if
           neither is valid.
``brake``   the truck's own hard braking, ``clip((hv_peak_decel - 2.0) / 4.0, 0, 1.5)``:
           nothing up to a comfortable 2 m/s^2, 1 at 6 m/s^2.
``av_brake`` the AV braking hard in front of the driver, ``clip((av_peak_decel - 1.5) / 3.5,
           0, 1.5)`` (AEB's 5 m/s^2 gives 1).
``switches`` the AV changing its mind, ``1 - exp(-decision_switches / 2)``.
``surprise`` a late-seen AV, ``exp(-late_seen_s / 2.0 s)`` (late_seen clipped at 0); 1 if the
           driver never became aware of the AV (``late_seen_s`` NaN).
``stopped``  the truck had to come to a full stop for the AV (``full_stop`` and leader "av").
``courtesy`` ``1.0 * av_yielded + 0.5 * (full_stop and leader "hv")``: the AV let the truck go
           first, more so when it stopped for it.
=========  ================================================================================

``failed`` (the truck overspeeding) is not an input: the subject rates the interaction anyway.

Item scores
-----------
For item ``i`` of subject ``s`` in interaction ``j``::

    score = BASE[i] + sensitivity[s] * sum_k LOADINGS[i, k] * x[j, k]
            + SIGN[i] * (b[s] + mood[j]) + eps[i, j]

rounded to the nearest integer and clipped to 0-10. ``sum_k LOADINGS[i, k] x[j, k]`` is the
item's latent comfort score of the interaction; ``SIGN`` is +1 for the positively keyed items
and -1 for ``worried`` and ``confused`` (whose loadings point the other way too), so a good
mood raises "safe" and lowers "worried". ``sensitivity`` comes from the subject
(:mod:`scpipeline.synth.population`): Group A traits react more strongly.

Loadings, score points per unit of a component (:data:`LOADINGS`), and the neutral base:

===========  =====  ======  =====  ========  ========  ========  =======  ========
item         base   threat  brake  av_brake  switches  surprise  stopped  courtesy
===========  =====  ======  =====  ========  ========  ========  =======  ========
safe          7.5   -2.0    -0.8   -0.4      -0.6      -1.0       0.0     +0.6
comfortable   7.0   -1.2    -1.5   -0.5      -0.6      -0.6      -0.3     +0.5
worried       2.5   +2.2    +0.8   +0.6      +0.6      +1.2       0.0     -0.5
satisfied     7.0   -1.2    -0.6   -0.3      -1.0      -0.4      -0.8     +1.0
relaxed       6.5   -1.2    -0.8   -0.4      -0.8      -0.8      -0.2     +0.5
confused      2.0   +0.5    +0.3   +0.6      +2.5      +1.0      +0.3     -0.5
calm          7.0   -1.3    -0.8   -0.4      -0.6      -1.0      -0.2     +0.4
happy         6.5   -1.0    -0.5   -0.3      -0.8      -0.4      -0.6     +0.9
===========  =====  ======  =====  ========  ========  ========  =======  ========

Random parts: subject intercept ``b[s] ~ N(0, 0.7) - 0.5 * (sensitivity[s] - 1)`` (sensitive
subjects rate a little worse overall, as the paper's Group A did), a mood of the interaction
shared by its 8 items ``mood[j] ~ N(0, 0.5)`` (items correlate), item noise
``eps ~ N(0, 0.8)``. Draw order: intercepts for the subjects in sorted id order, then the
moods, then the item noise, so the same generator state gives the same ratings.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import pandas as pd

from scpipeline.contract import questionnaire
from scpipeline.synth.population import Subject

__all__ = [
    "BASE",
    "COMPONENTS",
    "EXPERIENCE_COLUMNS",
    "LOADINGS",
    "experience_components",
    "rate_interactions",
]

COMPONENTS: tuple[str, ...] = (
    "threat",
    "brake",
    "av_brake",
    "switches",
    "surprise",
    "stopped",
    "courtesy",
)
EXPERIENCE_COLUMNS: tuple[str, ...] = (
    "subject_id",
    "episode_id",
    "algorithm",
    "speed_limit_kmh",
    "failed",
    "danger",
    "collision",
    "full_stop",
    "leader",
    "tta_s",
    "pet_s",
    "av_peak_decel_mps2",
    "hv_peak_decel_mps2",
    "decision_switches",
    "min_visibility",
    "late_seen_s",
    "av_yielded",
)
_USED_COLUMNS: tuple[str, ...] = (
    "subject_id",
    "episode_id",
    "danger",
    "collision",
    "full_stop",
    "leader",
    "tta_s",
    "pet_s",
    "av_peak_decel_mps2",
    "hv_peak_decel_mps2",
    "decision_switches",
    "late_seen_s",
    "av_yielded",
)

BASE: np.ndarray = np.array([7.5, 7.0, 2.5, 7.0, 6.5, 2.0, 7.0, 6.5])
# rows: questionnaire.ITEMS; columns: COMPONENTS
LOADINGS: np.ndarray = np.array(
    [
        [-2.0, -0.8, -0.4, -0.6, -1.0, 0.0, 0.6],  # safe
        [-1.2, -1.5, -0.5, -0.6, -0.6, -0.3, 0.5],  # comfortable
        [2.2, 0.8, 0.6, 0.6, 1.2, 0.0, -0.5],  # worried
        [-1.2, -0.6, -0.3, -1.0, -0.4, -0.8, 1.0],  # satisfied
        [-1.2, -0.8, -0.4, -0.8, -0.8, -0.2, 0.5],  # relaxed
        [0.5, 0.3, 0.6, 2.5, 1.0, 0.3, -0.5],  # confused
        [-1.3, -0.8, -0.4, -0.6, -1.0, -0.2, 0.4],  # calm
        [-1.0, -0.5, -0.3, -0.8, -0.4, -0.6, 0.9],  # happy
    ]
)
SIGN: np.ndarray = np.array(
    [-1.0 if item in questionnaire.NEGATIVE_ITEMS else 1.0 for item in questionnaire.ITEMS]
)

_TTA_SCALE_S = 1.5
_PET_SCALE_S = 2.0
_DANGER_WEIGHT = 1.0
_COLLISION_WEIGHT = 1.5
_HV_BRAKE_FREE = 2.0
_HV_BRAKE_SPAN = 4.0
_AV_BRAKE_FREE = 1.5
_AV_BRAKE_SPAN = 3.5
_BRAKE_CAP = 1.5
_SWITCH_SCALE = 2.0
_SURPRISE_SCALE_S = 2.0
_FULL_STOP_COURTESY = 0.5

_INTERCEPT_SD = 0.7
_INTERCEPT_SENSITIVITY_SHIFT = -0.5
_MOOD_SD = 0.5
_ITEM_NOISE_SD = 0.8


def _bool_column(df: pd.DataFrame, column: str) -> np.ndarray:
    series = df[column]
    if series.isna().any():
        raise ValueError(f"experience column {column!r} has missing values")
    return series.astype(bool).to_numpy(dtype=bool)


def _float_column(df: pd.DataFrame, column: str) -> np.ndarray:
    return pd.to_numeric(df[column], errors="raise").astype(float).to_numpy(dtype=float)


def _check_columns(experience: pd.DataFrame) -> None:
    missing = [c for c in _USED_COLUMNS if c not in experience.columns]
    if missing:
        raise ValueError(f"experience table lacks columns: {', '.join(missing)}")


def experience_components(experience: pd.DataFrame) -> pd.DataFrame:
    """The experience components of each interaction (module docstring), one row per row.

    Columns :data:`COMPONENTS`, index as ``experience``.
    """
    _check_columns(experience)
    danger = _bool_column(experience, "danger")
    collision = _bool_column(experience, "collision")
    full_stop = _bool_column(experience, "full_stop")
    yielded = _bool_column(experience, "av_yielded")
    leader = experience["leader"].astype("str").str.lower().to_numpy()
    tta = _float_column(experience, "tta_s")
    pet = _float_column(experience, "pet_s")
    av_decel = np.abs(np.nan_to_num(_float_column(experience, "av_peak_decel_mps2"), nan=0.0))
    hv_decel = np.abs(np.nan_to_num(_float_column(experience, "hv_peak_decel_mps2"), nan=0.0))
    switches = np.nan_to_num(_float_column(experience, "decision_switches"), nan=0.0)
    late_seen = _float_column(experience, "late_seen_s")

    with np.errstate(over="ignore", invalid="ignore"):
        tta_ok = np.isfinite(tta) & (tta >= 0.0)
        risk_tta = np.where(tta_ok, np.exp(-np.where(tta_ok, tta, 0.0) / _TTA_SCALE_S), 0.0)
        pet_finite = np.isfinite(pet)
        risk_pet = np.where(
            pet_finite,
            np.where(
                pet < 0.0, 1.0, np.exp(-np.where(pet_finite, np.abs(pet), 0.0) / _PET_SCALE_S)
            ),
            0.0,  # inf (lagger never entered) and NaN (invalid) give no close call
        )
    close_call = np.maximum(risk_tta, risk_pet)
    threat = close_call + _DANGER_WEIGHT * danger + _COLLISION_WEIGHT * collision
    brake = np.clip((hv_decel - _HV_BRAKE_FREE) / _HV_BRAKE_SPAN, 0.0, _BRAKE_CAP)
    av_brake = np.clip((av_decel - _AV_BRAKE_FREE) / _AV_BRAKE_SPAN, 0.0, _BRAKE_CAP)
    switch_c = 1.0 - np.exp(-np.maximum(switches, 0.0) / _SWITCH_SCALE)
    aware = np.isfinite(late_seen)
    surprise = np.where(
        aware,
        np.exp(-np.maximum(np.where(aware, late_seen, 0.0), 0.0) / _SURPRISE_SCALE_S),
        1.0,
    )
    stopped = (full_stop & (leader == "av")).astype(float)
    courtesy = yielded.astype(float) + _FULL_STOP_COURTESY * (full_stop & (leader == "hv"))
    return pd.DataFrame(
        {
            "threat": threat,
            "brake": brake,
            "av_brake": av_brake,
            "switches": switch_c,
            "surprise": surprise,
            "stopped": stopped,
            "courtesy": courtesy,
        },
        index=experience.index,
    )


def rate_interactions(
    experience: pd.DataFrame, subjects: Mapping[str, Subject], rng: np.random.Generator
) -> pd.DataFrame:
    """Each subject's 8 ratings of each interaction (model: module docstring).

    ``experience``: one row per interaction with at least the columns the model uses (see
    :data:`EXPERIENCE_COLUMNS`; ``algorithm`` and ``speed_limit_kmh`` are ignored on
    purpose). ``subjects``: subject id -> :class:`Subject`. Returns columns subject_id,
    episode_id and the questionnaire's items (int64, 0-10), rows in the order of
    ``experience``.
    Raises ``ValueError`` for missing columns, missing flags or unknown subjects.
    """
    _check_columns(experience)
    subject_ids = experience["subject_id"].astype("str").to_numpy()
    unknown = sorted(set(subject_ids) - set(subjects))
    if unknown:
        raise ValueError(f"subjects not in the population: {', '.join(unknown)}")
    x = experience_components(experience).to_numpy(dtype=float)
    n = len(experience)

    order = sorted(set(subject_ids))
    sens_of = {sid: subjects[sid].sensitivity for sid in order}
    intercept_noise = rng.normal(0.0, _INTERCEPT_SD, len(order))
    intercept_of = {
        sid: float(intercept_noise[k]) + _INTERCEPT_SENSITIVITY_SHIFT * (sens_of[sid] - 1.0)
        for k, sid in enumerate(order)
    }
    mood = rng.normal(0.0, _MOOD_SD, n)
    eps = rng.normal(0.0, _ITEM_NOISE_SD, (n, len(questionnaire.ITEMS)))

    sens = np.array([sens_of[sid] for sid in subject_ids], dtype=float)
    intercept = np.array([intercept_of[sid] for sid in subject_ids], dtype=float)
    comfort = x @ LOADINGS.T  # (n, items): the latent comfort score per item
    raw = (
        BASE[None, :] + sens[:, None] * comfort + SIGN[None, :] * (intercept + mood)[:, None] + eps
    )
    scores = np.clip(np.rint(raw), 0, 10).astype(np.int64)

    out = pd.DataFrame(
        {
            "subject_id": pd.array(subject_ids, dtype="str"),
            "episode_id": pd.array(experience["episode_id"].astype("str").to_numpy(), dtype="str"),
        }
    )
    for k, item in enumerate(questionnaire.ITEMS):
        out[item] = scores[:, k]
    return out
