"""Outcome tables of the report: Table 3, Fig. 10's lagging-vehicle statistics, the
counterfactual tables (logged vs replayed outcomes, transitions, fidelity, invalid replays)
and the real-data pairs.

Pure functions of pandas (or polars) frames with the columns of :mod:`scpipeline.contract.tables`.
Table 3's counts come from :mod:`scpipeline.common.table3`, the statistics from
:mod:`scpipeline.report.stats`; nothing here counts Table 3 again or re-derives a test.

Conventions
-----------
The metrics and their validity flags are those of docs/model.md section 9.

- *Failed* interactions (``failed`` true) are counted apart and excluded from everything
  else (the paper's "effective cases").
- A metric whose ``<name>_valid`` flag is false counts as missing (``danger`` and
  ``full_stop``: as not happened; they are counted in ``n_outcome_invalid``).
- ``tta_s == -1`` marks a full stop: it is never averaged.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pandas as pd
import polars as pl

from scpipeline.common import outcome_frames
from scpipeline.common import table3 as table3_counts
from scpipeline.contract import vocabulary
from scpipeline.core.params import MetricsParams
from scpipeline.report.stats import clustered, multiplicity, proportions

# --------------------------------------------------------------------------------------------
# Table 3
# --------------------------------------------------------------------------------------------

TABLE3_METHOD = (
    "Per algorithm: interactions per speed bin (initial speed = HV speed at switch-on; bins "
    "{bins}), danger cases (AEB engaged or 0 <= TTA < 0.83 s) per bin and for Low+LowMid / "
    "Mid+High, full stops (lagging vehicle below 0.1 m/s at the end) and collisions. Failed "
    "interactions (HV more than 15 km/h over the limit) are counted apart and excluded from "
    "every other column; n_effective = non-failed interactions (including any outside the "
    "bins, column total_unbinned). Rates are over n_effective with Wilson score 95 % intervals."
)


def bin_ranges(metrics: MetricsParams) -> dict[str, str]:
    """Each speed bin's initial-speed range in km/h as text, from ``speed_bin_edges_kmh``
    (left-closed, the last closed; with ``bins_open_ended`` the outer bins have no bound)."""
    e = [f"{x:g}" for x in metrics.speed_bin_edges_kmh]
    out = {}
    last = len(vocabulary.SPEED_BINS) - 1
    for i, b in enumerate(vocabulary.SPEED_BINS):
        if metrics.bins_open_ended and i == 0:
            out[b] = f"< {e[1]} km/h"
        elif metrics.bins_open_ended and i == last:
            out[b] = f">= {e[i]} km/h"
        else:
            out[b] = f"[{e[i]}, {e[i + 1]}{']' if i == last else ')'} km/h"
    return out


def table3_method(metrics: MetricsParams) -> str:
    """``TABLE3_METHOD`` with the bins of ``metrics``."""
    bins = ", ".join(f"{b} {r}" for b, r in bin_ranges(metrics).items())
    return TABLE3_METHOD.format(bins=bins)


#: The rates of :func:`table3`, each with its Wilson interval.
RATE_COLUMNS = tuple(
    f"{name}{part}" for name in ("danger", "full_stop") for part in ("_rate", "_ci_low", "_ci_high")
)
#: The columns of :func:`table3`: the algorithm, the counts (``common.table3.COUNTS``), the
#: rates with their intervals.
TABLE3_COLUMNS = ("algorithm", *table3_counts.COUNTS, *RATE_COLUMNS)


def table3(episodes: pd.DataFrame | pl.DataFrame) -> pd.DataFrame:
    """Table 3: one row per algorithm present (see ``TABLE3_METHOD``), the counts of
    :func:`scpipeline.common.table3.of_episodes` and the rates of danger and full stops."""
    rows = []
    for alg, counts in table3_counts.of_episodes(episodes).items():
        r: dict[str, Any] = {"algorithm": alg, **counts}
        n = counts["n_effective"]
        for name in ("danger", "full_stop"):
            lo, hi = proportions.wilson_interval(counts[name], n)
            r[f"{name}_rate"] = counts[name] / n if n else math.nan
            r[f"{name}_ci_low"], r[f"{name}_ci_high"] = lo, hi
        rows.append(r)
    return pd.DataFrame(rows, columns=list(TABLE3_COLUMNS))


def _holm_adjusted(rows: list[dict[str, Any]]) -> pd.DataFrame:
    """One outcome's comparisons with their Holm-adjusted p-values (``p_holm``), the family
    being that outcome's comparisons."""
    f = pd.DataFrame(rows)
    f["p_holm"] = multiplicity.holm(f["p_value"].to_numpy())
    return f


