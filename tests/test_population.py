"""The synthetic population (traits, self-assessments, groups) and the rating response model."""

from __future__ import annotations

import dataclasses

import numpy as np
import pandas as pd
import pytest

from scpipeline.contract import questionnaire
from scpipeline.core import params
from scpipeline.synth import population as pop
from scpipeline.synth import ratings as rt

# ----------------------------------------------------------------------------- population


def _many(n_seeds: int = 40, n: int = 24) -> list[pop.Subject]:
    out: list[pop.Subject] = []
    for seed in range(n_seeds):
        out.extend(pop.draw_population(np.random.default_rng(seed), n))
    return out


def _col(subjects: list[pop.Subject], name: str) -> np.ndarray:
    return np.array([getattr(s, name) for s in subjects], dtype=float)


def test_population_is_deterministic_per_generator_state() -> None:
    a = pop.draw_population(np.random.default_rng(7))
    b = pop.draw_population(np.random.default_rng(7))
    c = pop.draw_population(np.random.default_rng(8))
    assert a == b
    assert a != c
    fa = pop.subjects_frame(a, np.random.default_rng(1))
    fb = pop.subjects_frame(b, np.random.default_rng(1))
    pd.testing.assert_frame_equal(fa, fb)


def test_subject_ids_and_demographics() -> None:
    subjects = pop.draw_population(np.random.default_rng(0))
    assert [s.subject_id for s in subjects] == [f"S{i:02d}" for i in range(1, 25)]
    big = pop.draw_population(np.random.default_rng(0), 120)
    assert big[0].subject_id == "S001" and big[-1].subject_id == "S120"
    many = _many()
    ages = _col(many, "age")
    assert ages.min() >= 21 and ages.max() <= 28
    assert len(set(ages.tolist())) == 8  # every age 21..28 occurs
    female = np.mean([s.sex == "F" for s in many])
    assert 0.04 < female < 0.14  # about 2 of 24, drawn
    assert {s.sex for s in many} == {"M", "F"}
    years = _col(many, "years_licensed")
    assert years.min() >= 0 and np.all(years <= ages - 18)


def test_traits_stay_in_their_ranges() -> None:
    many = _many()
    for name in ("driving_skill", "aggressiveness", "anger_proneness", "carelessness"):
        v = _col(many, name)
        assert v.min() > 0.0 and v.max() < 1.0, name
        assert v.std() > 0.1, name
    for name, (lo, hi) in {
        "tau_detect_s": (0.3, 1.0),
        "rho_s": (0.8, 2.0),
        "g_crit_s": (1.0, 3.0),
        "g_0_s": (-1.5, 1.5),
    }.items():
        v = _col(many, name)
        assert v.min() >= lo and v.max() <= hi, name
        assert v.max() - v.min() > 0.6 * (hi - lo), name  # the range is actually used
    assert _col(many, "sensitivity").min() > 0


def test_overspeed_tendency_is_model_delta() -> None:
    delta = _col(_many(80), "overspeed_tendency")
    assert abs(delta.mean() - 0.04) < 0.01
    assert abs(delta.std() - 0.08) < 0.01


def test_trait_correlations_have_the_documented_signs() -> None:
    many = _many(80)

    def r(a: str, b: str) -> float:
        return float(np.corrcoef(_col(many, a), _col(many, b))[0, 1])

    assert r("aggressiveness", "anger_proneness") > 0.3
    assert r("aggressiveness", "overspeed_tendency") > 0.3
    assert r("driving_skill", "carelessness") < -0.25
    assert r("aggressiveness", "g_0_s") < -0.4  # assertive drivers have negative g_0
    assert r("carelessness", "tau_detect_s") > 0.2


def test_driver_ranges_are_respected_and_follow_params() -> None:
    assert pop.DriverRanges.from_params(params.DriverParams()) == pop.DriverRanges()
    narrow = pop.DriverRanges(
        delta_mean=0.0, delta_sd=0.0, tau_detect_s=(0.5, 0.5), g_0_s=(0.0, 1.0)
    )
    subjects = pop.draw_population(np.random.default_rng(3), 50, narrow)
    assert all(s.overspeed_tendency == 0.0 for s in subjects)
    assert all(s.tau_detect_s == 0.5 for s in subjects)
    assert all(0.0 <= s.g_0_s <= 1.0 for s in subjects)
    with pytest.raises(ValueError):
        pop.DriverRanges(rho_s=(2.0, 1.0))
    with pytest.raises(ValueError):
        pop.draw_population(np.random.default_rng(0), 0)


