"""Statistics for the report: Table 3 (proportions), Figs 12-13 (questionnaires), Fig. 14 (EEG).

Pure functions on pandas DataFrames. Each returns a small frozen dataclass or a DataFrame that
a report can print, and each docstring states its method so the report can quote it.

Input conventions
-----------------
Ratings (one row per rated interaction) have the columns ``subject_id``, ``algorithm``
(``sc``/``nosc``/``rss``), ``speed_bin`` and, for the group model, ``group``; the scores are
either one column per item (wide: ``safe``, ``comfortable``, ...) or the two columns ``item``
and ``score`` (long). Items are analysed on their raw 0-10 scale: ``worried`` and ``confused``
are negatively keyed (higher is worse) and are NOT reverse-coded here; use
:func:`reverse_code` before building composites.

Inference in the mixed models is Wald z / chi-square from statsmodels ``MixedLM`` (REML),
without Satterthwaite or Kenward-Roger degrees of freedom, so p-values are mildly liberal with
24 subjects. Confidence intervals are 95 % Wald intervals unless stated.
"""

from __future__ import annotations

import itertools
import math
import warnings
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
import pandas as pd
import patsy
from scipy import stats as sps
from scipy.stats.contingency import odds_ratio as _scipy_odds_ratio
from statsmodels.regression.mixed_linear_model import MixedLM

from scpipeline.contract import questionnaire, vocabulary

_Z975 = float(sps.norm.ppf(0.975))

AGREEMENT_RULE = (
    "A data group is one (subject, algorithm) cell with both questionnaire and EEG data. "
    "Questionnaire valence = mean of the items comfortable, satisfied, relaxed and happy in the "
    "cell (item means over the cell's interactions, then averaged over the 4 items) minus the "
    "subject's mean of that quantity over its data groups. EEG valence = mean over bands (theta, "
    "alpha, beta) and channels (Fz, Cz) of the cell's mean log power ratio "
    "lr = 10*log10(P_int/P_base) minus the subject's mean over its data groups (band power rises "
    "with positive emotion, Cao). A group agrees when both valences have the same sign; groups "
    "where either valence is exactly 0 or missing are excluded. Rate = n_agree / n_groups."
)


# --------------------------------------------------------------------------------------------
# Descriptives
# --------------------------------------------------------------------------------------------


def mean_ci(x: Iterable[float], conf: float = 0.95) -> tuple[float, float, float, int]:
    """Mean and t-based confidence interval: ``(mean, lo, hi, n)``.

    Method: NaNs are dropped; ``mean +- t_{(1+conf)/2, n-1} * sd / sqrt(n)`` with the sample
    standard deviation (ddof=1). ``n == 0`` gives all NaN; ``n == 1`` gives NaN bounds.
    """
    a = np.asarray(list(x) if not isinstance(x, np.ndarray | pd.Series) else x, dtype=float)
    a = a[np.isfinite(a)]
    n = int(a.size)
    if n == 0:
        return (math.nan, math.nan, math.nan, 0)
    m = float(a.mean())
    if n < 2:
        return (m, math.nan, math.nan, n)
    half = float(sps.t.ppf(0.5 + conf / 2.0, n - 1)) * float(a.std(ddof=1)) / math.sqrt(n)
    return (m, m - half, m + half, n)


def reverse_code(
    df: pd.DataFrame, items: Sequence[str] = questionnaire.NEGATIVE_ITEMS
) -> pd.DataFrame:
    """Return a copy with the negatively keyed item columns replaced by ``10 - score``."""
    out = df.copy()
    for it in items:
        if it in out.columns:
            out[it] = 10.0 - out[it].astype(float)
    return out


# --------------------------------------------------------------------------------------------
# Proportions (Table 3)
# --------------------------------------------------------------------------------------------


def wilson_interval(k: int, n: int, conf: float = 0.95) -> tuple[float, float]:
    """Wilson score interval for a binomial proportion ``k / n``.

    Method: with ``z = Phi^-1((1+conf)/2)`` and ``p = k/n``,
    ``(p + z^2/(2n) -+ z sqrt(p(1-p)/n + z^2/(4n^2))) / (1 + z^2/n)``, clipped to [0, 1].
    Unlike the Wald interval it stays inside [0, 1] and is not degenerate at ``k = 0``
    (e.g. 0 danger cases out of 32). ``n = 0`` gives ``(nan, nan)``.
    """
    if n < 0 or k < 0 or k > n:
        raise ValueError(f"need 0 <= k <= n, got k={k}, n={n}")
    if n == 0:
        return (math.nan, math.nan)
    z = float(sps.norm.ppf(0.5 + conf / 2.0))
    p = k / n
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2.0 * n)) / denom
    half = z * math.sqrt(p * (1.0 - p) / n + z * z / (4.0 * n * n)) / denom
    return (max(0.0, centre - half), min(1.0, centre + half))


@dataclass(frozen=True)
class ExactTest:
    """Two-proportion exact test (``compare_proportions``)."""

    method: str  # "fisher" or "boschloo"
    k1: int
    n1: int
    k2: int
    n2: int
    p1: float
    p2: float
    p_value: float  # two-sided
    statistic: float  # Fisher: sample odds ratio (scipy); Boschloo: its statistic
    odds_ratio: float  # conditional MLE odds ratio (group 1 vs group 2)
    odds_ratio_ci: tuple[float, float]  # exact conditional 95 % CI of that odds ratio
    sample_odds_ratio: float  # (k1 (n2-k2)) / ((n1-k1) k2), inf/0/nan with zero cells
    odds_ratio_kind: str
    description: str