def _stacked(frames: list[pd.DataFrame], cols: list[str]) -> pd.DataFrame:
    """The outcomes' comparison frames one under the other, in ``cols`` (empty: no rows)."""
    if not frames:
        return pd.DataFrame(columns=cols)
    return pd.concat(frames, ignore_index=True)[cols]


#: The columns of :func:`table3_tests`.
TESTS_COLUMNS = (
    "outcome",
    "a",
    "b",
    "k_a",
    "n_a",
    "k_b",
    "n_b",
    "rate_a",
    "rate_b",
    "p_value",
    "p_holm",
    "odds_ratio",
    "odds_ratio_ci_low",
    "odds_ratio_ci_high",
    "sample_odds_ratio",
    "method",
)


def table3_tests(t3: pd.DataFrame, reference: str = "sc") -> pd.DataFrame:
    """Exact tests (``proportions.compare_proportions``, Fisher) of ``reference`` vs every other
    algorithm, for danger and full stop; Holm over the comparisons of one outcome."""
    cols = list(TESTS_COLUMNS)
    if t3.empty or reference not in set(t3["algorithm"]):
        return pd.DataFrame(columns=cols)
    ref = t3[t3["algorithm"] == reference].iloc[0]
    frames = []
    for outcome in ("danger", "full_stop"):
        rows = []
        for _, other in t3[t3["algorithm"] != reference].iterrows():
            res = proportions.compare_proportions(
                int(ref[outcome]),
                int(ref["n_effective"]),
                int(other[outcome]),
                int(other["n_effective"]),
            )
            rows.append(
                {
                    "outcome": outcome,
                    "a": reference,
                    "b": str(other["algorithm"]),
                    "k_a": res.k1,
                    "n_a": res.n1,
                    "k_b": res.k2,
                    "n_b": res.n2,
                    "rate_a": res.p1,
                    "rate_b": res.p2,
                    "p_value": res.p_value,
                    "odds_ratio": res.odds_ratio,
                    "odds_ratio_ci_low": res.odds_ratio_ci[0],
                    "odds_ratio_ci_high": res.odds_ratio_ci[1],
                    "sample_odds_ratio": res.sample_odds_ratio,
                    "method": res.description,
                }
            )
        if rows:
            frames.append(_holm_adjusted(rows))
    return _stacked(frames, cols)


#: The columns of :func:`table3_clustered_tests`.
CLUSTERED_COLUMNS = (
    "outcome",
    "a",
    "b",
    "k_a",
    "n_a",
    "k_b",
    "n_b",
    "subjects",
    "odds_ratio",
    "odds_ratio_ci_low",
    "odds_ratio_ci_high",
    "p_value",
    "p_holm",
    "rho",
    "note",
)