def test_self_assessments_are_noisy_reports_of_the_traits() -> None:
    subjects = pop.draw_population(np.random.default_rng(5), 400)
    df = pop.subjects_frame(subjects, np.random.default_rng(6))
    assert list(df.columns) == [
        "subject_id",
        "age",
        "sex",
        "years_licensed",
        "driving_ability",
        "aggressive_style",
        "anger_proneness",
        "careless_driving",
    ]
    for column, trait in [
        ("driving_ability", "driving_skill"),
        ("aggressive_style", "aggressiveness"),
        ("anger_proneness", "anger_proneness"),
        ("careless_driving", "carelessness"),
    ]:
        scores = df[column].to_numpy()
        assert scores.dtype == np.int64
        assert scores.min() >= 0 and scores.max() <= 10
        true = _col(subjects, trait)
        assert np.corrcoef(scores, true)[0, 1] > 0.8, column
        assert not np.array_equal(scores, np.rint(10 * true)), column  # noisy, not exact


def test_derive_group_conditions_at_their_boundaries() -> None:
    df = pd.DataFrame(
        {
            "driving_ability": [5, 4, 5, 5, 5, 5, 5, 5, 5],
            "aggressive_style": [5, 5, 6, 5, 5, 5, 5, 5, 5],
            "anger_proneness": [5, 5, 5, 6, 5, 5, 5, 5, 5],
            "careless_driving": [5, 5, 5, 5, 6, 5, 5, 5, 5],
        },
        index=list("abcdefghi"),
    )
    groups = questionnaire.derive_group(df)
    assert groups.tolist() == ["B", "A", "A", "A", "A", "B", "B", "B", "B"]
    assert list(groups.index) == list(df.index)
    strict = questionnaire.GroupThresholds(t_ability=3, t_aggr=7, t_anger=7, t_careless=7)
    assert set(questionnaire.derive_group(df, strict)) == {"B"}
    lenient = questionnaire.GroupThresholds(t_ability=5)
    assert set(questionnaire.derive_group(df, lenient)) == {"A"}
    with_missing = df.astype("Int64")
    with_missing.iloc[0, 0] = pd.NA
    assert (
        questionnaire.derive_group(with_missing).iloc[0] == "B"
    )  # a missing score meets no condition
    with pytest.raises(KeyError, match="careless_driving"):
        questionnaire.derive_group(df.drop(columns="careless_driving"))
    with pytest.raises(ValueError):
        questionnaire.GroupThresholds(t_aggr=11)
    with pytest.raises(dataclasses.FrozenInstanceError):
        questionnaire.DEFAULT_THRESHOLDS.t_aggr = 3  # type: ignore[misc]


def test_group_sizes_are_plausible_for_many_seeds() -> None:
    counts = []
    for seed in range(100):
        rng = np.random.default_rng(seed)
        df = pop.subjects_frame(pop.draw_population(rng), rng)
        counts.append(int((questionnaire.derive_group(df) == "A").sum()))
    assert 9.5 <= np.mean(counts) <= 12.5  # the paper had 12 of 24
    assert min(counts) >= 3 and max(counts) <= 20
    assert len(set(counts)) > 4  # drawn, not forced


def test_group_a_subjects_are_more_sensitive() -> None:
    rng = np.random.default_rng(11)
    subjects = pop.draw_population(rng, 600)
    groups = questionnaire.derive_group(pop.subjects_frame(subjects, rng)).to_numpy()
    sens = _col(subjects, "sensitivity")
    assert sens[groups == "A"].mean() > 1.3 * sens[groups == "B"].mean()


# ----------------------------------------------------------------------------- ratings


