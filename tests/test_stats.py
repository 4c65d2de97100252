"""Tests for the modules of scpipeline.report.stats: against scipy, hand computations and
simulated truths."""

from __future__ import annotations

import gc
import math
import warnings
from typing import Any

import numpy as np
import pandas as pd
import pytest
import statsmodels.formula.api as smf
from scipy import stats as sps
from scipy.stats.contingency import odds_ratio
from statsmodels.regression.mixed_linear_model import MixedLM

from scpipeline.report.stats import (
    bandpower,
    clustered,
    descriptive,
    mixed,
    multiplicity,
    proportions,
    ranks,
)

# ------------------------------------------------------------------------------------------
# fixtures: simulated ratings and band power
# ------------------------------------------------------------------------------------------

ALGS = ("sc", "nosc", "rss")
BINS = ("Low", "Mid", "High")


def simulate_ratings(
    seed: int,
    effects: dict[str, float] | None = None,
    *,
    n_subjects: int = 24,
    sd_subject: float = 1.2,
    sd_resid: float = 1.3,
    group_extra: dict[str, float] | None = None,
    n_group_a: int = 10,
) -> pd.DataFrame:
    """Random-intercept model: score = 5 + u_s + effect[alg] (+ extra in group A) + e."""
    eff = effects if effects is not None else {"sc": 1.0, "nosc": 0.0, "rss": 0.6}
    extra = group_extra or {}
    rng = np.random.default_rng(seed)
    rows = []
    for s in range(n_subjects):
        u = rng.normal(0.0, sd_subject)
        grp = "A" if s < n_group_a else "B"
        for a in ALGS:
            for b in BINS:
                for _ in range(int(rng.integers(1, 4))):
                    mu = 5.0 + u + eff[a] + (extra.get(a, 0.0) if grp == "A" else 0.0)
                    rows.append((f"S{s:02d}", grp, a, b, mu + rng.normal(0.0, sd_resid)))
    return pd.DataFrame(rows, columns=["subject_id", "group", "algorithm", "speed_bin", "safe"])


def contrast(m: mixed.ItemModel, a: str, b: str) -> pd.Series:
    c = m.contrasts
    return c[(c["a"] == a) & (c["b"] == b)].iloc[0]


# ------------------------------------------------------------------------------------------
# descriptives, proportions, multiplicity
# ------------------------------------------------------------------------------------------


def test_mean_ci_matches_scipy_t_interval() -> None:
    x = np.array([3.0, 5.5, 4.0, 7.0, 6.5, np.nan])
    m, lo, hi, n = descriptive.mean_ci(x)
    xs = x[~np.isnan(x)]
    lo2, hi2 = sps.t.interval(0.95, len(xs) - 1, loc=xs.mean(), scale=sps.sem(xs))
    assert n == 5
    assert m == pytest.approx(xs.mean())
    assert (lo, hi) == pytest.approx((lo2, hi2))
    assert math.isnan(descriptive.mean_ci([1.0])[1])


@pytest.mark.parametrize(("k", "n"), [(0, 32), (6, 37), (11, 36), (20, 20), (1, 2)])
def test_wilson_matches_hand_formula(k: int, n: int) -> None:
    z = 1.959963984540054
    p = k / n
    centre = (p + z**2 / (2 * n)) / (1 + z**2 / n)
    half = z / (1 + z**2 / n) * math.sqrt(p * (1 - p) / n + z**2 / (4 * n**2))
    lo, hi = proportions.wilson_interval(k, n)
    assert lo == pytest.approx(max(0.0, centre - half), abs=1e-12)
    assert hi == pytest.approx(min(1.0, centre + half), abs=1e-12)
    assert 0.0 <= lo <= p <= hi <= 1.0


def test_wilson_empty_and_invalid() -> None:
    lo, hi = proportions.wilson_interval(0, 0)
    assert math.isnan(lo) and math.isnan(hi)
    with pytest.raises(ValueError):
        proportions.wilson_interval(3, 2)


