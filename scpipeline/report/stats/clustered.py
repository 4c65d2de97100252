"""Subject-clustered comparison of two rates (Table 3 beside Fisher's test).

Fisher's exact test treats every interaction as independent, but each subject drives
several interactions with every algorithm: a subject who brakes late may bring danger
cases to all of them. :func:`compare_clustered` fits a marginal logistic model by
generalised estimating equations (statsmodels ``GEE``, binomial family, logit link,
exchangeable working correlation within a subject) of one binary outcome on the
algorithm, and tests the algorithm's log odds ratio with a Wald z test on the
bias-reduced (Mancl-DeRouen) sandwich covariance, which the robust sandwich alone
underestimates with a few dozen subjects.

When one algorithm has no event, or only events, the maximum of the estimating equations
is at infinity (separation): the test is then *not estimable* (NaN, said in ``note``) and
Fisher's exact test, which has no such limit, is the one to read.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass
from typing import Final

import numpy as np
from scipy import stats as sps
from statsmodels.genmod import cov_struct, families
from statsmodels.genmod.generalized_estimating_equations import GEE

__all__ = ["GEE_METHOD", "MIN_SUBJECTS", "ClusteredTest", "compare_clustered"]

#: The fewest subjects the test is made with: the sandwich covariance estimates the
#: variance from the subjects' own scores, and with a handful of them (a pilot study) it
#: gives p-values far too small even bias-reduced.
MIN_SUBJECTS: Final = 10

GEE_METHOD: Final = (
    "GEE (binomial, logit link, exchangeable working correlation within a subject), "
    "Wald z test of the log odds ratio on the bias-reduced sandwich covariance"
)


@dataclass(frozen=True)
class ClusteredTest:
    """One subject-clustered comparison of group a against group b.

    ``k_a``/``n_a``, ``k_b``/``n_b``: events and interactions of each group; ``subjects``:
    the subjects (clusters) with an interaction in either; ``odds_ratio``: exp of the GEE
    coefficient of a against b, with its 95 % Wald interval; ``p_value``: two-sided;
    ``rho``: the estimated exchangeable within-subject correlation; ``note``: "" or why
    there is no estimate (every number then NaN).
    """

    k_a: int
    n_a: int
    k_b: int
    n_b: int
    subjects: int
    odds_ratio: float
    odds_ratio_ci: tuple[float, float]
    p_value: float
    rho: float
    note: str


def _unestimable(k_a: int, n_a: int, k_b: int, n_b: int, subjects: int) -> str:
    """Why the GEE has no estimate to trust for these counts ("" when it has)."""
    if n_a == 0 or n_b == 0:
        return "empty group: no test"
    if subjects < MIN_SUBJECTS:
        return f"not estimable: {subjects} subjects (at least {MIN_SUBJECTS}); read Fisher's test"
    for name, k, n in (("a", k_a, n_a), ("b", k_b, n_b)):
        if k in (0, n):
            what = "no event" if k == 0 else "only events"
            return f"not estimable: {what} in group {name} (separation); read Fisher's test"
    return ""


def compare_clustered(
    y: np.ndarray, in_a: np.ndarray, subject: np.ndarray, conf: float = 0.95
) -> ClusteredTest:
    """Compare the event rate of group a with group b, clustered by subject.

    ``y``: (n,) 0/1 events; ``in_a``: (n,) bool, True for group a's interactions, False for
    b's; ``subject``: (n,) the subject of each interaction (any hashable labels). The rows
    are sorted by subject first (GEE reads a cluster as consecutive rows), so the result
    does not depend on their order.
    """
    y = np.asarray(y, dtype=float)
    in_a = np.asarray(in_a, dtype=bool)
    labels = np.asarray(subject).astype(str)
    if not (y.shape == in_a.shape == labels.shape) or y.ndim != 1:
        raise ValueError(f"y, in_a, subject must be of one shape (n,), got {y.shape}")
    k_a, n_a = int(y[in_a].sum()), int(in_a.sum())
    k_b, n_b = int(y[~in_a].sum()), int((~in_a).sum())
    n_subj = len(set(labels))
    note = _unestimable(k_a, n_a, k_b, n_b, n_subj)
    nan2 = (math.nan, math.nan)
    if note:
        return ClusteredTest(k_a, n_a, k_b, n_b, n_subj, math.nan, nan2, math.nan, math.nan, note)
    order = np.lexsort((in_a, y, labels))
    codes = np.unique(labels[order], return_inverse=True)[1]
    exog = np.column_stack([np.ones(len(y)), in_a[order].astype(float)])
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        model = GEE(
            y[order],
            exog,
            groups=codes,
            family=families.Binomial(),
            cov_struct=cov_struct.Exchangeable(),
        )
        fit = model.fit(cov_type="bias_reduced", maxiter=100)
    beta, var = float(fit.params[1]), float(fit.cov_params()[1, 1])
    trouble = [str(w.message) for w in caught if "converge" in str(w.message).lower()]
    if trouble or not (math.isfinite(beta) and math.isfinite(var) and var > 0):
        # a bias-reduced variance can come out negative with very few subjects
        why = trouble[0] if trouble else "no positive variance (too few subjects)"
        return ClusteredTest(
            k_a, n_a, k_b, n_b, n_subj, math.nan, nan2, math.nan, math.nan,
            f"not estimable: {why}",
        )  # fmt: skip
    se = math.sqrt(var)
    z = abs(beta) / se
    q = float(sps.norm.ppf(0.5 + conf / 2.0))
    p = float(2.0 * sps.norm.sf(z))
    ci = (math.exp(beta - q * se), math.exp(beta + q * se))
    rho = float(np.asarray(model.cov_struct.dep_params).ravel()[0])
    return ClusteredTest(k_a, n_a, k_b, n_b, n_subj, math.exp(beta), ci, p, rho, "")
