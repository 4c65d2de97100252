"""Which stored replays count: those made from the log the store holds now, under one
parameter set.

A replay row records the write of the log part it was read from (``log_txn``). When a
source is ingested again (a new version of a recording, ``ingest --replace``), its part
gets a new write, and the replays made from the old one are *stale*: their inputs are gone.
They are left in the store until the next ``scpipe replay`` rewrites its parts, and every
reader leaves them out, counted and named ("needs a replay"): :func:`split_stale`. A replay
of an episode the store no longer holds is stale too. A row without ``log_txn`` (written
before replays recorded it) cannot be checked and counts as current.

The replays of one report or question must be of one parameter set
(:func:`params_hashes`, :func:`mixed_message`), unless the caller shows each set apart.

Shared by the report and ``scpipe whatif`` (pandas in, pandas out).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any, Final

import pandas as pd

__all__ = [
    "NEEDS_REPLAY",
    "STALE_COLUMNS",
    "log_txns",
    "mixed_message",
    "params_hashes",
    "split_stale",
]

#: Why a stale replay is left out.
NEEDS_REPLAY: Final = "needs a replay"
#: The columns of the stale replays :func:`split_stale` names.
STALE_COLUMNS: Final = ("episode_id", "algorithm", "hv_mode", "why")


def log_txns(records: Mapping[str, Any]) -> dict[str, str]:
    """``{source: write}`` of the log parts among a snapshot's part records (by key,
    ``log:<source>``, each with its ``txn``): the write whose rows a replay of the source's
    episodes reads."""
    prefix = "log:"
    return {k[len(prefix) :]: str(r.txn) for k, r in records.items() if k.startswith(prefix)}


def split_stale(
    replays: pd.DataFrame, episodes: pd.DataFrame, log_txns: Mapping[str, str]
) -> tuple[pd.DataFrame, pd.DataFrame]:
    """``(current, stale)``: the replays made from the logs the store holds now, and the
    others (:data:`STALE_COLUMNS`: which, and why). ``episodes``: the ``episodes`` table
    (``episode_id``, ``source``); ``log_txns``: ``{source: write}`` of its log parts now."""
    if replays.empty or "episode_id" not in replays.columns:
        return replays, pd.DataFrame(columns=list(STALE_COLUMNS))
    ids = replays["episode_id"].astype(str)
    known = set(episodes["episode_id"].astype(str)) if "episode_id" in episodes else set()
    gone = ~ids.isin(known)
    changed = pd.Series(False, index=replays.index)
    if "log_txn" in replays.columns and {"episode_id", "source"} <= set(episodes.columns):
        source = dict(zip(episodes["episode_id"].astype(str), episodes["source"], strict=True))
        now = ids.map(lambda e: log_txns.get(str(source.get(e, "")), ""))
        made = replays["log_txn"]
        changed = made.notna() & (made.astype(str) != "") & (made.astype(str) != now) & ~gone
    bad = gone | changed
    why = pd.Series("", index=replays.index, dtype=object)
    why[gone] = f"the episode is no longer in the store ({NEEDS_REPLAY} of the store)"
    why[changed] = f"its log was ingested again since it was made ({NEEDS_REPLAY})"
    stale = replays.loc[bad, [c for c in STALE_COLUMNS[:3] if c in replays.columns]].copy()
    stale["why"] = why[bad].to_numpy()
    return replays[~bad].copy(), stale.reset_index(drop=True)


def params_hashes(replays: pd.DataFrame) -> list[str]:
    """The parameter sets (hashes, sorted) of ``replays``."""
    if replays.empty or "params_hash" not in replays.columns:
        return []
    return sorted({str(h) for h in replays["params_hash"].dropna()})


def mixed_message(what: str, hashes: Sequence[str], counts: Mapping[str, int]) -> str:
    """Why replays of several parameter sets are not pooled (one line): ``what`` they are
    (e.g. "the store's replays"), each set's hash and rows, and the two ways out."""
    sets = ", ".join(f"{h} ({counts.get(h, 0)} replays)" for h in hashes)
    return (
        f"{what} were made under {len(hashes)} parameter sets: {sets}; they are not pooled. "
        "Replay them under one set (scpipe replay --store STORE [--params FILE]) or give "
        "--allow-mixed to show each set apart"
    )