@pytest.mark.parametrize(
    ("k1", "n1", "k2", "n2"), [(6, 37, 0, 32), (9, 34, 11, 36), (3, 10, 7, 12)]
)
def test_compare_proportions_matches_scipy(k1: int, n1: int, k2: int, n2: int) -> None:
    table = [[k1, n1 - k1], [k2, n2 - k2]]
    res = proportions.compare_proportions(k1, n1, k2, n2)
    stat, p = sps.fisher_exact(table)
    assert res.p_value == pytest.approx(p)
    assert res.statistic == pytest.approx(stat)
    assert res.odds_ratio == pytest.approx(odds_ratio(table, kind="conditional").statistic)
    assert res.p1 == pytest.approx(k1 / n1)
    b = proportions.compare_proportions(k1, n1, k2, n2, method="boschloo")
    assert b.p_value == pytest.approx(sps.boschloo_exact(table).pvalue)
    # Boschloo's test is uniformly more powerful than Fisher's: its p is never larger
    assert b.p_value <= res.p_value + 1e-12


def test_holm_and_bh_equal_statsmodels_multipletests(monkeypatch: pytest.MonkeyPatch) -> None:
    from statsmodels.stats.multitest import multipletests

    # statsmodels' Holm calls gc.collect() on every call: a full collection of this test
    # process's heap (0.1 to 1 s once the suite has run for a while), which changes no result.
    monkeypatch.setattr(gc, "collect", lambda generation=2: 0)
    rng = np.random.default_rng(4)
    cases = [
        np.array([0.03]),  # one test: unchanged
        np.full(5, 0.2),  # all tied
        np.array([0.0, 0.0, 1.0, 1.0]),  # the bounds
        np.array([0.001, 0.01, 0.02, 0.04, 0.3]),  # sorted
        np.array([0.9, 0.5, 0.2, 0.04, 0.001]),  # reversed
        np.array([0.4, 0.45, 0.5, 0.6]),  # Holm capped at 1 for every test
        np.array([0.01, 0.011, 0.012, 0.5, 0.013]),  # BH's running minimum decides
    ]
    for _ in range(200):
        m = int(rng.integers(1, 30))
        p = rng.uniform(0, 1, m) ** 3
        p[rng.random(m) < 0.2] = p[0]  # ties
        cases.append(p)
    for p in cases:
        np.testing.assert_allclose(
            multiplicity.holm(p), multipletests(p, method="holm")[1], rtol=1e-12
        )
        np.testing.assert_allclose(
            multiplicity.bh(p), multipletests(p, method="fdr_bh")[1], rtol=1e-12
        )


def test_holm_and_bh_by_hand_with_nan() -> None:
    p = np.array([0.01, np.nan, 0.04, 0.03, 0.005])
    finite = p[~np.isnan(p)]
    m = finite.size
    order = np.argsort(finite)
    # Holm: step-down, running max of (m - i) p_(i)
    holm_sorted = np.maximum.accumulate(
        [min(1.0, (m - i) * finite[j]) for i, j in enumerate(order)]
    )
    # BH: step-up, running min from the top of m p_(i) / i
    bh_raw = [min(1.0, m * finite[j] / (i + 1)) for i, j in enumerate(order)]
    bh_sorted = np.minimum.accumulate(bh_raw[::-1])[::-1]
    exp_h, exp_b = np.empty(m), np.empty(m)
    exp_h[order], exp_b[order] = holm_sorted, bh_sorted
    h, b = multiplicity.holm(p), multiplicity.bh(p)
    assert np.isnan(h[1]) and np.isnan(b[1])
    np.testing.assert_allclose(h[~np.isnan(p)], exp_h)
    np.testing.assert_allclose(b[~np.isnan(p)], exp_b)
    # numbers: Holm 0.005*4, 0.01*3, 0.03*2, max(0.04, 0.06)
    np.testing.assert_allclose(h[~np.isnan(p)], [0.03, 0.06, 0.06, 0.02])
    assert np.all(np.isnan(multiplicity.holm([np.nan, np.nan])))


# ------------------------------------------------------------------------------------------
# non-parametric
# ------------------------------------------------------------------------------------------


def test_rank_biserial_by_hand() -> None:
    # d = 1, -2, 3, 0, 4: zero dropped, ranks 1..4, R+ = 8, R- = 2 -> 0.6
    assert ranks.rank_biserial([1, -2, 3, 0, 4], [0, 0, 0, 0, 0]) == pytest.approx(0.6)
    # ties: d = 1, 1, -2 -> ranks 1.5, 1.5, 3 -> R+ = R- = 3 -> 0
    assert ranks.rank_biserial([1, 1, -2], [0, 0, 0]) == pytest.approx(0.0)
    assert math.isnan(ranks.rank_biserial([1, 2], [1, 2]))