def _experience(
    rng: np.random.Generator, subject_ids: list[str], n: int, danger_rate: float = 0.3
) -> pd.DataFrame:
    danger = rng.random(n) < danger_rate
    collision = danger & (rng.random(n) < 0.1)
    tta = np.where(danger, rng.uniform(0.0, 0.83, n), rng.uniform(0.83, 4.0, n))
    full_stop = ~danger & (rng.random(n) < 0.15)
    tta = np.where(full_stop, -1.0, tta)
    return pd.DataFrame(
        {
            "subject_id": rng.choice(subject_ids, n),
            "episode_id": [f"E{i:05d}" for i in range(n)],
            "algorithm": rng.choice(["sc", "nosc", "rss"], n),
            "speed_limit_kmh": rng.choice([20, 45, 70], n),
            "failed": rng.random(n) < 0.05,
            "danger": danger,
            "collision": collision,
            "full_stop": full_stop,
            "leader": rng.choice(["av", "hv"], n),
            "tta_s": tta,
            "pet_s": np.where(danger, rng.uniform(0.0, 1.0, n), rng.uniform(1.0, 6.0, n)),
            "av_peak_decel_mps2": np.where(danger, 5.0, rng.uniform(0.0, 3.0, n)),
            "hv_peak_decel_mps2": rng.uniform(0.0, 5.0, n),
            "decision_switches": rng.integers(0, 4, n),
            "min_visibility": rng.random(n),
            "late_seen_s": np.where(rng.random(n) < 0.05, np.nan, rng.uniform(0.5, 8.0, n)),
            "av_yielded": ~danger & (rng.random(n) < 0.4),
        }
    )


@pytest.fixture(scope="module")
def population24() -> dict[str, pop.Subject]:
    return {s.subject_id: s for s in pop.draw_population(np.random.default_rng(2))}


def test_ratings_shape_range_and_determinism(population24: dict[str, pop.Subject]) -> None:
    exp = _experience(np.random.default_rng(0), list(population24), 300)
    a = rt.rate_interactions(exp, population24, np.random.default_rng(1))
    b = rt.rate_interactions(exp, population24, np.random.default_rng(1))
    c = rt.rate_interactions(exp, population24, np.random.default_rng(2))
    assert list(a.columns) == ["subject_id", "episode_id", *questionnaire.ITEMS]
    assert a["episode_id"].tolist() == exp["episode_id"].tolist()
    pd.testing.assert_frame_equal(a, b)
    assert not a.equals(c)
    for item in questionnaire.ITEMS:
        assert a[item].dtype == np.int64
        assert a[item].between(0, 10).all()
    assert a[list(questionnaire.ITEMS)].nunique().min() >= 5  # scores spread over the scale


def test_more_danger_means_less_safe_and_more_worried(
    population24: dict[str, pop.Subject],
) -> None:
    exp = _experience(np.random.default_rng(3), list(population24), 2000)
    r = rt.rate_interactions(exp, population24, np.random.default_rng(4))
    d = exp["danger"].to_numpy()
    assert r["safe"][d].mean() < r["safe"][~d].mean() - 1.0
    assert r["worried"][d].mean() > r["worried"][~d].mean() + 1.0
    # more danger overall -> lower mean 'safe' over a whole study
    calm_study = _experience(np.random.default_rng(5), list(population24), 2000, 0.05)
    risky_study = _experience(np.random.default_rng(5), list(population24), 2000, 0.6)
    r_calm = rt.rate_interactions(calm_study, population24, np.random.default_rng(6))
    r_risky = rt.rate_interactions(risky_study, population24, np.random.default_rng(6))
    assert r_risky["safe"].mean() < r_calm["safe"].mean() - 0.5
    assert r_risky["worried"].mean() > r_calm["worried"].mean() + 0.5
    # items agree with each other: safe and worried move in opposite directions
    assert np.corrcoef(r["safe"], r["worried"])[0, 1] < -0.5


def _paired(exp: pd.DataFrame, **changes: object) -> pd.DataFrame:
    out = exp.copy()
    for column, value in changes.items():
        out[column] = value
    return out


def test_each_component_moves_its_items(population24: dict[str, pop.Subject]) -> None:
    base = _experience(np.random.default_rng(7), list(population24), 1500, danger_rate=0.0)
    base = _paired(base, av_yielded=False, decision_switches=0, late_seen_s=6.0)

    def mean(df: pd.DataFrame, item: str) -> float:
        return float(rt.rate_interactions(df, population24, np.random.default_rng(8))[item].mean())

    assert mean(_paired(base, decision_switches=4), "confused") > mean(base, "confused") + 1.0
    assert mean(_paired(base, av_yielded=True), "satisfied") > mean(base, "satisfied") + 0.5
    assert mean(_paired(base, late_seen_s=np.nan), "worried") > mean(base, "worried") + 0.5
    assert mean(_paired(base, hv_peak_decel_mps2=7.0), "comfortable") < mean(base, "comfortable")
    collided = _paired(base, danger=True, collision=True, tta_s=0.0, pet_s=0.0)
    assert mean(collided, "safe") < mean(base, "safe") - 2.0