def compare_proportions(
    k1: int,
    n1: int,
    k2: int,
    n2: int,
    *,
    method: Literal["fisher", "boschloo"] = "fisher",
) -> ExactTest:
    """Compare two proportions ``k1/n1`` and ``k2/n2`` with an exact two-sided test.

    Table ``[[k1, n1-k1], [k2, n2-k2]]``.

    - ``method="fisher"`` (default): ``scipy.stats.fisher_exact``. It conditions on both margins
      (the total number of events), so it is exact for any counts, including the zero cells
      of Table 3 (0 danger cases), where chi-square and Wald tests are invalid; because the
      conditional null distribution is discrete, it is conservative (true size below alpha).
    - ``method="boschloo"``: ``scipy.stats.boschloo_exact``, an unconditional exact test (it
      maximises over the nuisance proportion, using Fisher's p as its statistic). It is
      uniformly more powerful than Fisher's test and better suited when only the row totals
      (n1, n2) are fixed by design, as here; it is slower.

    The odds ratio reported is the conditional maximum-likelihood estimate (the one belonging to
    Fisher's test, ``scipy.stats.contingency.odds_ratio(kind="conditional")``) with its exact
    conditional 95 % CI; the sample odds ratio is reported alongside (scipy's Fisher
    ``statistic`` is the sample odds ratio).
    """
    for k, n in ((k1, n1), (k2, n2)):
        if n < 0 or k < 0 or k > n:
            raise ValueError(f"need 0 <= k <= n, got k={k}, n={n}")
    table = np.array([[k1, n1 - k1], [k2, n2 - k2]], dtype=np.int64)
    p1 = k1 / n1 if n1 else math.nan
    p2 = k2 / n2 if n2 else math.nan
    num, den = k1 * (n2 - k2), (n1 - k1) * k2
    sample_or = num / den if den else (math.inf if num else math.nan)
    kind = "conditional MLE (Fisher noncentral hypergeometric)"
    if n1 == 0 or n2 == 0:
        return ExactTest(
            method, k1, n1, k2, n2, p1, p2, math.nan, math.nan, math.nan, (math.nan, math.nan),
            sample_or, kind, "empty group: no test",
        )  # fmt: skip
    if table.sum(axis=0).min() == 0:
        # a zero column margin (no events at all, or all events): no information
        cond_or, ci = math.nan, (math.nan, math.nan)
    else:
        res_or = _scipy_odds_ratio(table, kind="conditional")
        ci_obj = res_or.confidence_interval(confidence_level=0.95)
        cond_or, ci = float(res_or.statistic), (float(ci_obj.low), float(ci_obj.high))
    if method == "fisher":
        stat, p = sps.fisher_exact(table, alternative="two-sided")
        desc = "Fisher's exact test, two-sided (conditional on both margins)"
    elif method == "boschloo":
        res = sps.boschloo_exact(table, alternative="two-sided")
        stat, p = res.statistic, res.pvalue
        desc = "Boschloo's unconditional exact test, two-sided"
    else:
        raise ValueError(f"unknown method {method!r}")
    return ExactTest(
        method, k1, n1, k2, n2, p1, p2, float(p), float(stat), cond_or, ci, sample_or, kind, desc
    )


# --------------------------------------------------------------------------------------------
# Multiplicity
# --------------------------------------------------------------------------------------------


def _adjust(pvals: Iterable[float] | np.ndarray, method: str) -> np.ndarray:
    """Holm (step-down) or Benjamini-Hochberg (step-up) adjustment of the finite p-values.

    The same formulas as statsmodels' ``multipletests(method="holm" | "fdr_bh")`` (the tests
    compare them), written out because that call costs tens of milliseconds each and the
    report makes about a hundred.
    """
    p = np.asarray(list(pvals) if not isinstance(pvals, np.ndarray) else pvals, dtype=float)
    out = np.full(p.shape, np.nan)
    mask = np.isfinite(p)
    m = int(mask.sum())
    if not m:
        return out
    x = p[mask]
    order = np.argsort(x, kind="stable")
    ranked = x[order]
    if method == "holm":
        adj = np.maximum.accumulate((m - np.arange(m)) * ranked)
    elif method == "fdr_bh":
        adj = np.minimum.accumulate(m / np.arange(m, 0, -1) * ranked[::-1])[::-1]
    else:
        raise ValueError(f"unknown adjustment {method!r}")
    res = np.empty(m)
    res[order] = np.minimum(adj, 1.0)
    out[mask] = res
    return out


def holm(pvals: Iterable[float] | np.ndarray) -> np.ndarray:
    """Holm step-down adjusted p-values (FWER): ``max_{j<=i} (m - j + 1) p_(j)``, capped at 1.

    NaN p-values are passed through as NaN and do not count towards the number of tests.
    (statsmodels' ``multipletests`` defaults to "hs", Holm-Sidak; this is plain Holm.)
    """
    return _adjust(pvals, "holm")


def bh(pvals: Iterable[float] | np.ndarray) -> np.ndarray:
    """Benjamini-Hochberg adjusted p-values (FDR): ``min_{j>=i} m p_(j) / j``, capped at 1.

    NaN p-values are passed through as NaN and do not count towards the number of tests.
    """
    return _adjust(pvals, "fdr_bh")


# --------------------------------------------------------------------------------------------
# Mixed-model machinery
# --------------------------------------------------------------------------------------------


def _order_levels(values: Iterable[Any], preferred: Sequence[str]) -> list[str]:
    present = {str(v) for v in values}
    first = [p for p in preferred if p in present]
    return first + sorted(present - set(first))


def _item_frame(
    df: pd.DataFrame, item: str, columns: Sequence[str], subject: str = "subject_id"
) -> pd.DataFrame:
    """Rows for one item with a ``score`` column (wide or long input), NaNs dropped."""
    if item in df.columns:
        d = df[[subject, *columns]].copy()
        d["score"] = pd.to_numeric(df[item], errors="coerce").astype(float)
    elif {"item", "score"} <= set(df.columns):
        sel = df[df["item"] == item]
        d = sel[[subject, *columns]].copy()
        d["score"] = pd.to_numeric(sel["score"], errors="coerce").astype(float)
    else:
        raise KeyError(f"item {item!r} is neither a column nor a value of an 'item' column")
    d = d.dropna()
    d[subject] = d[subject].astype(str)
    for c in columns:
        d[c] = d[c].astype(str)
    if d.empty:
        raise ValueError(f"no non-missing scores for item {item!r}")
    return d.reset_index(drop=True)


@dataclass(frozen=True)
class _Fit:
    params: np.ndarray
    cov: np.ndarray
    names: list[str]
    design_info: Any
    converged: bool
    optimizer: str
    warnings: tuple[str, ...]
    group_var: float
    resid_var: float


