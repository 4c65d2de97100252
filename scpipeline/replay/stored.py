"""An episode's stored replays, as every view of them shows them: ``whatif``'s table, its
figure (``--plot``), the MCAP files (``--mcap``, ``report --mcap-cases``).

The outcomes are the stored ``replays`` rows; the per-step arrays come from
``replay_samples`` when the store holds them (``scpipe replay --samples``), otherwise from
a replay of the episode in the core under the stored replays' own parameter set (recorded
whole in their part's entry), whose outcome is checked against the stored one within
:data:`TOLERANCE`: a figure or file never shows a run other than the one in the table.

Only the replays made from the log the store holds now count
(:mod:`scpipeline.common.replay_status`); stale ones are named apart. The truck modes are
those the store holds (in the vocabulary's order, then any other), so a new mode needs no
change here.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final

import polars as pl

from scpipeline import __version__
from scpipeline.common import paramfile, replay_status, studyparams
from scpipeline.contract import tables, vocabulary
from scpipeline.core.params import Params
from scpipeline.replay import inputs, paramset, rows, run
from scpipeline.store import Snapshot, Store, episode_filter

__all__ = [
    "TOLERANCE",
    "EpisodeReplays",
    "ReplayMismatch",
    "StoredRun",
    "episode_replays",
    "run_order",
]

#: How far a re-simulated replay's outcome may be from the stored one (absolute and
#: relative, per value).
TOLERANCE: Final = 1e-9
#: The ``replays`` columns a re-simulation does not reproduce (they name the run, not its
#: outcome).
_NOT_OUTCOME: Final = frozenset({"params_hash", "version", "log_txn"})


class ReplayMismatch(ValueError):
    """A stored replay that its own parameter set no longer reproduces, or whose parameter
    set the store does not record (one line, naming the run)."""


@dataclass(frozen=True)
class StoredRun:
    """One stored replay of the episode: its ``replays`` row (plain values), and with
    steps its ``replay_samples`` rows sorted by ``k`` (an empty frame without), where they
    come from (``"replay_samples"``, or ``"core"``: re-simulated and checked)."""

    algorithm: str
    hv_mode: str
    row: dict[str, Any]
    steps: pl.DataFrame = field(default_factory=pl.DataFrame)
    source: str = ""

    @property
    def name(self) -> str:
        return f"{self.algorithm}/{self.hv_mode}"

    @property
    def invalid_reason(self) -> str:
        return str(self.row.get("invalid_reason") or "")

    @property
    def params_hash(self) -> str:
        return str(self.row.get("params_hash") or "")


@dataclass(frozen=True)
class EpisodeReplays:
    """The logged episode (its ``episodes`` row, and with steps its ``samples`` sorted by
    ``k``) and its current stored replays (:func:`run_order`); ``stale``: the replays left
    out, with why; ``params``: the replays' parameter set (the store's when it holds no
    replay of the episode) and ``said``: which it is."""

    episode_id: str
    logged: dict[str, Any]
    samples: pl.DataFrame
    runs: list[StoredRun]
    stale: list[dict[str, Any]]
    params: Params
    said: str

    @property
    def params_hashes(self) -> list[str]:
        return sorted({r.params_hash for r in self.runs if r.params_hash})


def run_order(pairs: Sequence[tuple[str, str]]) -> list[tuple[str, str]]:
    """``(algorithm, hv_mode)`` pairs in the order views show them: the vocabulary's
    algorithms, then its truck modes, then any other mode the store holds (sorted)."""
    algs = {a: i for i, a in enumerate(vocabulary.ALGORITHMS)}
    modes = {m: i for i, m in enumerate(vocabulary.REPLAY_HV_MODES)}
    return sorted(
        set(pairs),
        key=lambda p: (algs.get(p[0], len(algs)), p[0], modes.get(p[1], len(modes)), p[1]),
    )


def _snapshot(store: Store | Snapshot | Path | str) -> Snapshot:
    if isinstance(store, Snapshot):
        return store
    return (store if isinstance(store, Store) else Store(store)).snapshot()


def episode_replays(
    store: Store | Snapshot | Path | str,
    episode_id: str,
    *,
    steps: bool = False,
    known: Sequence[Params] = (),
) -> EpisodeReplays:
    """The episode's current stored replays (and their steps, with ``steps``: see the
    module docstring). ``known``: parameter sets to recognise the replays' set by its hash
    when their part does not record it (written by an earlier version).

    Raises ``KeyError`` for an episode the store does not hold, :class:`ReplayMismatch`
    when a run cannot be re-simulated as it was stored. With ``steps``, the answer for one
    state of the store is kept (:data:`_KEEP`): ``whatif --plot --mcap`` draws and writes
    the same runs, re-simulated once."""
    snap = _snapshot(store)
    if not steps:
        return _episode_replays(snap, episode_id, steps=False, known=known)
    key = (
        episode_id,
        tuple(paramfile.params_hash(p) for p in known),
        tuple(sorted((k, str(r.txn)) for k, r in snap.records.items())),
    )
    if key not in _KEPT:
        _KEPT[key] = _episode_replays(snap, episode_id, steps=True, known=known)
        while len(_KEPT) > _KEEP:
            _KEPT.pop(next(iter(_KEPT)))
    return _KEPT[key]


#: How many answers with steps :func:`episode_replays` keeps (each one episode's runs; a
#: store's state is named by its parts' writes, which no other state shares).
_KEEP: Final = 2
_KEPT: dict[tuple[Any, ...], EpisodeReplays] = {}


def _episode_replays(
    snap: Snapshot, episode_id: str, *, steps: bool, known: Sequence[Params]
) -> EpisodeReplays:
    """:func:`episode_replays` of one snapshot, computed."""
    have = snap.tables()
    eps = snap.read("episodes", where=episode_filter("episodes", [episode_id]))
    if "episodes" not in have or eps.height == 0:
        raise KeyError(episode_id)
    logged = eps.row(0, named=True)
    reps = pl.DataFrame()
    if "replays" in have:
        reps = snap.read("replays", where=episode_filter("replays", [episode_id]))
    current, stale = _current(snap, reps, eps)
    hashes = sorted(set(current["params_hash"].drop_nulls().to_list())) if current.height else []
    store_set = _store_set(snap)
    if not hashes:
        params, said = store_set.params, store_set.said
    elif steps:
        params, said = _replays_params(snap, episode_id, hashes, (store_set.params, *known))
    else:
        params, said = store_set.params, _said(hashes, store_set.params_hash)
    samples = pl.DataFrame()
    if steps and "samples" in have:
        samples = snap.read("samples", where=episode_filter("samples", [episode_id])).sort("k")
    runs = [
        StoredRun(str(r["algorithm"]), str(r["hv_mode"]), r) for r in current.iter_rows(named=True)
    ]
    order = {p: i for i, p in enumerate(run_order([(r.algorithm, r.hv_mode) for r in runs]))}
    runs.sort(key=lambda r: (order[(r.algorithm, r.hv_mode)], str(r.row.get("av_replaces"))))
    if steps and runs:
        runs = _with_steps(snap, episode_id, runs, params)
    return EpisodeReplays(episode_id, logged, samples, runs, stale, params, said)


def _current(
    snap: Snapshot, reps: pl.DataFrame, eps: pl.DataFrame
) -> tuple[pl.DataFrame, list[dict[str, Any]]]:
    """The episode's replays made from its log as stored now, and the stale ones (why)."""
    if reps.height == 0:
        return reps, []
    txns = replay_status.log_txns(snap.records)
    _, stale = replay_status.split_stale(reps.to_pandas(), eps.to_pandas(), txns)
    if not len(stale):
        return reps, []
    bad = set(zip(stale["algorithm"], stale["hv_mode"], strict=True))
    pairs = zip(reps["algorithm"], reps["hv_mode"], strict=True)
    keep = pl.Series([(a, m) not in bad for a, m in pairs], dtype=pl.Boolean)
    return reps.filter(keep), stale.to_dict(orient="records")