def test_ratings_do_not_use_the_algorithm_name(population24: dict[str, pop.Subject]) -> None:
    exp = _experience(np.random.default_rng(9), list(population24), 500)
    relabelled = exp.assign(algorithm="sc", speed_limit_kmh=70)
    a = rt.rate_interactions(exp, population24, np.random.default_rng(10))
    b = rt.rate_interactions(relabelled, population24, np.random.default_rng(10))
    pd.testing.assert_frame_equal(a, b)


def test_group_a_ratings_vary_more_with_experience() -> None:
    rng = np.random.default_rng(12)
    subjects = pop.draw_population(rng, 200)
    groups = questionnaire.derive_group(pop.subjects_frame(subjects, rng))
    group_of = dict(zip([s.subject_id for s in subjects], groups, strict=True))
    mapping = {s.subject_id: s for s in subjects}
    exp = _experience(np.random.default_rng(13), list(mapping), 8000, danger_rate=0.4)
    r = rt.rate_interactions(exp, mapping, np.random.default_rng(14))
    g = r["subject_id"].map(group_of).to_numpy()
    d = exp["danger"].to_numpy()
    # composite: positive items plus reversed negative items
    comp = sum(
        (10 - r[i]) if i in questionnaire.NEGATIVE_ITEMS else r[i] for i in questionnaire.ITEMS
    ).to_numpy() / len(questionnaire.ITEMS)

    def effect(group: str) -> float:
        sel = g == group
        return float(comp[sel & ~d].mean() - comp[sel & d].mean())

    assert effect("A") > 1.25 * effect("B") > 0
    # and the experience explains more of A's variance in 'safe'
    threat = rt.experience_components(exp)["threat"].to_numpy()
    slope = {
        grp: float(np.polyfit(threat[g == grp], r["safe"].to_numpy()[g == grp], 1)[0])
        for grp in ("A", "B")
    }
    assert slope["A"] < 1.25 * slope["B"] < 0


def test_components_handle_full_stop_inf_and_nan() -> None:
    exp = pd.DataFrame(
        {
            "subject_id": ["S01"] * 4,
            "episode_id": ["a", "b", "c", "d"],
            "danger": [False, False, True, False],
            "collision": [False, False, True, False],
            "full_stop": [True, False, False, True],
            "leader": ["hv", "av", "av", "av"],
            "tta_s": [-1.0, np.nan, 0.0, -1.0],
            "pet_s": [np.inf, np.nan, -0.2, np.inf],
            "av_peak_decel_mps2": [3.0, 0.0, 5.0, 0.0],
            "hv_peak_decel_mps2": [0.0, 0.0, 8.0, 4.0],
            "decision_switches": [0, 2, 0, 0],
            "late_seen_s": [5.0, np.nan, 0.0, 5.0],
            "av_yielded": [True, False, False, False],
        }
    )
    c = rt.experience_components(exp)
    assert c.loc[0, "threat"] == 0.0 and c.loc[1, "threat"] == 0.0
    assert c.loc[2, "threat"] == pytest.approx(1.0 + 1.0 + 1.5)
    assert c.loc[0, "courtesy"] == pytest.approx(1.5)
    assert c.loc[3, "stopped"] == 1.0 and c.loc[0, "stopped"] == 0.0
    assert c.loc[1, "surprise"] == 1.0 and c.loc[2, "surprise"] == 1.0
    assert c.loc[2, "brake"] == 1.5 and c.loc[3, "brake"] == pytest.approx(0.5)
    assert c.loc[1, "switches"] == pytest.approx(1 - np.exp(-1))
    assert np.isfinite(c.to_numpy()).all()


def test_rate_interactions_rejects_bad_input(population24: dict[str, pop.Subject]) -> None:
    exp = _experience(np.random.default_rng(0), list(population24), 10)
    with pytest.raises(ValueError, match="S99"):
        rt.rate_interactions(exp.assign(subject_id="S99"), population24, np.random.default_rng(0))
    with pytest.raises(ValueError, match="pet_s"):
        rt.rate_interactions(exp.drop(columns="pet_s"), population24, np.random.default_rng(0))