def test_rank_tests_match_scipy() -> None:
    df = simulate_ratings(3)
    df = df[~((df["subject_id"] == "S05") & (df["algorithm"] == "rss"))]
    rt = ranks.rank_tests(df, "safe")
    assert rt.n_used == 23 and rt.n_dropped == 1 and rt.dropped_subjects == ("S05",)
    means = df.groupby(["subject_id", "algorithm"])["safe"].mean().unstack().dropna()
    q, p = sps.friedmanchisquare(*[means[a].to_numpy() for a in rt.levels])
    assert rt.friedman_q == pytest.approx(q)
    assert rt.friedman_p == pytest.approx(p)
    assert rt.kendall_w == pytest.approx(q / (23 * (len(rt.levels) - 1)))
    for _, row in rt.pairwise.iterrows():
        x, y = means[row["a"]].to_numpy(), means[row["b"]].to_numpy()
        w = sps.wilcoxon(x, y, zero_method="wilcox", correction=False)
        assert row["p"] == pytest.approx(w.pvalue)
        assert row["w_stat"] == pytest.approx(w.statistic)
        # no zeros/ties here: total rank sum n(n+1)/2, two-sided statistic = min(R+, R-)
        total = 23 * 24 / 2
        assert abs(row["rank_biserial"]) == pytest.approx(1 - 2 * w.statistic / total)
    np.testing.assert_allclose(
        rt.pairwise["p_holm"], multiplicity.holm(rt.pairwise["p"].to_numpy())
    )
    sc_nosc = rt.pairwise[rt.pairwise["contrast"] == "sc-nosc"].iloc[0]
    assert sc_nosc["rank_biserial"] > 0  # sc simulated higher


# ------------------------------------------------------------------------------------------
# mixed models
# ------------------------------------------------------------------------------------------


def test_item_lmm_recovers_known_effect() -> None:
    m = mixed.item_lmm(simulate_ratings(11), "safe")
    assert m.converged and not m.interaction_dropped
    assert m.p_value < 0.01 and m.df == 2
    for a, truth in (("sc", 1.0), ("rss", 0.6)):
        c = contrast(m, a, "nosc")
        assert abs(c["estimate"] - truth) < 3 * c["se"]
    sc_rss = contrast(m, "sc", "rss")
    assert abs(sc_rss["estimate"] - 0.4) < 3 * sc_rss["se"]
    # EMM differences are the contrasts
    emm = dict(zip(m.emm["algorithm"], m.emm["emm"], strict=True))
    assert contrast(m, "sc", "nosc")["estimate"] == pytest.approx(emm["sc"] - emm["nosc"])
    np.testing.assert_allclose(
        m.contrasts["p_holm"], multiplicity.holm(m.contrasts["p"].to_numpy())
    )


def test_item_lmm_omnibus_equals_sum_coded_wald_test_terms() -> None:
    df = simulate_ratings(5)
    m = mixed.item_lmm(df, "safe")
    r = smf.mixedlm(
        "safe ~ C(algorithm, Sum) * C(speed_bin, Sum)", df, groups=df["subject_id"]
    ).fit(reml=True)
    tab = r.wald_test_terms(scalar=True).table
    assert m.chi2 == pytest.approx(float(tab.loc["C(algorithm, Sum)", "statistic"]), rel=1e-4)
    assert m.interaction_chi2 == pytest.approx(
        float(tab.loc["C(algorithm, Sum):C(speed_bin, Sum)", "statistic"]), rel=1e-4
    )


def test_item_lmm_null_effect_not_tiny() -> None:
    m = mixed.item_lmm(simulate_ratings(7, {"sc": 0.0, "nosc": 0.0, "rss": 0.0}), "safe")
    assert m.p_value > 0.01
    assert np.all(np.abs(m.contrasts["z"]) < 3.5)


def test_missing_cells_do_not_fail() -> None:
    df = simulate_ratings(13)
    df = df[~((df["subject_id"] == "S02") & (df["algorithm"] == "rss"))]
    df = df[~((df["algorithm"] == "rss") & (df["speed_bin"] == "High"))]
    m = mixed.item_lmm(df, "safe")
    assert m.interaction_dropped
    assert any("rss/High" in n for n in m.notes)
    assert any("S02" in n for n in m.notes)
    assert np.isfinite(m.p_value) and np.all(np.isfinite(m.emm["emm"]))
    assert np.all(np.isfinite(m.contrasts["p"]))
    bb = mixed.item_by_bin(df, "safe")
    se = bb.simple_effects
    high_rss = se[(se["speed_bin"] == "High") & ((se["a"] == "rss") | (se["b"] == "rss"))]
    assert len(high_rss) == 2 and high_rss["estimate"].isna().all()
    others = se.drop(high_rss.index)
    assert np.all(np.isfinite(others["p"])) and np.all(np.isfinite(others["p_holm"]))
    d = bb.descriptives
    assert d.loc[(d["algorithm"] == "rss") & (d["speed_bin"] == "High"), "n_subjects"].item() == 0