def _fit_mixed(data: pd.DataFrame, rhs: str, subject: str) -> _Fit:
    """REML random-intercept fit of ``score ~ rhs``; retry with lbfgs if not converged."""
    X = patsy.dmatrix(rhs, data, return_type="dataframe")
    y = data["score"].to_numpy(dtype=float)
    model = MixedLM(y, X, groups=data[subject].to_numpy())
    msgs: list[str] = []
    res: Any = None
    optimizer = "statsmodels default (bfgs with built-in fallbacks)"
    with warnings.catch_warnings(record=True) as rec:
        warnings.simplefilter("always")
        try:
            res = model.fit(reml=True)
        except (np.linalg.LinAlgError, ValueError) as exc:
            msgs.append(f"default fit failed: {exc}")
    msgs += [str(w.message) for w in rec]
    if res is None or not bool(res.converged):
        with warnings.catch_warnings(record=True) as rec:
            warnings.simplefilter("always")
            res2 = model.fit(reml=True, method=["lbfgs"])
        msgs += [str(w.message) for w in rec]
        msgs.append("refitted with method=['lbfgs']")
        res, optimizer = res2, "lbfgs (retry)"
    k = X.shape[1]
    cov = np.asarray(res.cov_params(), dtype=float)[:k, :k]
    cov_re = np.asarray(res.cov_re, dtype=float)
    return _Fit(
        params=np.asarray(res.fe_params, dtype=float),
        cov=cov,
        names=list(X.columns),
        design_info=X.design_info,
        converged=bool(res.converged),
        optimizer=optimizer,
        warnings=tuple(dict.fromkeys(msgs)),
        group_var=float(cov_re[0, 0]) if cov_re.size else math.nan,
        resid_var=float(res.scale),
    )


def _full_rank(data: pd.DataFrame, rhs: str) -> bool:
    X = np.asarray(patsy.dmatrix(rhs, data))
    return bool(np.linalg.matrix_rank(X) == X.shape[1])


def _rows(fit: _Fit, grid: pd.DataFrame) -> np.ndarray:
    return np.asarray(patsy.build_design_matrices([fit.design_info], grid)[0], dtype=float)


def _wald(fit: _Fit, L: np.ndarray) -> tuple[float, int, float]:
    """Wald chi-square of ``L beta = 0``: ``(chi2, df, p)``; df = rank of ``L V L'``."""
    if L.size == 0:
        return (math.nan, 0, math.nan)
    est = L @ fit.params
    V = L @ fit.cov @ L.T
    dfree = int(np.linalg.matrix_rank(V))
    if dfree == 0:
        return (math.nan, 0, math.nan)
    chi2 = float(est @ np.linalg.pinv(V) @ est)
    return (chi2, dfree, float(sps.chi2.sf(chi2, dfree)))


def _contrast_rows(
    fit: _Fit, vectors: Mapping[str, np.ndarray], levels: Sequence[str]
) -> pd.DataFrame:
    """Pairwise differences ``a - b`` of linear combinations, Wald z, Holm within the frame."""
    out = []
    for a, b in itertools.combinations(levels, 2):
        if a not in vectors or b not in vectors:
            out.append((a, b, f"{a}-{b}", math.nan, math.nan, math.nan, math.nan))
            continue
        L = vectors[a] - vectors[b]
        est = float(L @ fit.params)
        se = float(math.sqrt(max(float(L @ fit.cov @ L), 0.0)))
        z = est / se if se > 0 else math.nan
        p = float(2.0 * sps.norm.sf(abs(z))) if np.isfinite(z) else math.nan
        out.append((a, b, f"{a}-{b}", est, se, z, p))
    res = pd.DataFrame(out, columns=["a", "b", "contrast", "estimate", "se", "z", "p"])
    res["p_holm"] = holm(res["p"].to_numpy())
    return res


def _emm_frame(fit: _Fit, vectors: Mapping[str, np.ndarray], label: str) -> pd.DataFrame:
    rows = []
    for lev, L in vectors.items():
        m = float(L @ fit.params)
        se = float(math.sqrt(max(float(L @ fit.cov @ L), 0.0)))
        rows.append((lev, m, se, m - _Z975 * se, m + _Z975 * se))
    return pd.DataFrame(rows, columns=[label, "emm", "se", "ci_low", "ci_high"])


# --------------------------------------------------------------------------------------------
# Primary analysis per item (Fig. 12)
# --------------------------------------------------------------------------------------------

LMM_METHOD = (
    "Linear mixed model per item, score ~ C(algorithm, Sum) * C(speed_bin, Sum) with a random "
    "intercept per subject (statsmodels MixedLM, REML; refitted with L-BFGS if not converged). "
    "If the interaction design is rank-deficient (an empty algorithm x speed-bin cell) the "
    "interaction is dropped and the additive model is used. Estimated marginal means (EMM) per "
    "algorithm = fixed-effect predictions averaged with equal weights over the speed bins "
    "present, SE from the fixed-effect covariance, 95 % Wald CI. Omnibus algorithm test = Wald "
    "chi-square that all EMMs are equal (df = k - 1; identical to the sum-coded main-effect "
    "test). Pairwise EMM differences: Wald z, Holm-adjusted within the item; across items the "
    "omnibus p-values are BH-adjusted. No small-sample df correction (mildly liberal)."
)


@dataclass(frozen=True)
class ItemModel:
    """Result of :func:`item_lmm`."""

    item: str
    formula: str
    n_obs: int
    n_subjects: int
    levels: tuple[str, ...]  # algorithms, in report order
    bins: tuple[str, ...]  # speed bins averaged over
    interaction_dropped: bool
    converged: bool
    optimizer: str
    warnings: tuple[str, ...]
    notes: tuple[str, ...]
    chi2: float  # omnibus algorithm main effect
    df: int
    p_value: float
    interaction_chi2: float  # algorithm x speed bin (NaN when dropped)
    interaction_df: int
    interaction_p: float
    emm: pd.DataFrame  # algorithm, emm, se, ci_low, ci_high
    contrasts: pd.DataFrame  # a, b, contrast, estimate, se, z, p, p_holm
    group_var: float  # random-intercept variance
    resid_var: float
    method: str = field(default=LMM_METHOD)