def _store_set(snap: Snapshot) -> studyparams.Choice:
    """The store's recorded set (the defaults, saying why, when its sources disagree)."""
    try:
        return paramset.choose(snap)
    except studyparams.ParamsError as exc:
        return studyparams.Choice(Params(), "default", f"parameters: the defaults ({exc})")


def _said(hashes: list[str], store_hash: str) -> str:
    """Which parameter sets the replays were made with, beside the store's recorded set."""
    which = [h + (" (the store's recorded set)" if h == store_hash else "") for h in hashes]
    if len(hashes) == 1 and hashes[0] != store_hash:
        which = [f"{hashes[0]} (not the store's recorded set {store_hash})"]
    return f"replays: parameter set{'s' if len(hashes) > 1 else ''} {', '.join(which)}"


def _replays_params(
    snap: Snapshot, episode_id: str, hashes: list[str], known: Sequence[Params]
) -> tuple[Params, str]:
    """The parameter set the episode's replays were made with (recorded by their part, or
    one of ``known``: the store's set first), and which it is."""
    if len(hashes) != 1:
        counts = dict.fromkeys(hashes, 0)
        raise ReplayMismatch(
            replay_status.mixed_message(f"the replays of episode {episode_id!r}", hashes, counts)
        )
    p = paramset.replay_params(snap, hashes[0], tuple(known))
    if p is None:
        raise ReplayMismatch(
            f"the replays of episode {episode_id!r} were made under parameter set {hashes[0]}, "
            "which the store does not record (replayed by an earlier version) and which "
            "neither the store's set nor --params is: replay again (scpipe replay --store "
            "STORE) or give the --params that made them"
        )
    return p, _said(hashes, paramfile.params_hash(known[0]) if known else "")