def table3_clustered_tests(
    episodes: pd.DataFrame | pl.DataFrame, reference: str = "sc"
) -> pd.DataFrame:
    """Subject-clustered tests (:func:`scpipeline.report.stats.clustered.compare_clustered`,
    GEE) of ``reference`` vs every other algorithm, for danger and full stop, on the
    effective interactions of Table 3 (the same events: ``k_a``, ``n_a``, ``k_b``, ``n_b``
    equal :func:`table3_tests`'); Holm over the comparisons of one outcome. Empty without a
    ``subject_id`` column or without ``reference``."""
    cols = list(CLUSTERED_COLUMNS)
    ep = outcome_frames.effective(episodes)
    if ep.empty or "subject_id" not in ep.columns or "algorithm" not in ep.columns:
        return pd.DataFrame(columns=cols)
    alg = ep["algorithm"].astype(str)
    if reference not in set(alg):
        return pd.DataFrame(columns=cols)
    subject = ep["subject_id"].fillna("").astype(str).to_numpy()
    frames = []
    for outcome in ("danger", "full_stop"):
        y = outcome_frames.flag(ep, outcome).to_numpy().astype(int)
        rows = []
        for other in outcome_frames.algorithm_levels(alg):
            if other == reference:
                continue
            sel = ((alg == reference) | (alg == other)).to_numpy()
            res = clustered.compare_clustered(
                y[sel], (alg == reference).to_numpy()[sel], subject[sel]
            )
            rows.append(
                {
                    "outcome": outcome,
                    "a": reference,
                    "b": other,
                    "k_a": res.k_a,
                    "n_a": res.n_a,
                    "k_b": res.k_b,
                    "n_b": res.n_b,
                    "subjects": res.subjects,
                    "odds_ratio": res.odds_ratio,
                    "odds_ratio_ci_low": res.odds_ratio_ci[0],
                    "odds_ratio_ci_high": res.odds_ratio_ci[1],
                    "p_value": res.p_value,
                    "rho": res.rho,
                    "note": res.note,
                }
            )
        if rows:
            frames.append(_holm_adjusted(rows))
    return _stacked(frames, cols)


# --------------------------------------------------------------------------------------------
# Fig. 10: the lagging vehicle at the end
# --------------------------------------------------------------------------------------------

LAGGING_CASES: tuple[tuple[str, str, str], ...] = (
    ("av", "AV first", "HV"),
    ("hv", "HV first", "AV"),
)


def lagging_frame(episodes: pd.DataFrame | pl.DataFrame) -> pd.DataFrame:
    """Effective interactions that ended with a leader: algorithm, leader, case, lagger, L, v,
    tta (NaN for full stops) and full_stop."""
    ep = outcome_frames.effective(episodes)
    cols = ["episode_id", "algorithm", "leader", "case", "lagger", "L", "v", "tta", "full_stop"]
    if ep.empty or "leader" not in ep.columns:
        return pd.DataFrame(columns=cols)
    leader = ep["leader"].fillna("none").astype(str)
    if "leader_valid" in ep.columns:
        leader = leader.where(ep["leader_valid"].astype("boolean").fillna(False), "none")
    ep = ep.assign(leader=leader)
    ep = ep[ep["leader"].isin(["av", "hv"])]
    names = {k: (case, lag) for k, case, lag in LAGGING_CASES}
    stop = outcome_frames.flag(ep, "full_stop")
    tta = outcome_frames.value(ep, "tta_s")
    tta = tta.where(~stop & (tta >= 0))
    return pd.DataFrame(
        {
            "episode_id": ep["episode_id"].astype(str),
            "algorithm": ep["algorithm"].astype(str),
            "leader": ep["leader"],
            "case": ep["leader"].map(lambda x: names[x][0]),
            "lagger": ep["leader"].map(lambda x: names[x][1]),
            "L": outcome_frames.value(ep, "lag_distance_m"),
            "v": outcome_frames.value(ep, "lag_speed_mps"),
            "tta": tta,
            "full_stop": stop,
        },
        columns=cols,
    ).reset_index(drop=True)


def lagging_stats(episodes: pd.DataFrame | pl.DataFrame) -> pd.DataFrame:
    """Fig. 10 numbers per case (AV first / HV first) x algorithm: counts, full stops, and
    mean / median / min of L, v and TTA (TTA over the non-full-stop cases only)."""
    lf = lagging_frame(episodes)
    rows = []
    for key, case, lagger in LAGGING_CASES:
        sub = lf[lf["leader"] == key]
        for alg in outcome_frames.algorithm_levels(lf["algorithm"]):
            s = sub[sub["algorithm"] == alg]
            r: dict[str, Any] = {
                "case": case,
                "lagging_vehicle": lagger,
                "algorithm": alg,
                "n": len(s),
                "n_full_stop": int(s["full_stop"].sum()),
            }
            for col in ("L", "v", "tta"):
                x = s[col].dropna()
                r[f"{col}_mean"] = float(x.mean()) if len(x) else math.nan
                r[f"{col}_median"] = float(x.median()) if len(x) else math.nan
                r[f"{col}_min"] = float(x.min()) if len(x) else math.nan
            rows.append(r)
    return pd.DataFrame(rows)