def test_item_by_bin_simple_effects_equal_treatment_coded_interaction_model() -> None:
    df = simulate_ratings(17)
    bb = mixed.item_by_bin(df, "safe")
    r = smf.mixedlm(
        "safe ~ C(algorithm, Treatment('nosc')) * C(speed_bin, Treatment('Low'))",
        df,
        groups=df["subject_id"],
    ).fit(reml=True)
    se = bb.simple_effects
    row = se[(se["speed_bin"] == "Low") & (se["a"] == "sc") & (se["b"] == "nosc")].iloc[0]
    name = "C(algorithm, Treatment('nosc'))[T.sc]"
    assert row["estimate"] == pytest.approx(r.fe_params[name], abs=1e-4)
    assert row["se"] == pytest.approx(r.bse_fe[name], rel=1e-3)
    # descriptives: mean of subject cell means
    sub = df[(df["algorithm"] == "sc") & (df["speed_bin"] == "Mid")]
    expect = sub.groupby("subject_id")["safe"].mean().mean()
    d = bb.descriptives
    got = d.loc[(d["algorithm"] == "sc") & (d["speed_bin"] == "Mid"), "mean"].item()
    assert got == pytest.approx(expect)


def test_group_interaction_detected() -> None:
    df = simulate_ratings(19, group_extra={"sc": 1.5}, n_group_a=12)
    g = mixed.item_group_lmm(df, "safe")
    assert g.n_subjects == {"A": 12, "B": 12}
    assert not g.interaction_dropped and g.interaction_df == 2
    assert g.interaction_p < 0.01
    assert isinstance(g.converged, bool) and isinstance(g.warnings, tuple)
    dod = g.interaction_contrasts
    row = dod[(dod["a"] == "sc") & (dod["b"] == "nosc")].iloc[0]
    assert abs(row["estimate"] - 1.5) < 3 * row["se"]
    sa = g.simple_effects
    a_sc = sa[(sa["group"] == "A") & (sa["a"] == "sc") & (sa["b"] == "nosc")].iloc[0]
    assert abs(a_sc["estimate"] - 2.5) < 3 * a_sc["se"]
    # no group difference simulated -> interaction not tiny
    g0 = mixed.item_group_lmm(simulate_ratings(19, n_group_a=12), "safe")
    assert g0.interaction_p > 0.01


def test_group_from_mapping_equals_group_column() -> None:
    df = simulate_ratings(23)
    mapping = dict(zip(df["subject_id"], df["group"], strict=False))
    g1 = mixed.item_group_lmm(df, "safe")
    g2 = mixed.item_group_lmm(df.drop(columns="group"), "safe", groups=mapping)
    assert g1.interaction_chi2 == pytest.approx(g2.interaction_chi2)


def test_convergence_failure_is_reported_and_retried(monkeypatch: pytest.MonkeyPatch) -> None:
    real_fit = MixedLM.fit
    calls: list[Any] = []

    def fake_fit(self: MixedLM, *args: Any, **kwargs: Any) -> Any:
        calls.append(kwargs.get("method"))
        res = real_fit(self, *args, **kwargs)
        if len(calls) == 1:
            warnings.warn("synthetic non-convergence", UserWarning, stacklevel=1)
            res.converged = False
        return res

    monkeypatch.setattr(MixedLM, "fit", fake_fit)
    m = mixed.item_lmm(simulate_ratings(29), "safe")
    assert calls == [None, ["lbfgs"]]
    assert "synthetic non-convergence" in m.warnings
    assert m.optimizer.startswith("lbfgs") and m.converged


def test_items_lmm_bh_across_items() -> None:
    df = simulate_ratings(31)
    rng = np.random.default_rng(0)
    df["calm"] = 5 + rng.normal(0, 1.5, len(df))  # no effect
    out = mixed.items_lmm(df, ["safe", "calm"])
    assert len(out) == 6
    omni = out.drop_duplicates("item")
    np.testing.assert_allclose(omni["p_omnibus_bh"], multiplicity.bh(omni["p_omnibus"].to_numpy()))
    safe = mixed.item_lmm(df, "safe")
    assert omni.iloc[0]["chi2"] == pytest.approx(safe.chi2)