def _with_steps(
    snap: Snapshot, episode_id: str, runs: list[StoredRun], params: Params
) -> list[StoredRun]:
    """``runs`` with their steps: stored, else re-simulated in the core and checked."""
    stored = pl.DataFrame()
    if "replay_samples" in snap.tables():
        where = episode_filter("replay_samples", [episode_id])
        stored = snap.read("replay_samples", where=where)
    out: list[StoredRun] = []
    one: inputs.LoggedEpisodes | None = None
    for r in runs:
        mine = stored
        if stored.height:
            mine = stored.filter(
                (pl.col("algorithm") == r.algorithm) & (pl.col("hv_mode") == r.hv_mode)
            )
        if mine.height:
            out.append(StoredRun(r.algorithm, r.hv_mode, r.row, mine.sort("k"), "replay_samples"))
            continue
        if one is None:
            drivers_of = {x.hv_mode for x in runs}  # the subject's drivers, where replayed
            one = inputs.load_episodes(snap, params, only=[episode_id], drivers_of=drivers_of)
            if one.n != 1:
                raise ReplayMismatch(
                    f"episode {episode_id!r} is a real-data pair (replayed in both roles): its "
                    "replays are not re-simulated one by one"
                )
        out.append(_resimulated(one, r, params, paramset.replay_extension(snap, r.params_hash)))
    return out


def _resimulated(
    one: inputs.LoggedEpisodes, r: StoredRun, params: Params, extend_s: float | None
) -> StoredRun:
    """``r`` with the steps of a replay in the core under ``params`` (the logged truck
    extended by ``extend_s``, as the stored replays were), whose ``replays`` row must be the
    stored one (every outcome within :data:`TOLERANCE`)."""
    rollout, out, crossing = run.replay_batch(
        one, r.algorithm, r.hv_mode, params, extend_s=extend_s
    )
    phash = paramfile.params_hash(params)
    again = pl.DataFrame(rows.replays(one, r.algorithm, r.hv_mode, rollout, out, crossing, phash))
    fresh = again.row(0, named=True)
    for column in tables.columns("replays"):
        if column in _NOT_OUTCOME:
            continue
        if not _same(r.row.get(column), fresh.get(column)):
            raise ReplayMismatch(
                f"the stored replay {r.name} of episode {r.row.get('episode_id')!r} does not "
                f"reproduce under its own parameter set {r.params_hash} ({column}: stored "
                f"{r.row.get(column)!r}, now {fresh.get(column)!r}): it was made by "
                f"scpipeline {r.row.get('version')} (this is {__version__}) or from other "
                "inputs; run scpipe replay --store STORE again"
            )
    steps = rows.replay_samples(one, r.algorithm, r.hv_mode, rollout, crossing, params)
    return StoredRun(r.algorithm, r.hv_mode, r.row, steps.sort("k"), "core")


def _same(a: Any, b: Any) -> bool:
    """Whether two stored values agree: numbers within :data:`TOLERANCE` (NaN = NaN),
    anything else equal (None = None)."""
    if isinstance(a, bool) or isinstance(b, bool) or a is None or b is None:
        return a == b
    if isinstance(a, int | float) and isinstance(b, int | float):
        fa, fb = float(a), float(b)
        if math.isnan(fa) or math.isnan(fb):
            return math.isnan(fa) and math.isnan(fb)
        return math.isclose(fa, fb, rel_tol=TOLERANCE, abs_tol=TOLERANCE)
    return bool(a == b)