# --------------------------------------------------------------------------------------------
# Counterfactuals
# --------------------------------------------------------------------------------------------


def _rates(df: pd.DataFrame) -> dict[str, Any]:
    n = len(df)
    tta = outcome_frames.value(df, "tta_s")
    tta = tta.where(~outcome_frames.flag(df, "full_stop") & (tta >= 0))
    coll = outcome_frames.flag(df, "collision")
    return {
        "n": n,
        "danger_rate": float(outcome_frames.flag(df, "danger").mean()) if n else math.nan,
        "full_stop_rate": float(outcome_frames.flag(df, "full_stop").mean()) if n else math.nan,
        "collision_rate": float(coll.mean()) if n else math.nan,
        "n_tta": int(tta.notna().sum()),
        "mean_tta_s": float(tta.mean()) if tta.notna().any() else math.nan,
    }


#: The columns of :func:`counterfactual_summary`.
COUNTERFACTUAL_COLUMNS = (
    "source",
    "algorithm",
    "hv_mode",
    "n",
    "n_total",
    "n_invalid",
    "danger_rate",
    "full_stop_rate",
    "collision_rate",
    "n_tta",
    "mean_tta_s",
)


def _effective_replays(
    episodes: pd.DataFrame | pl.DataFrame, replays: pd.DataFrame | pl.DataFrame
) -> tuple[pd.DataFrame, pd.DataFrame, pd.Series]:
    """``(effective episodes, their replays, valid)``: the replays of the effective
    interactions and a bool Series, True where a replay is valid (empty invalid_reason)."""
    ep = outcome_frames.effective(episodes)
    rp = outcome_frames.as_pandas(replays)
    if ep.empty or rp.empty or "episode_id" not in rp.columns:
        return ep, rp.iloc[0:0], pd.Series(dtype=bool)
    rp = rp[rp["episode_id"].astype(str).isin(set(ep["episode_id"].astype(str)))]
    reason = rp["invalid_reason"].fillna("").astype(str) if "invalid_reason" in rp else None
    valid = pd.Series(True, index=rp.index) if reason is None else reason == ""
    return ep, rp, valid


def counterfactual_summary(
    episodes: pd.DataFrame | pl.DataFrame, replays: pd.DataFrame | pl.DataFrame
) -> pd.DataFrame:
    """Logged vs replayed outcome rates per algorithm (and HV mode for replays).

    Logged rows: the effective interactions per logged algorithm. Replayed rows: the valid
    replays of effective interactions per replayed algorithm x hv_mode; ``n`` valid of
    ``n_total`` replays, ``n_invalid`` left out. Mean TTA skips full stops. Columns:
    :data:`COUNTERFACTUAL_COLUMNS`.
    """
    ep, rp, valid = _effective_replays(episodes, replays)
    rows = []
    if not ep.empty:
        for alg in outcome_frames.algorithm_levels(ep["algorithm"].astype(str)):
            s = ep[ep["algorithm"].astype(str) == alg]
            rows.append(
                {
                    "source": "logged", "algorithm": alg, "hv_mode": "", **_rates(s),
                    "n_total": len(s), "n_invalid": 0,
                }
            )  # fmt: skip
    if not rp.empty:
        for alg in outcome_frames.algorithm_levels(rp["algorithm"].astype(str)):
            for mode in sorted(set(rp["hv_mode"].astype(str))):
                cell = (rp["algorithm"].astype(str) == alg) & (rp["hv_mode"].astype(str) == mode)
                if cell.any():
                    s = rp[cell & valid]
                    rows.append(
                        {
                            "source": "replay", "algorithm": alg, "hv_mode": mode, **_rates(s),
                            "n_total": int(cell.sum()), "n_invalid": int((cell & ~valid).sum()),
                        }
                    )  # fmt: skip
    return pd.DataFrame(rows, columns=list(COUNTERFACTUAL_COLUMNS))


#: The columns of :func:`counterfactual_paired`.
PAIRED_COLUMNS = (
    "hv_mode",
    "algorithm",
    "n",
    "n_episodes",
    "danger_rate",
    "full_stop_rate",
    "collision_rate",
    "n_tta",
    "mean_tta_s",
)