def _item_design(d: pd.DataFrame, bins: Sequence[str], by: str) -> tuple[str, bool, list[str]]:
    """The fixed effects of :func:`item_lmm`: ``(rhs, interaction dropped, notes)``.

    The interaction model if its design has full rank; else the additive one (an empty
    algorithm x bin cell), or the algorithm alone with a single speed bin.
    """
    notes: list[str] = []
    a_term, b_term = "C(algorithm, Sum)", "C(speed_bin, Sum)"
    if len(bins) < 2:
        rhs = a_term
        notes.append(f"only one {by} level: {by} left out of the model")
        dropped = True
    elif _full_rank(d, f"{a_term} * {b_term}"):
        rhs, dropped = f"{a_term} * {b_term}", False
    else:
        rhs, dropped = f"{a_term} + {b_term}", True
        present = d.groupby(["algorithm", "speed_bin"], observed=False).size()
        empty = [f"{a}/{b}" for (a, b), n in present.items() if n == 0]
        notes.append(
            "interaction design rank-deficient (empty cells: "
            + ", ".join(empty)
            + "); interaction term dropped, additive model used"
        )
    return rhs, dropped, notes


def _interaction_wald(fit: _Fit) -> tuple[float, int, float]:
    """Wald test that every interaction coefficient (a ``:`` term) is zero."""
    idx = [i for i, n in enumerate(fit.names) if ":" in n]
    Li = np.zeros((len(idx), len(fit.names)))
    for r, i in enumerate(idx):
        Li[r, i] = 1.0
    return _wald(fit, Li)


def item_lmm(
    df: pd.DataFrame,
    item: str,
    *,
    within: str = "algorithm",
    by: str = "speed_bin",
    subject: str = "subject_id",
) -> ItemModel:
    """Primary analysis of one questionnaire item (see ``LMM_METHOD``, stored in ``.method``).

    ``score ~ C(within, Sum) * C(by, Sum) + (1 | subject)``, REML. Warnings raised while fitting
    are captured and returned (``.warnings``) together with ``.converged``; a non-converged fit
    is retried with ``method=["lbfgs"]``. Missing cells: a subject without some algorithm is
    simply unbalanced (the model uses every rating); an empty algorithm x bin cell makes the
    interaction model rank-deficient, so the interaction is dropped and a note says so.
    Speed bins with a single level are left out of the model.
    """
    d = _item_frame(df, item, [within, by], subject).rename(
        columns={within: "algorithm", by: "speed_bin"}
    )
    levels = _order_levels(d["algorithm"], vocabulary.DISPLAY_ORDER)
    bins = _order_levels(d["speed_bin"], vocabulary.SPEED_BINS)
    if len(levels) < 2:
        raise ValueError(f"item {item!r}: need at least 2 algorithms, got {levels}")
    d["algorithm"] = pd.Categorical(d["algorithm"], categories=levels)
    d["speed_bin"] = pd.Categorical(d["speed_bin"], categories=bins)
    rhs, dropped, notes = _item_design(d, bins, by)
    n_per = d.groupby(subject)["algorithm"].nunique()
    incomplete = sorted(n_per[n_per < len(levels)].index)
    if incomplete:
        notes.append(f"subjects missing some {within}: {', '.join(incomplete)} (kept)")
    fit = _fit_mixed(d, rhs, subject)

    grid = pd.DataFrame([(a, b) for a in levels for b in bins], columns=["algorithm", "speed_bin"])
    G = _rows(fit, grid)
    nb = len(bins)
    vec = {a: G[i * nb : (i + 1) * nb].mean(axis=0) for i, a in enumerate(levels)}
    L = np.array([vec[a] - vec[levels[-1]] for a in levels[:-1]])
    chi2, dfree, p = _wald(fit, L)
    ichi2, idf, ip = (math.nan, 0, math.nan) if dropped else _interaction_wald(fit)
    formula = f"score ~ {rhs}".replace("algorithm", within).replace("speed_bin", by)
    return ItemModel(
        item=item,
        formula=formula + f" + (1 | {subject}), REML",
        n_obs=len(d),
        n_subjects=int(d[subject].nunique()),
        levels=tuple(levels),
        bins=tuple(bins),
        interaction_dropped=dropped,
        converged=fit.converged,
        optimizer=fit.optimizer,
        warnings=fit.warnings,
        notes=tuple(notes),
        chi2=chi2,
        df=dfree,
        p_value=p,
        interaction_chi2=ichi2,
        interaction_df=idf,
        interaction_p=ip,
        emm=_emm_frame(fit, vec, "algorithm"),
        contrasts=_contrast_rows(fit, vec, levels),
        group_var=fit.group_var,
        resid_var=fit.resid_var,
    )


def items_lmm(
    df: pd.DataFrame,
    items: Sequence[str] = questionnaire.ITEMS,
    *,
    within: str = "algorithm",
    by: str = "speed_bin",
    subject: str = "subject_id",
) -> pd.DataFrame:
    """Run :func:`item_lmm` for every item; one row per item x pairwise contrast.

    Multiplicity (kept simple): contrasts are Holm-adjusted within each item (``p_holm``, 3
    pairs); the omnibus algorithm tests are BH-adjusted across the items (``p_omnibus_bh``).
    Columns: item, chi2, df, p_omnibus, p_omnibus_bh, interaction_p, contrast, a, b, emm_a,
    emm_b, estimate, se, z, p, p_holm, n_obs, n_subjects, converged, interaction_dropped,
    warnings, notes.
    """
    frames = []
    for it in items:
        m = item_lmm(df, it, within=within, by=by, subject=subject)
        c = m.contrasts.copy()
        emm = dict(zip(m.emm["algorithm"], m.emm["emm"], strict=True))
        c.insert(0, "item", it)
        c.insert(1, "chi2", m.chi2)
        c.insert(2, "df", m.df)
        c.insert(3, "p_omnibus", m.p_value)
        c.insert(4, "interaction_p", m.interaction_p)
        c["emm_a"] = c["a"].map(emm)
        c["emm_b"] = c["b"].map(emm)
        c["n_obs"] = m.n_obs
        c["n_subjects"] = m.n_subjects
        c["converged"] = m.converged
        c["interaction_dropped"] = m.interaction_dropped
        c["warnings"] = "; ".join(m.warnings)
        c["notes"] = "; ".join(m.notes)
        frames.append(c)
    out = pd.concat(frames, ignore_index=True)
    omni = out.drop_duplicates("item")[["item", "p_omnibus"]]
    adj = dict(zip(omni["item"], bh(omni["p_omnibus"].to_numpy()), strict=True))
    out.insert(4, "p_omnibus_bh", out["item"].map(adj))
    cols = [
        "item", "chi2", "df", "p_omnibus", "p_omnibus_bh", "interaction_p", "contrast", "a", "b",
        "emm_a", "emm_b", "estimate", "se", "z", "p", "p_holm", "n_obs", "n_subjects",
        "converged", "interaction_dropped", "warnings", "notes",
    ]  # fmt: skip
    return out[cols]


