"""`scpipe calibrate` / `scpipe sensitivity`: random search of the SC weights, Pareto front,
one-at-a-time sensitivity (scpipeline.explore.calibrate)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from scpipeline.common import paramfile
from scpipeline.core.params import ParamError, Params, to_dict
from scpipeline.explore import calibrate as C
from scpipeline.explore import sensitivity as S

SAMPLES = 60
CANDIDATES = 4
SEED = 7


@pytest.fixture(scope="module")
def result() -> C.CalibrationResult:
    return C.calibrate(samples=SAMPLES, seed=SEED, candidates=CANDIDATES)


@pytest.mark.slow
def test_deterministic_and_independent_of_workers(
    result: C.CalibrationResult, tmp_path: Path
) -> None:
    again = C.calibrate(
        samples=SAMPLES, seed=SEED, candidates=CANDIDATES, workers=2, out=tmp_path / "c.toml"
    )
    assert again.toml() == result.toml()
    assert (tmp_path / "c.toml").read_text(encoding="utf-8") == result.toml()
    assert again.scores == result.scores
    other = C.calibrate(samples=SAMPLES, seed=SEED + 1, candidates=2)
    assert other.candidates[1] != result.candidates[1]


def test_candidate_zero_is_the_defaults_and_others_in_range(
    result: C.CalibrationResult,
) -> None:
    d = to_dict(Params())["game"]
    assert result.candidates[0] == {
        "game.alpha": d["alpha"],
        "game.beta": d["beta"],
        "game.gamma": d["gamma"],
        "game.lambda": d["lambda"],
        "game.d_safe": d["d_safe"],
        "game.horizon_s": d["horizon_s"],
    }
    assert result.scores[0] == C.evaluate(Params(), C.sample_scenarios(SAMPLES, SEED, Params()))
    for cand in result.candidates[1:]:
        assert cand != result.candidates[0]
        for name, (lo, hi) in C.SEARCH_SPACE.items():
            assert lo <= cand[name] <= hi
    # More candidates extend the list; the first ones and the scenarios stay the same.
    more = C.draw_candidates(CANDIDATES + 3, SEED, Params())
    assert more[:CANDIDATES] == result.candidates


def test_scores_are_rates(result: C.CalibrationResult) -> None:
    for s in result.scores:
        assert 0 <= s.danger <= 1 and 0 <= s.full_stop <= 1 and 0 <= s.collision <= 1
        assert math.isfinite(s.delay_s) and s.n == SAMPLES
        # A collision is a danger case: no candidate can trade one for the other.
        assert s.danger >= s.collision
    # Weights matter: different candidates give different outcomes on the same scenarios.
    assert len({(s.danger, s.full_stop, s.delay_s) for s in result.scores}) > 1


def test_written_toml_loads_and_differs_only_in_searched_keys(
    result: C.CalibrationResult, tmp_path: Path
) -> None:
    path = tmp_path / "calibrated.toml"
    path.write_text(result.toml(), encoding="utf-8")
    text = path.read_text(encoding="utf-8")
    assert f"samples={SAMPLES} seed={SEED}" in text
    loaded = paramfile.load(path)
    assert loaded == result.params
    got, default = to_dict(loaded), to_dict(Params())
    changed = {
        f"{sec}.{key}"
        for sec, values in got.items()
        for key, v in values.items()
        if v != default[sec][key] and not (v != v and default[sec][key] != default[sec][key])
    }  # nan (a population that was not fitted) equals nan
    assert changed <= set(C.SEARCH_SPACE)
    chosen = result.candidates[result.chosen]
    for name, value in chosen.items():
        sec, key = name.split(".")
        assert got[sec][key] == value


def test_pareto_front_is_non_dominated_by_brute_force(result: C.CalibrationResult) -> None:
    pts = [(s.danger, s.full_stop, s.delay_s) for s in result.scores]

    def dominates(a: tuple[float, ...], b: tuple[float, ...]) -> bool:
        return all(x <= y for x, y in zip(a, b, strict=True)) and a != b

    brute = [i for i, p in enumerate(pts) if not any(dominates(q, p) for q in pts)]
    assert list(result.front) == brute
    assert result.chosen in brute
    objective = [result.objective(result.scores[i]) for i in brute]
    assert result.objective(result.scores[result.chosen]) == min(objective)


def test_pareto_front_function() -> None:
    pts = np.array(
        [[0.1, 0.0, 5.0], [0.1, 0.0, 4.0], [0.0, 0.2, 9.0], [0.2, 0.2, 9.0], [0.0, 0.2, 9.0]]
    )
    assert list(C.pareto_front(pts)) == [1, 2, 4]  # equal points do not dominate each other
    assert list(C.pareto_front(np.array([[0.0, 0.0, math.nan], [1.0, 1.0, 1.0]]))) == [1]


def test_choice_follows_the_weights(result: C.CalibrationResult) -> None:
    pts = np.array([[s.danger, s.full_stop, s.delay_s] for s in result.scores])
    front = result.front
    # Single-objective weights pick the front's extreme points (ties: lowest index).
    for k in range(3):
        w = [0.0, 0.0, 0.0]
        w[k] = 1.0
        i = C.choose(pts, front, w)
        assert i in front and pts[i, k] == pts[front, k].min()
        assert i == min(j for j in front if pts[j, k] == pts[front, k].min())
    toy = np.array([[0.0, 0.1, 9.0], [0.2, 0.0, 1.0], [0.1, 0.1, 5.0]])
    assert C.choose(toy, np.arange(3), C.DEFAULT_WEIGHTS) == 0  # danger first
    assert C.choose(toy, np.arange(3), (1.0, 1.0, 1.0)) == 1  # delay matters


def test_scenarios_follow_the_protocol() -> None:
    s = C.sample_scenarios(400, 3, Params())
    assert s.speed_kmh.min() >= 10 and s.speed_kmh.max() <= 70
    assert set(np.unique(s.limit_kmh)) <= {20.0, 45.0, 70.0}
    assert np.all(np.abs(s.speed_kmh - s.limit_kmh) <= 12.5 + 1e-9)
    d_av = s.crossing.av_entry_s - s.start.av_s
    np.testing.assert_allclose(d_av, s.av_distance_m)
    assert d_av.min() >= 100 and d_av.max() <= 140
    np.testing.assert_allclose(s.crossing.hv_entry_s - s.start.hv_s, 120.0)
    assert np.all((s.traits.g_crit >= 1.0) & (s.traits.g_crit <= 3.0))
    delta = s.traits.v_des * 3.6 / s.limit_kmh - 1
    assert abs(delta.mean() - 0.04) < 0.02
    assert len(set(s.seeds.tolist())) == 400
    again = C.sample_scenarios(400, 3, Params())
    np.testing.assert_array_equal(again.seeds, s.seeds)
    np.testing.assert_array_equal(again.traits.rho, s.traits.rho)


def test_plot_pareto_is_deterministic(result: C.CalibrationResult, tmp_path: Path) -> None:
    a = C.plot_pareto(result, tmp_path / "a.png")
    b = C.plot_pareto(result, tmp_path / "b.png")
    assert a.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert a.read_bytes() == b.read_bytes()


# --------------------------------------------------------------------------- sensitivity


@pytest.fixture(scope="module")
def sens() -> pd.DataFrame:
    return S.sensitivity(["visibility.p_min=0.1:0.9:3"], samples=SAMPLES, seed=2)


def test_sensitivity_rows(sens: pd.DataFrame, tmp_path: Path) -> None:
    df = sens
    assert list(df.columns) == [
        "param",
        "value",
        "algorithm",
        "danger_rate",
        "full_stop_rate",
        "collision_rate",
        "mean_tta_s",
        "n",
    ]
    assert len(df) == 9
    assert sorted(df["value"].unique().tolist()) == [0.1, 0.5, 0.9]
    assert df.groupby("value")["algorithm"].apply(sorted).tolist() == [["nosc", "rss", "sc"]] * 3
    for c in ("danger_rate", "full_stop_rate", "collision_rate"):
        assert df[c].between(0, 1).all()
    assert (df["n"] == SAMPLES).all()
    assert (df["mean_tta_s"].dropna() >= 0).all()
    # The base value reproduces a direct evaluation on the same scenarios.
    p = S._with_value(Params(), "visibility.p_min", 0.5, "x")
    direct = C.evaluate(p, C.sample_scenarios(SAMPLES, 2, p), "rss")
    row = df[(df["value"] == 0.5) & (df["algorithm"] == "rss")].iloc[0]
    assert row["danger_rate"] == direct.danger and row["full_stop_rate"] == direct.full_stop
    a = S.plot_sensitivity(df, tmp_path / "a.png")
    b = S.plot_sensitivity(df, tmp_path / "b.png")
    assert a.read_bytes() == b.read_bytes()


def test_sensitivity_workers_agree() -> None:
    args = (["game.d_safe=0:7:2"],)
    one = S.sensitivity(*args, samples=20, seed=1, algorithms=("sc",))
    two = S.sensitivity(*args, samples=20, seed=1, algorithms=("sc",), workers=2)
    assert one.equals(two)
    assert one["value"].tolist() == [0.0, 7.0]


@pytest.mark.parametrize(
    ("spec", "words"),
    [
        ("visibility.p_min=0.9", "range"),
        ("visibility.no_such_key=0:1", "unknown key"),
        ("nosuch.p_min=0:1", "unknown section"),
        ("p_min=0:1", "dotted"),
        ("visibility.p_min=a:1", "numbers"),
        ("visibility.p_min=0.9:0.1", "LOW <= HIGH"),
        ("visibility.p_min=0.1:0.9:x", "STEPS"),
        ("visibility.p_min=0.1:0.9:0", "STEPS"),
        ("game.visibility_at=0:1", "not a numeric"),
    ],
)
def test_bad_specs_name_the_spec(spec: str, words: str) -> None:
    with pytest.raises(S.SpecError) as err:
        S.sensitivity([spec], samples=5)
    assert spec in str(err.value)
    assert words in str(err.value)


def test_invalid_value_is_a_param_error_naming_the_field() -> None:
    with pytest.raises(ParamError) as err:
        S.sensitivity(["visibility.p_min=0.5:1.5:3"], samples=5)
    assert "visibility.p_min" in str(err.value)
    assert err.value.field == "visibility.p_min"
    with pytest.raises(ParamError, match=r"visibility\.omega_right"):
        S.sensitivity(["visibility.omega_right=0:2:2"], samples=5)


def test_omega_rescales_the_other_two() -> None:
    spec = S.parse_spec("visibility.omega_right=0.5:0.5:1")
    assert spec.values == (0.5,)
    p = S._with_value(Params(), "visibility.omega_right", 0.5, spec.text)
    assert p.visibility.omega_right == 0.5
    # Default left 0.0 and centre 0.17: all of the remaining 0.5 goes to the centre.
    assert p.visibility.omega_left == 0.0
    assert p.visibility.omega_center == pytest.approx(0.5)
    q = S._with_value(Params(), "visibility.omega_left", 0.2, spec.text)
    assert q.visibility.omega_center == pytest.approx(0.8 * 0.17)
    assert q.visibility.omega_right == pytest.approx(0.8 * 0.83)
    assert sum(q.visibility.omega) == pytest.approx(1.0, abs=1e-12)
    # Others both 0: equal split.
    base = S._with_value(Params(), "visibility.omega_right", 1.0, spec.text)
    r = S._with_value(base, "visibility.omega_right", 0.4, spec.text)
    assert r.visibility.omega_left == pytest.approx(0.3)
    assert r.visibility.omega_center == pytest.approx(0.3)


def test_integer_parameter_values_are_rounded() -> None:
    assert S.parse_spec("driver.confirmations=1:3:5").values == (1.0, 2.0, 3.0)
    p = S._with_value(Params(), "driver.confirmations", 2.0, "s")
    assert p.driver.confirmations == 2 and isinstance(p.driver.confirmations, int)