def counterfactual_paired(
    episodes: pd.DataFrame | pl.DataFrame, replays: pd.DataFrame | pl.DataFrame
) -> pd.DataFrame:
    """The replayed algorithms compared on the same interactions: per hv_mode, the
    effective interactions whose replay is valid for every algorithm replayed in that mode
    (``n`` of the ``n_episodes`` replayed in it), and each algorithm's rates on them.
    Columns: :data:`PAIRED_COLUMNS`."""
    _, rp, valid = _effective_replays(episodes, replays)
    rows = []
    if rp.empty:
        return pd.DataFrame(columns=list(PAIRED_COLUMNS))
    ids, algs = rp["episode_id"].astype(str), rp["algorithm"].astype(str)
    for mode in sorted(set(rp["hv_mode"].astype(str))):
        in_mode = rp["hv_mode"].astype(str) == mode
        levels = outcome_frames.algorithm_levels(algs[in_mode])
        episodes_in = set(ids[in_mode])
        common = set(episodes_in)
        for alg in levels:
            common &= set(ids[in_mode & valid & (algs == alg)])
        for alg in levels:
            s = rp[in_mode & valid & (algs == alg) & ids.isin(common)]
            rows.append(
                {"hv_mode": mode, "algorithm": alg, **_rates(s), "n_episodes": len(episodes_in)}
            )
    return pd.DataFrame(rows, columns=list(PAIRED_COLUMNS))


#: The columns of :func:`excluded_replays`.
EXCLUDED_COLUMNS = ("episode_id", "algorithm", "hv_mode", "why")


def excluded_replays(
    episodes: pd.DataFrame | pl.DataFrame,
    replays: pd.DataFrame | pl.DataFrame,
    stale: pd.DataFrame | None = None,
) -> pd.DataFrame:
    """Every stored replay the counterfactual tables leave out, and why: the invalid ones
    (their ``invalid_reason``), those of failed interactions and, from ``stale``
    (``common.replay_status.split_stale``), those made from a log the store no longer
    holds. Columns: :data:`EXCLUDED_COLUMNS`, sorted by episode, algorithm, hv_mode."""
    cols = list(EXCLUDED_COLUMNS)
    frames = []
    ep, rp = outcome_frames.as_pandas(episodes), outcome_frames.as_pandas(replays)
    if not rp.empty and {"episode_id", "algorithm", "hv_mode"} <= set(rp.columns):
        reason = (
            rp["invalid_reason"].fillna("").astype(str)
            if "invalid_reason" in rp
            else pd.Series("", index=rp.index)
        )
        failed: set[str] = set()
        if not ep.empty and "episode_id" in ep.columns:
            eff = set(outcome_frames.effective(ep)["episode_id"].astype(str))
            failed = set(ep["episode_id"].astype(str)) - eff
        why = reason.where(reason != "", "")
        in_failed = rp["episode_id"].astype(str).isin(failed)
        why = why.where(~in_failed, "the logged interaction failed (left out of every table)")
        bad = rp[why != ""]
        frames.append(
            pd.DataFrame(
                {
                    "episode_id": bad["episode_id"].astype(str),
                    "algorithm": bad["algorithm"].astype(str),
                    "hv_mode": bad["hv_mode"].astype(str),
                    "why": why[why != ""],
                }
            )
        )
    if stale is not None and not stale.empty:
        frames.append(stale.reindex(columns=cols).astype(str))
    if not frames:
        return pd.DataFrame(columns=cols)
    out = pd.concat(frames, ignore_index=True)[cols]
    return out.sort_values(cols[:3], kind="stable").reset_index(drop=True)


FIDELITY_QUANTILES: tuple[float, ...] = (0.0, 0.05, 0.25, 0.5, 0.75, 0.95, 1.0)


def self_replays(replays: pd.DataFrame | pl.DataFrame) -> pd.DataFrame:
    """Replays of an episode under its own logged algorithm with the logged HV."""
    rp = outcome_frames.as_pandas(replays)
    need = {"algorithm", "logged_algorithm", "hv_mode", "fidelity_m"}
    if rp.empty or not need <= set(rp.columns):
        return pd.DataFrame()
    sel = (rp["algorithm"].astype(str) == rp["logged_algorithm"].astype(str)) & (
        rp["hv_mode"].astype(str) == "log"
    )
    return rp[sel].copy()