def test_long_format_input_equals_wide() -> None:
    df = simulate_ratings(37)
    long = df.rename(columns={"safe": "score"}).assign(item="safe")
    assert mixed.item_lmm(long, "safe").chi2 == pytest.approx(mixed.item_lmm(df, "safe").chi2)


# ------------------------------------------------------------------------------------------
# EEG
# ------------------------------------------------------------------------------------------

EEG_TRUTH = {"sc": 1.0, "rss": 1.0, "nosc": -2.0}  # dB change of band power


def simulate_bp(seed: int, n_subjects: int = 12, n_episodes: int = 3) -> pd.DataFrame:
    rng = np.random.default_rng(seed)
    rows = []
    ep = 0
    for s in range(n_subjects):
        for a, db in EEG_TRUTH.items():
            for _ in range(n_episodes):
                ep += 1
                for ch in ("Fz", "Cz"):
                    for band in ("theta", "alpha", "beta"):
                        pb = float(rng.uniform(5, 20))
                        lr = db + rng.normal(0, 0.3)
                        pi = pb * 10 ** (lr / 10)
                        for stage, p in (("Baseline", pb), ("Interaction", pi), ("After", pb)):
                            rows.append((f"S{s:02d}", f"E{ep}", a, ch, band, stage, p))
    return pd.DataFrame(
        rows, columns=["subject_id", "episode_id", "algorithm", "channel", "band", "stage", "power"]
    )


def test_eeg_ratios_by_hand() -> None:
    bp = simulate_bp(1, n_subjects=2, n_episodes=1)
    bp.loc[(bp["episode_id"] == "E1") & (bp["stage"] == "Baseline") & (bp["band"] == "beta")
           & (bp["channel"] == "Cz"), "power"] = 0.0  # fmt: skip
    ep = bandpower.eeg_episode_ratios(bp)
    ok = ep[ep["valid"]]
    np.testing.assert_allclose(ok["gr"], (ok["P_base"] - ok["P_int"]) / ok["P_base"] * 100)
    np.testing.assert_allclose(ok["lr"], 10 * np.log10(ok["P_int"] / ok["P_base"]))
    assert (~ep["valid"]).sum() == 1
    assert len(ep) == 2 * 3 * 2 * 3


def test_eeg_tests_known_answer() -> None:
    bp = simulate_bp(2)
    out = bandpower.eeg_tests(bp)
    assert len(out) == 3 * 2 * 3
    for a, db in EEG_TRUTH.items():
        rows = out[out["algorithm"] == a]
        np.testing.assert_allclose(rows["mean_lr"], db, atol=0.3)
        # GR sign follows power: power up (lr > 0) -> GR < 0
        assert np.all(np.sign(rows["mean_gr"]) == -np.sign(db))
        assert np.all(rows["n_subjects"] == 12) and np.all(rows["n_episodes"] == 36)
    # all subjects shift the same way: exact two-sided Wilcoxon p = 2 / 2^12
    np.testing.assert_allclose(out["p_vs0"], 2 / 2**12)
    assert np.all(out["friedman_p"] < 0.01)
    # one-sample Wilcoxon on subject means equals scipy
    ep = bandpower.eeg_episode_ratios(bp)
    sel = ep[(ep["band"] == "alpha") & (ep["channel"] == "Fz") & (ep["algorithm"] == "sc")]
    sm = sel.groupby("subject_id")["lr"].mean().to_numpy()
    row = out[(out["band"] == "alpha") & (out["channel"] == "Fz") & (out["algorithm"] == "sc")]
    assert row["p_vs0"].item() == pytest.approx(sps.wilcoxon(sm).pvalue)