BY_BIN_METHOD = (
    "Descriptives: each subject's ratings are first averaged within an algorithm x speed-bin "
    "cell, then mean and t-based 95 % CI across subjects (df = n_subjects - 1). Simple effects: "
    "the interaction model fitted in its cell-means parameterisation score ~ 0 + C(cell) with a "
    "random intercept per subject (REML; the same model as C(algorithm, Sum) * C(speed_bin, Sum) "
    "when all cells are present, and still estimable when some are empty); pairwise differences "
    "between algorithms within each bin, Wald z, Holm-adjusted within item x bin."
)


@dataclass(frozen=True)
class BinAnalysis:
    """Result of :func:`item_by_bin`."""

    item: str
    descriptives: pd.DataFrame  # algorithm, speed_bin, n_subjects, n_obs, mean, ci_low, ci_high
    simple_effects: pd.DataFrame  # speed_bin, a, b, contrast, estimate, se, z, p, p_holm
    converged: bool
    optimizer: str
    warnings: tuple[str, ...]
    notes: tuple[str, ...]
    method: str = field(default=BY_BIN_METHOD)


def item_by_bin(
    df: pd.DataFrame,
    item: str,
    *,
    within: str = "algorithm",
    by: str = "speed_bin",
    subject: str = "subject_id",
) -> BinAnalysis:
    """Per-speed-bin means and simple algorithm effects for one item (Fig. 12).

    See ``BY_BIN_METHOD`` (stored in ``.method``). Pairs where an algorithm has no data in
    the bin get NaN.
    """
    d = _item_frame(df, item, [within, by], subject).rename(
        columns={within: "algorithm", by: "speed_bin"}
    )
    levels = _order_levels(d["algorithm"], vocabulary.DISPLAY_ORDER)
    bins = _order_levels(d["speed_bin"], vocabulary.SPEED_BINS)
    subj_means = d.groupby([subject, "algorithm", "speed_bin"], as_index=False)["score"].mean()
    desc = []
    for b in bins:
        for a in levels:
            sel = subj_means[(subj_means["algorithm"] == a) & (subj_means["speed_bin"] == b)]
            n_obs = int(((d["algorithm"] == a) & (d["speed_bin"] == b)).sum())
            m, lo, hi, n = mean_ci(sel["score"].to_numpy())
            desc.append((a, b, n, n_obs, m, lo, hi))
    descriptives = pd.DataFrame(
        desc, columns=["algorithm", "speed_bin", "n_subjects", "n_obs", "mean", "ci_low", "ci_high"]
    )
    cells = [f"{a}|{b}" for b in bins for a in levels]
    d["cell"] = d["algorithm"] + "|" + d["speed_bin"]
    present = [c for c in cells if c in set(d["cell"])]
    notes = [f"empty cells: {', '.join(c for c in cells if c not in present)}"] * (
        len(present) < len(cells)
    )
    d["cell"] = pd.Categorical(d["cell"], categories=present)
    fit = _fit_mixed(d, "0 + C(cell)", subject)
    G = _rows(fit, pd.DataFrame({"cell": present}))
    frames = []
    for b in bins:
        vec = {a: G[present.index(f"{a}|{b}")] for a in levels if f"{a}|{b}" in present}
        c = _contrast_rows(fit, vec, levels)
        c.insert(0, "speed_bin", b)
        frames.append(c)
    return BinAnalysis(
        item=item,
        descriptives=descriptives,
        simple_effects=pd.concat(frames, ignore_index=True),
        converged=fit.converged,
        optimizer=fit.optimizer,
        warnings=fit.warnings,
        notes=tuple(notes),
    )


# --------------------------------------------------------------------------------------------
# Group A / B (Fig. 13)
# --------------------------------------------------------------------------------------------

GROUP_METHOD = (
    "Linear mixed model score ~ C(algorithm, Sum) * C(group, Sum) + C(speed_bin, Sum) with a "
    "random intercept per subject (REML). The judgement on whether the groups differ is the "
    "Wald chi-square of the algorithm x group interaction (df = (k-1)(g-1)), with per-pair "
    "difference-of-differences contrasts; 'significant in group A but not in group B' is not "
    "evidence of a group difference (with 10-14 subjects per group, power is low). Per-group "
    "simple algorithm effects: EMMs per algorithm within each group (averaged over speed bins), "
    "a per-group omnibus Wald test and pairwise differences Holm-adjusted within the group."
)


@dataclass(frozen=True)
class GroupModel:
    """Result of :func:`item_group_lmm`."""

    item: str
    formula: str
    n_obs: int
    n_subjects: dict[str, int]  # per group
    interaction_dropped: bool
    interaction_chi2: float
    interaction_df: int
    interaction_p: float
    interaction_contrasts: pd.DataFrame  # a, b, contrast, estimate (diff in g1 - diff in g2), ...
    emm: pd.DataFrame  # algorithm, group, emm, se, ci_low, ci_high
    group_omnibus: pd.DataFrame  # group, chi2, df, p
    simple_effects: pd.DataFrame  # group, a, b, contrast, estimate, se, z, p, p_holm
    converged: bool
    optimizer: str
    warnings: tuple[str, ...]
    notes: tuple[str, ...]
    method: str = field(default=GROUP_METHOD)


def _group_emm(fit: _Fit, vec: Mapping[tuple[str, str], np.ndarray]) -> pd.DataFrame:
    """EMM per (algorithm, group) with its SE and 95 % Wald CI."""
    emm_rows = []
    for (a, g), L in vec.items():
        m = float(L @ fit.params)
        se = math.sqrt(max(float(L @ fit.cov @ L), 0.0))
        emm_rows.append((a, g, m, se, m - _Z975 * se, m + _Z975 * se))
    return pd.DataFrame(emm_rows, columns=["algorithm", "group", "emm", "se", "ci_low", "ci_high"])