def fidelity_summary(replays: pd.DataFrame | pl.DataFrame) -> pd.DataFrame:
    """Quantiles of ``fidelity_m`` of the self-replays (hv_mode log), per algorithm and
    overall; ``subset`` = all self-replays, or only the valid ones."""
    sr = self_replays(replays)
    rows = []
    if sr.empty:
        return pd.DataFrame()
    reason = sr["invalid_reason"].fillna("").astype(str) if "invalid_reason" in sr else ""
    for subset, mask in (("all", pd.Series(True, index=sr.index)), ("valid", reason == "")):
        s = sr[mask]
        for alg in ["all", *outcome_frames.algorithm_levels(s["logged_algorithm"].astype(str))]:
            ss = s if alg == "all" else s[s["logged_algorithm"].astype(str) == alg]
            f = pd.to_numeric(ss["fidelity_m"], errors="coerce").astype(float)
            f = f[np.isfinite(f)]
            r: dict[str, Any] = {"subset": subset, "algorithm": alg, "n": len(f)}
            for q in FIDELITY_QUANTILES:
                r[f"q{round(q * 100):02d}"] = float(f.quantile(q)) if len(f) else math.nan
            r["mean"] = float(f.mean()) if len(f) else math.nan
            rows.append(r)
    return pd.DataFrame(rows)


def invalid_replay_counts(replays: pd.DataFrame | pl.DataFrame) -> pd.DataFrame:
    """Invalid replays counted by reason (and by hv_mode), most frequent first."""
    rp = outcome_frames.as_pandas(replays)
    cols = ["invalid_reason", "hv_mode", "n"]
    if rp.empty or "invalid_reason" not in rp.columns:
        return pd.DataFrame(columns=cols)
    reason = rp["invalid_reason"].fillna("").astype(str)
    bad = rp[reason != ""]
    if bad.empty:
        return pd.DataFrame(columns=cols)
    mode = bad["hv_mode"].astype(str) if "hv_mode" in bad.columns else ""
    c = (
        pd.DataFrame({"invalid_reason": reason[reason != ""], "hv_mode": mode})
        .groupby(["invalid_reason", "hv_mode"])
        .size()
        .rename("n")
        .reset_index()
    )
    return c.sort_values(["n", "invalid_reason", "hv_mode"], ascending=[False, True, True])[
        cols
    ].reset_index(drop=True)


# --------------------------------------------------------------------------------------------
# Real-data pairs
# --------------------------------------------------------------------------------------------


def realdata_table(episodes: pd.DataFrame, replays: pd.DataFrame) -> pd.DataFrame:
    """One row per (real-data episode, av_replaces): the human's PET and TTA, then each
    algorithm x HV mode's leader, PET, TTA and collision (blank where the replay is invalid).

    The real-data episodes are those of algorithm ``human``; an empty frame if there are none.
    """
    human = episodes[episodes["algorithm"] == "human"]
    if human.empty:
        return pd.DataFrame()
    rows: list[dict[str, Any]] = []
    rp = replays if "av_replaces" in replays.columns else pd.DataFrame(columns=["episode_id"])
    for ep in human.itertuples(index=False):
        eid = str(ep.episode_id)
        for role in ("yielder", "leader"):
            row: dict[str, Any] = {
                "episode_id": eid,
                "av_replaces": role,
                "human_pet_s": ep.pet_s,
                "human_tta_s": ep.tta_s,
            }
            sel = rp[(rp["episode_id"] == eid) & (rp["av_replaces"] == role)]
            for r in sel.itertuples(index=False):
                key = f"{r.algorithm}_{r.hv_mode}"
                ok = not str(r.invalid_reason)
                row[f"{key}_leader"] = r.leader if ok else None
                row[f"{key}_pet_s"] = r.pet_s if ok else np.nan
                row[f"{key}_tta_s"] = r.tta_s if ok else np.nan
                row[f"{key}_collision"] = bool(r.collision) if ok else None
            rows.append(row)
    return pd.DataFrame(rows)