def test_agreement_known_answer() -> None:
    bp = simulate_bp(3, n_subjects=11, n_episodes=2)
    # EEG: subjects 0-5 sc > nosc (agree with ratings), 6-9 flipped, S10 has no ratings
    flip = bp["subject_id"].isin([f"S{s:02d}" for s in range(6, 10)])
    stage_int = bp["stage"] == "Interaction"
    for a, b in (("sc", "nosc"), ("nosc", "sc")):
        m = flip & stage_int & (bp["algorithm"] == a)
        bp.loc[m, "power"] = bp.loc[m, "power"] * 10 ** ((EEG_TRUTH[b] - EEG_TRUTH[a]) / 10)
    rows = []
    for s in range(10):
        for a, base in (("sc", 7.0), ("rss", 5.0), ("nosc", 3.0)):
            for r in range(2):  # two interactions whose item mean is base exactly
                v = base + (0.5 if r == 0 else -0.5)
                rows.append((f"S{s:02d}", a, v, v, base, base, 0.0))
    ratings = pd.DataFrame(
        rows,
        columns=["subject_id", "algorithm", "comfortable", "satisfied", "relaxed", "happy", "safe"],
    )
    ag = bandpower.eeg_questionnaire_agreement(bp, ratings)
    # rss cells have questionnaire valence exactly 0 -> excluded; S10 has no ratings
    assert ag.n_groups == 20
    assert ag.n_agree == 12
    assert ag.rate == pytest.approx(0.6)
    assert ag.n_excluded == 10 + 3
    assert "exactly 0" in ag.rule


# ------------------------------------------------------------------------------------------
# clustered: the subject-clustered comparison of two rates (GEE)
# ------------------------------------------------------------------------------------------


def _clustered_study(seed: int, n_subjects: int = 24, per_arm: int = 3) -> tuple[Any, Any, Any]:
    """Events of two arms, ``per_arm`` interactions each per subject, with a subject effect."""
    rng = np.random.default_rng(seed)
    subject = np.repeat(np.arange(n_subjects), 2 * per_arm)
    in_a = np.tile(np.repeat([True, False], per_arm), n_subjects)
    u = rng.normal(0.0, 1.0, n_subjects)[subject]
    y = (rng.random(subject.size) < 1 / (1 + np.exp(-(-1.5 + 0.8 * in_a + u)))).astype(int)
    return y, in_a, subject


def test_clustered_odds_ratio_is_the_sample_one_in_a_balanced_design() -> None:
    """With every subject in both arms alike, the GEE's estimate is the pooled odds ratio
    (counted here by hand), whatever the order of the rows."""
    y, in_a, subject = _clustered_study(0)
    res = clustered.compare_clustered(y, in_a, subject)
    k_a, k_b = int(y[in_a].sum()), int(y[~in_a].sum())
    n_a, n_b = int(in_a.sum()), int((~in_a).sum())
    assert (res.k_a, res.n_a, res.k_b, res.n_b, res.subjects) == (k_a, n_a, k_b, n_b, 24)
    assert res.odds_ratio == pytest.approx(k_a * (n_b - k_b) / ((n_a - k_a) * k_b), rel=1e-8)
    lo, hi = res.odds_ratio_ci
    assert lo < res.odds_ratio < hi and 0 < res.p_value < 1 and res.note == ""
    perm = np.random.default_rng(1).permutation(y.size)
    again = clustered.compare_clustered(y[perm], in_a[perm], subject[perm].astype(str))
    assert again == res


def test_clustered_test_does_not_count_a_subject_twice() -> None:
    """Each interaction repeated three times within its subject adds no information: the
    clustered p-value stays, where Fisher's (independence) drops tenfold."""
    y, in_a, subject = _clustered_study(0)
    once = clustered.compare_clustered(y, in_a, subject)
    thrice = clustered.compare_clustered(np.repeat(y, 3), np.repeat(in_a, 3), np.repeat(subject, 3))
    assert thrice.p_value == pytest.approx(once.p_value, rel=1e-6)
    assert thrice.odds_ratio_ci == pytest.approx(once.odds_ratio_ci, rel=1e-6)

    def fisher(k: int) -> float:
        ka, kb, na, nb = k * once.k_a, k * once.k_b, k * once.n_a, k * once.n_b
        return float(sps.fisher_exact([[ka, na - ka], [kb, nb - kb]])[1])

    assert fisher(3) < fisher(1) / 10


@pytest.mark.parametrize("which", ["none in a", "all in b", "empty b", "few subjects"])
def test_clustered_test_without_a_finite_estimate_says_so(which: str) -> None:
    y, in_a, subject = _clustered_study(2)
    if which == "none in a":
        y = np.where(in_a, 0, y)
    elif which == "all in b":
        y = np.where(in_a, y, 1)
    elif which == "empty b":
        in_a = np.ones_like(in_a)
    else:  # a pilot study: the sandwich would give p-values far too small
        subject = subject % (clustered.MIN_SUBJECTS - 1)
    res = clustered.compare_clustered(y, in_a, subject)
    assert math.isnan(res.p_value) and math.isnan(res.odds_ratio)
    assert res.note.startswith("empty group" if which == "empty b" else "not estimable")
