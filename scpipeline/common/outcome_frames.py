"""Per-episode outcome columns read as a researcher means them, for any frame of ``episodes``
or ``replays``: a metric with its validity flag, the effective interactions, the outcome class
(``vocabulary.OUTCOME_CLASS_RULE``) and the logged -> replayed class transitions.

Shared by the report and by ``scpipe whatif`` (pandas in, pandas out). The metrics and their
validity flags are those of docs/model.md section 9.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
import pandas as pd
import polars as pl

from scpipeline.contract import vocabulary

__all__ = [
    "algorithm_levels",
    "as_pandas",
    "effective",
    "flag",
    "outcome_class",
    "transition_table",
    "valid_replays",
    "value",
]


def as_pandas(df: pd.DataFrame | pl.DataFrame | None) -> pd.DataFrame:
    """A pandas frame of a polars or pandas frame (None or a frame without columns: empty)."""
    if df is None:
        return pd.DataFrame()
    if isinstance(df, pl.DataFrame):
        return df.to_pandas() if df.width else pd.DataFrame()
    return df


def algorithm_levels(values: Sequence[Any] | pd.Series) -> list[str]:
    """Algorithms in report order (sc, rss, nosc, then any other, sorted)."""
    present = {str(v) for v in values}
    first = [a for a in vocabulary.DISPLAY_ORDER if a in present]
    return first + sorted(present - set(first))


def flag(df: pd.DataFrame, name: str) -> pd.Series:
    """Boolean metric ``name`` as a bool Series: null or invalid (``<name>_valid``) is False."""
    if name not in df.columns:
        return pd.Series(False, index=df.index, dtype=bool)
    v = df[name].astype("boolean").fillna(False).astype(bool)
    ok = f"{name}_valid"
    if ok in df.columns:
        v = v & df[ok].astype("boolean").fillna(False).astype(bool)
    return v


def value(df: pd.DataFrame, name: str) -> pd.Series:
    """Numeric metric ``name`` as float, NaN where missing or invalid."""
    if name not in df.columns:
        return pd.Series(np.nan, index=df.index, dtype=float)
    v = pd.to_numeric(df[name], errors="coerce").astype(float)
    ok = f"{name}_valid"
    if ok in df.columns:
        v = v.where(df[ok].astype("boolean").fillna(False).astype(bool))
    return v


def effective(episodes: pd.DataFrame | pl.DataFrame) -> pd.DataFrame:
    """The non-failed interactions (``failed`` false or missing)."""
    ep = as_pandas(episodes)
    if ep.empty:
        return ep
    return ep[~flag(ep, "failed")].copy()


def outcome_class(df: pd.DataFrame | pl.DataFrame) -> pd.Series:
    """Outcome class per row (``vocabulary.OUTCOME_CLASS_RULE``): danger, full_stop, safe or
    unknown.

    Works on ``episodes`` and on ``replays`` (both have the outcome columns and flags).
    """
    d = as_pandas(df)
    danger, stop = flag(d, "danger"), flag(d, "full_stop")
    out = pd.Series("safe", index=d.index, dtype=object)
    out[stop] = "full_stop"
    out[danger] = "danger"
    valid_any = pd.Series(False, index=d.index, dtype=bool)
    for name in ("danger", "full_stop"):
        if name in d.columns:
            ok = f"{name}_valid"
            if ok in d.columns:
                valid_any |= d[ok].astype("boolean").fillna(False).astype(bool)
            else:
                valid_any |= d[name].notna()
    out[~valid_any] = "unknown"
    return out.rename("outcome_class")


def valid_replays(replays: pd.DataFrame | pl.DataFrame) -> pd.DataFrame:
    """Replays whose ``invalid_reason`` is empty."""
    rp = as_pandas(replays)
    if rp.empty:
        return rp
    reason = rp["invalid_reason"].fillna("").astype(str) if "invalid_reason" in rp else None
    return rp if reason is None else rp[reason == ""].copy()


def transition_table(
    episodes: pd.DataFrame | pl.DataFrame,
    replays: pd.DataFrame | pl.DataFrame,
    *,
    exclude_failed: bool = True,
) -> pd.DataFrame:
    """Logged outcome class -> replayed outcome class, per replayed algorithm x hv_mode x
    logged algorithm (long form, every class pair present with its count, zeros included).

    Only valid replays (``invalid_reason == ""``) of episodes present in ``episodes`` count;
    with ``exclude_failed`` the failed logged interactions are left out. Columns: algorithm,
    hv_mode, logged_algorithm, logged_class, replayed_class, n, share (of the logged class's
    replays in that algorithm x hv_mode x logged algorithm).
    """
    cols = [
        "algorithm",
        "hv_mode",
        "logged_algorithm",
        "logged_class",
        "replayed_class",
        "n",
        "share",
    ]
    ep = effective(episodes) if exclude_failed else as_pandas(episodes)
    rp = valid_replays(replays)
    if ep.empty or rp.empty:
        return pd.DataFrame(columns=cols)
    logged = pd.DataFrame(
        {
            "episode_id": ep["episode_id"].astype(str),
            "logged_algorithm_ep": ep["algorithm"].astype(str),
            "logged_class": outcome_class(ep).to_numpy(),
        }
    ).drop_duplicates("episode_id")
    r = pd.DataFrame(
        {
            "episode_id": rp["episode_id"].astype(str),
            "algorithm": rp["algorithm"].astype(str),
            "hv_mode": rp["hv_mode"].astype(str),
            "replayed_class": outcome_class(rp).to_numpy(),
        }
    )
    m = r.merge(logged, on="episode_id", how="inner")
    m["logged_algorithm"] = m["logged_algorithm_ep"]
    if m.empty:
        return pd.DataFrame(columns=cols)
    classes = list(vocabulary.OUTCOME_CLASSES)
    extra = sorted((set(m["logged_class"]) | set(m["replayed_class"])) - set(classes))
    classes += extra
    counts = m.groupby(
        ["algorithm", "hv_mode", "logged_algorithm", "logged_class", "replayed_class"]
    ).size()
    rows = []
    combos = m[["algorithm", "hv_mode", "logged_algorithm"]].drop_duplicates()
    combos = combos.assign(
        _a=combos["algorithm"].map({a: i for i, a in enumerate(algorithm_levels(m["algorithm"]))}),
        _l=combos["logged_algorithm"].map(
            {a: i for i, a in enumerate(algorithm_levels(m["logged_algorithm"]))}
        ),
    ).sort_values(["_a", "hv_mode", "_l"])
    for a, h, la in combos[["algorithm", "hv_mode", "logged_algorithm"]].itertuples(index=False):
        for lc in classes:
            tot = sum(int(counts.get((a, h, la, lc, rc), 0)) for rc in classes)
            for rc in classes:
                n = int(counts.get((a, h, la, lc, rc), 0))
                rows.append((a, h, la, lc, rc, n, n / tot if tot else math.nan))
    return pd.DataFrame(rows, columns=cols)