def _group_interaction(
    fit: _Fit,
    vec: Mapping[tuple[str, str], np.ndarray],
    levels: Sequence[str],
    glev: Sequence[str],
) -> tuple[float, int, float, pd.DataFrame]:
    """The algorithm x group Wald test ``(chi2, df, p)`` and the per-pair
    difference-of-differences contrasts (first group minus the last)."""
    ref_a, ref_g = levels[-1], glev[-1]
    Li = np.array(
        [
            (vec[(a, g)] - vec[(ref_a, g)]) - (vec[(a, ref_g)] - vec[(ref_a, ref_g)])
            for a in levels[:-1]
            for g in glev[:-1]
        ]
    )
    ichi2, idf, ip = _wald(fit, Li)
    g1 = glev[0]
    dod = {a: vec[(a, g1)] - vec[(a, ref_g)] for a in levels}
    inter = _contrast_rows(fit, dod, levels)
    inter["contrast"] = inter["contrast"] + f" ({g1} minus {ref_g})"
    return ichi2, idf, ip, inter


def _group_simple_effects(
    fit: _Fit,
    vec: Mapping[tuple[str, str], np.ndarray],
    levels: Sequence[str],
    glev: Sequence[str],
) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Within each group: the omnibus algorithm test and the pairwise contrasts."""
    ref_a = levels[-1]
    omni, simple = [], []
    for g in glev:
        gv = {a: vec[(a, g)] for a in levels}
        L = np.array([gv[a] - gv[ref_a] for a in levels[:-1]])
        omni.append((g, *_wald(fit, L)))
        c = _contrast_rows(fit, gv, levels)
        c.insert(0, "group", g)
        simple.append(c)
    return (
        pd.DataFrame(omni, columns=["group", "chi2", "df", "p"]),
        pd.concat(simple, ignore_index=True),
    )


def item_group_lmm(
    df: pd.DataFrame,
    item: str,
    *,
    within: str = "algorithm",
    group: str = "group",
    by: str = "speed_bin",
    subject: str = "subject_id",
    groups: Mapping[str, str] | None = None,
) -> GroupModel:
    """Group A vs B analysis of one item (Fig. 13); see ``GROUP_METHOD`` (``.method``).

    The group is taken from ``df[group]`` or, if ``groups`` is given, mapped from the subject
    id. If the algorithm x group design is rank-deficient (a group never saw some algorithm)
    the interaction is dropped (test NaN) and a note says so.
    """
    src = df.copy()
    if groups is not None:
        src[group] = src[subject].astype(str).map(dict(groups))
    d = _item_frame(src, item, [within, group, by], subject).rename(
        columns={within: "algorithm", group: "group", by: "speed_bin"}
    )
    levels = _order_levels(d["algorithm"], vocabulary.DISPLAY_ORDER)
    glev = _order_levels(d["group"], ())
    bins = _order_levels(d["speed_bin"], vocabulary.SPEED_BINS)
    if len(glev) < 2:
        raise ValueError(f"need two groups, got {glev}")
    d["algorithm"] = pd.Categorical(d["algorithm"], categories=levels)
    d["group"] = pd.Categorical(d["group"], categories=glev)
    d["speed_bin"] = pd.Categorical(d["speed_bin"], categories=bins)
    notes: list[str] = []
    sp = " + C(speed_bin, Sum)" if len(bins) > 1 else ""
    rhs = f"C(algorithm, Sum) * C(group, Sum){sp}"
    dropped = False
    if not _full_rank(d, rhs):
        rhs, dropped = f"C(algorithm, Sum) + C(group, Sum){sp}", True
        notes.append("algorithm x group design rank-deficient: interaction dropped")
    fit = _fit_mixed(d, rhs, subject)
    grid = pd.DataFrame(
        [(a, g, b) for a in levels for g in glev for b in bins],
        columns=["algorithm", "group", "speed_bin"],
    )
    G = _rows(fit, grid)
    nb = len(bins)
    vec: dict[tuple[str, str], np.ndarray] = {}
    i = 0
    for a in levels:
        for g in glev:
            vec[(a, g)] = G[i : i + nb].mean(axis=0)
            i += nb
    emm = _group_emm(fit, vec)
    if dropped:
        ichi2, idf, ip = math.nan, 0, math.nan
        inter = pd.DataFrame(columns=["a", "b", "contrast", "estimate", "se", "z", "p", "p_holm"])
    else:
        ichi2, idf, ip, inter = _group_interaction(fit, vec, levels, glev)
    omni, simple = _group_simple_effects(fit, vec, levels, glev)
    n_subj = {str(g): int(d.loc[d["group"] == g, subject].nunique()) for g in glev}
    return GroupModel(
        item=item,
        formula=f"score ~ {rhs} + (1 | {subject}), REML",
        n_obs=len(d),
        n_subjects=n_subj,
        interaction_dropped=dropped,
        interaction_chi2=ichi2,
        interaction_df=idf,
        interaction_p=ip,
        interaction_contrasts=inter,
        emm=emm,
        group_omnibus=omni,
        simple_effects=simple,
        converged=fit.converged,
        optimizer=fit.optimizer,
        warnings=fit.warnings,
        notes=tuple(notes),
    )


# --------------------------------------------------------------------------------------------
# Non-parametric robustness
# --------------------------------------------------------------------------------------------

RANK_METHOD = (
    "Per-subject mean score per algorithm; subjects missing any algorithm are dropped (listwise, "
    "counted). Friedman chi-square (scipy.stats.friedmanchisquare, tie-corrected) with Kendall's "
    "W = Q / (n (k - 1)). Pairwise Wilcoxon signed-rank tests (scipy.stats.wilcoxon, "
    "zero_method='wilcox' (zero differences dropped), correction=False, method='auto': exact "
    "null distribution when n <= 50 without ties or zeros; with ties/zeros a permutation p for "
    "n <= 13, else the tie-adjusted normal approximation), Holm-adjusted over the pairs. Effect "
    "size: matched-pairs rank-biserial r = (R+ - R-) / (R+ + R-) on the non-zero differences "
    "a - b (positive: a scores higher)."
)


@dataclass(frozen=True)
class RankTests:
    """Result of :func:`rank_tests`."""

    item: str
    levels: tuple[str, ...]
    n_used: int
    n_dropped: int
    dropped_subjects: tuple[str, ...]
    friedman_q: float
    friedman_p: float
    kendall_w: float
    pairwise: pd.DataFrame  # a, b, contrast, n, n_nonzero, median_diff, w_stat, p, p_method,
    # rank_biserial, p_holm
    subject_means: pd.DataFrame  # wide: subject x algorithm (complete subjects)
    method: str = field(default=RANK_METHOD)


def rank_biserial(x: Sequence[float] | np.ndarray, y: Sequence[float] | np.ndarray) -> float:
    """Matched-pairs rank-biserial correlation of ``x - y``: ``(R+ - R-) / (R+ + R-)``.

    Zero differences are dropped (as with ``zero_method="wilcox"``); ranks of ``|d|`` use
    average ranks for ties. NaN if all differences are zero.
    """
    dd = np.asarray(x, dtype=float) - np.asarray(y, dtype=float)
    dd = dd[np.isfinite(dd) & (dd != 0)]
    if dd.size == 0:
        return math.nan
    r = sps.rankdata(np.abs(dd))
    rp, rn = float(r[dd > 0].sum()), float(r[dd < 0].sum())
    return (rp - rn) / (rp + rn)


def _wilcoxon_method_used(dd: np.ndarray) -> str:
    nz = dd[dd != 0]
    has_ties = np.unique(np.abs(nz)).size < nz.size
    has_zeros = nz.size < dd.size
    n = dd.size
    if not (has_ties or has_zeros):
        return "exact" if n <= 50 else "asymptotic"
    return "permutation" if n <= 13 else "asymptotic"


def rank_tests(
    df: pd.DataFrame,
    item: str,
    *,
    within: str = "algorithm",
    subject: str = "subject_id",
) -> RankTests:
    """Non-parametric robustness check for one item; see ``RANK_METHOD`` (``.method``)."""
    d = _item_frame(df, item, [within], subject)
    levels = _order_levels(d[within], vocabulary.DISPLAY_ORDER)
    wide = d.pivot_table(index=subject, columns=within, values="score", aggfunc="mean")
    wide = wide.reindex(columns=levels)
    complete = wide.dropna()
    dropped = tuple(sorted(set(wide.index) - set(complete.index)))
    n, k = len(complete), len(levels)
    if k >= 3 and n >= 2:
        q, pq = sps.friedmanchisquare(*[complete[a].to_numpy() for a in levels])
        q, pq = float(q), float(pq)
        w = q / (n * (k - 1))
    else:
        q = pq = w = math.nan
    rows = []
    for a, b in itertools.combinations(levels, 2):
        x, y = complete[a].to_numpy(), complete[b].to_numpy()
        dd = x - y
        nnz = int((dd != 0).sum())
        if nnz >= 1:
            res = sps.wilcoxon(x, y, zero_method="wilcox", correction=False, method="auto")
            stat, p = float(res.statistic), float(res.pvalue)
            pm = _wilcoxon_method_used(dd)
        else:
            stat, p, pm = math.nan, math.nan, "none (all differences zero)"
        med = float(np.median(dd)) if n else math.nan
        rows.append((a, b, f"{a}-{b}", n, nnz, med, stat, p, pm, rank_biserial(x, y)))
    pw = pd.DataFrame(
        rows,
        columns=[
            "a", "b", "contrast", "n", "n_nonzero", "median_diff", "w_stat", "p", "p_method",
            "rank_biserial",
        ],
    )  # fmt: skip
    pw["p_holm"] = holm(pw["p"].to_numpy())
    return RankTests(
        item=item,
        levels=tuple(levels),
        n_used=n,
        n_dropped=len(dropped),
        dropped_subjects=dropped,
        friedman_q=q,
        friedman_p=pq,
        kendall_w=w,
        pairwise=pw,
        subject_means=complete,
    )


# --------------------------------------------------------------------------------------------
# EEG (Fig. 14)
# --------------------------------------------------------------------------------------------

EEG_METHOD = (
    "Per episode, channel and band: GR = (P_base - P_int) / P_base * 100 (%) and the log power "
    "ratio lr = 10*log10(P_int / P_base) (dB; episodes with non-positive or missing power are "
    "excluded and counted). Summary per algorithm x band x channel: mean and median GR over "
    "episodes. Tests on lr (GR is bounded above by 100 % and skewed): per-subject mean lr; per "
    "algorithm a one-sample Wilcoxon signed-rank test of the subject means against 0 "
    "(zero_method='wilcox', method='auto'), BH-adjusted over all algorithm x band x channel "
    "rows; between algorithms a Friedman test on the subject means of the subjects with all "
    "algorithms, BH-adjusted over band x channel. (Non-parametric tests chosen over an LMM to "
    "avoid 6 small mixed-model fits and a normality assumption on the subject means.)"
)


def eeg_episode_ratios(bp: pd.DataFrame) -> pd.DataFrame:
    """Per episode x channel x band: ``P_base``, ``P_int``, ``gr`` (%), ``lr`` (dB), ``valid``.

    Input: long band power with columns subject_id, episode_id, algorithm, channel, band,
    stage (Baseline/Interaction/After), power (uV^2); duplicate rows are averaged. ``valid`` is
    False when either power is missing or non-positive (then gr and lr are NaN).
    """
    need = {"subject_id", "episode_id", "algorithm", "channel", "band", "stage", "power"}
    missing = need - set(bp.columns)
    if missing:
        raise KeyError(f"band power frame lacks columns {sorted(missing)}")
    keys = ["subject_id", "episode_id", "algorithm", "channel", "band"]
    b = bp[bp["stage"].isin(["Baseline", "Interaction"])].copy()
    b["subject_id"] = b["subject_id"].astype(str)
    b["power"] = pd.to_numeric(b["power"], errors="coerce").astype(float)
    wide = b.groupby([*keys, "stage"], sort=False)["power"].mean().unstack("stage").reset_index()
    wide.columns.name = None
    for s in ("Baseline", "Interaction"):
        if s not in wide.columns:
            wide[s] = np.nan
    wide = wide.rename(columns={"Baseline": "P_base", "Interaction": "P_int"})
    pb, pi = wide["P_base"].to_numpy(float), wide["P_int"].to_numpy(float)
    valid = np.isfinite(pb) & np.isfinite(pi) & (pb > 0) & (pi > 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        wide["gr"] = np.where(valid, (pb - pi) / pb * 100.0, np.nan)
        wide["lr"] = np.where(valid, 10.0 * np.log10(pi / pb), np.nan)
    wide["valid"] = valid
    return wide[[*keys, "P_base", "P_int", "gr", "lr", "valid"]]


def eeg_tests(bp: pd.DataFrame) -> pd.DataFrame:
    """EEG band-power change per algorithm x band x channel (Fig. 14); see ``EEG_METHOD``.

    One row per band x channel x algorithm with columns band, channel, algorithm,
    n_episodes, n_invalid, n_subjects, mean_gr, median_gr, mean_lr (mean of subject means),
    wilcoxon_stat, p_vs0, p_vs0_bh, friedman_q, friedman_p, friedman_p_bh, friedman_n (the
    Friedman columns repeat within a band x channel).
    """
    ep = eeg_episode_ratios(bp)
    levels = _order_levels(ep["algorithm"], vocabulary.DISPLAY_ORDER)
    bands = _order_levels(ep["band"], tuple(vocabulary.EEG_BANDS))
    chans = _order_levels(ep["channel"], vocabulary.EEG_CHANNELS)
    ok = ep[ep["valid"]]
    rows = []
    for band in bands:
        for ch in chans:
            sel = ok[(ok["band"] == band) & (ok["channel"] == ch)]
            sm = sel.pivot_table(index="subject_id", columns="algorithm", values="lr")
            sm = sm.reindex(columns=levels)
            comp = sm.dropna()
            if len(levels) >= 3 and len(comp) >= 2:
                fq, fp = sps.friedmanchisquare(*[comp[a].to_numpy() for a in levels])
                fq, fp = float(fq), float(fp)
            else:
                fq = fp = math.nan
            for a in levels:
                allep = ep[(ep["band"] == band) & (ep["channel"] == ch) & (ep["algorithm"] == a)]
                e = sel[sel["algorithm"] == a]
                s = sm[a].dropna().to_numpy()
                if s.size >= 1 and np.any(s != 0):
                    r = sps.wilcoxon(s, zero_method="wilcox", correction=False, method="auto")
                    ws, wp = float(r.statistic), float(r.pvalue)
                else:
                    ws = wp = math.nan
                rows.append(
                    (
                        band, ch, a, len(e), int((~allep["valid"]).sum()), int(s.size),
                        float(e["gr"].mean()) if len(e) else math.nan,
                        float(e["gr"].median()) if len(e) else math.nan,
                        float(s.mean()) if s.size else math.nan,
                        ws, wp, fq, fp, len(comp),
                    )
                )  # fmt: skip
    out = pd.DataFrame(
        rows,
        columns=[
            "band", "channel", "algorithm", "n_episodes", "n_invalid", "n_subjects", "mean_gr",
            "median_gr", "mean_lr", "wilcoxon_stat", "p_vs0", "friedman_q", "friedman_p",
            "friedman_n",
        ],
    )  # fmt: skip
    out.insert(out.columns.get_loc("p_vs0") + 1, "p_vs0_bh", bh(out["p_vs0"].to_numpy()))
    fr = out.drop_duplicates(["band", "channel"])[["band", "channel", "friedman_p"]].copy()
    fr["friedman_p_bh"] = bh(fr["friedman_p"].to_numpy())
    out = out.merge(fr[["band", "channel", "friedman_p_bh"]], on=["band", "channel"], how="left")
    return out


@dataclass(frozen=True)
class Agreement:
    """Result of :func:`eeg_questionnaire_agreement`."""

    rate: float  # n_agree / n_groups (NaN when n_groups == 0)
    n_agree: int
    n_groups: int  # groups counted (both valences non-zero)
    n_excluded: int  # groups with a zero or missing valence
    table: pd.DataFrame  # per cell: q_valence, eeg_valence, counted, agree
    rule: str = field(default=AGREEMENT_RULE)


def eeg_questionnaire_agreement(
    bp: pd.DataFrame,
    ratings: pd.DataFrame,
    *,
    cell: Sequence[str] = ("subject_id", "algorithm"),
    items: Sequence[str] = questionnaire.VALENCE_ITEMS,
) -> Agreement:
    """Sign agreement of EEG and questionnaire valence per data group; rule in ``AGREEMENT_RULE``.

    ``cell`` names the data-group columns (default subject x algorithm; its first entry must
    be the subject column; the paper's data group is subject x speed limit, which needs that
    column in both frames). Centring is done over the cells present in both sources, so the
    two valences are relative to the same set of cells. ``ratings`` is wide (item columns) or
    long (``item``/``score``).
    """
    cell = list(cell)
    subj = cell[0]
    if all(it in ratings.columns for it in items):
        long = ratings.melt(id_vars=cell, value_vars=list(items), var_name="item", value_name="v")
    else:
        long = ratings[ratings["item"].isin(items)][[*cell, "item", "score"]].rename(
            columns={"score": "v"}
        )
    long = long.assign(v=pd.to_numeric(long["v"], errors="coerce")).dropna(subset=["v"])
    for c in cell:
        long[c] = long[c].astype(str)
    q = long.groupby([*cell, "item"])["v"].mean().groupby(level=list(range(len(cell)))).mean()
    ep = eeg_episode_ratios(bp)
    ep = ep[ep["valid"]].copy()
    for c in cell:
        ep[c] = ep[c].astype(str)
    e = ep.groupby([*cell, "band", "channel"])["lr"].mean().groupby(level=list(range(len(cell))))
    e = e.mean()
    t = pd.concat({"q": q, "eeg": e}, axis=1).reset_index()
    t = t.dropna(subset=["q", "eeg"]).copy()
    t["q_valence"] = t["q"] - t.groupby(subj)["q"].transform("mean")
    t["eeg_valence"] = t["eeg"] - t.groupby(subj)["eeg"].transform("mean")
    n_missing = len(pd.concat({"q": q, "eeg": e}, axis=1)) - len(t)
    t["counted"] = (t["q_valence"] != 0) & (t["eeg_valence"] != 0)
    t["agree"] = t["counted"] & (np.sign(t["q_valence"]) == np.sign(t["eeg_valence"]))
    n_groups = int(t["counted"].sum())
    n_agree = int(t["agree"].sum())
    return Agreement(
        rate=n_agree / n_groups if n_groups else math.nan,
        n_agree=n_agree,
        n_groups=n_groups,
        n_excluded=int(n_missing + (~t["counted"]).sum()),
        table=t.reset_index(drop=True),
    )
