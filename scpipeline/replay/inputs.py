"""The logged episodes a replay starts from, read from the store ingest wrote.

:class:`LoggedEpisodes` holds a batch of episodes on the core's step grid from spawn,
ragged (no padding); its selections and concatenations are batches of the same kind, and
it pads the logs of a batch for the core when a replay runs it
(:attr:`LoggedEpisodes.logs`). :func:`load_episodes` reads the store's effective episodes:
the study's (the paper's crossing, docs/model.md section 1) and the real-data ones (each
its own crossing, replayed once per vehicle of the pair).

Only the store is read (the ``episodes``, ``samples``, ``crossings`` and ``paths`` tables),
never ingest's code; a shard reads only its own partitions, and a group of its episodes
(:func:`episode_groups`) only its episodes' rows there.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Collection, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import polars as pl

from scpipeline.common import replay_status
from scpipeline.contract import tables
from scpipeline.core import batch, geometry, realdata, types
from scpipeline.core import driver as drv
from scpipeline.core.params import Params
from scpipeline.replay import drivers
from scpipeline.store import Snapshot, Store
from scpipeline.store import episode_filter as _of_episodes

__all__ = [
    "TRAJECTORY",
    "LoggedEpisodes",
    "episode_groups",
    "load_episodes",
    "load_group",
    "shard_where",
]


#: The logged trajectory fields of an episode, on the core's step grid.
TRAJECTORY = ("av_s", "av_v", "av_a", "hv_s", "hv_v", "hv_a")


@dataclass(frozen=True)
class LoggedEpisodes:
    """Logged episodes prepared for the core (B episodes, from spawn).

    Per episode: its id, its subject ("" for real-data rows), the logged algorithm, the speed
    limit (km/h), the reactive driver's desired speed ``v_des`` (m/s), ``invalid_reason`` (""
    for a usable episode), and the traits of the subject's identified driver (``identified``)
    and, in a synthetic study, the simulator's own (``truth``), NaN where there are none
    (:mod:`scpipeline.replay.drivers`; loaded on request). Real-data episodes also have their
    own Crossing, which vehicle of the pair the AV replaces ("yielder"/"leader"; "av" for the
    study's episodes, whose Crossing is the paper's: ``None``) and the HV's cab preset ("" = the
    parameters' cab); ``None``: a batch of study episodes only. ``log_txn``: the write of
    the store part each episode's log was read from ("" unknown; None: none known), which
    its replays record. ``logged_length``: the steps actually logged, from spawn as ``length``
    (None: ``length``; a real-data log is given already extended past its last sample).

    The logs are ragged: trajectory field ``name`` (:data:`TRAJECTORY`; arc length m, speed m/s,
    acceleration m/s^2) of episode ``i`` is ``flat[name][start[i] : start[i] + length[i]]``,
    minus from ``entry[name]`` for the names in ``entry`` (arc length = entry - distance), from
    spawn; its first ``lead[i]`` steps come before switch-on (0 for real-data rows, whose logs
    start at switch-on). ``flat`` may be the store's whole sample columns (other episodes' rows
    are never read). :attr:`logs` pads them for the core, to this batch's own longest episode,
    so the memory a batch takes follows its episodes, not the store's longest log, from
    switch-on (:attr:`logs`) or from spawn (:attr:`spawn_logs`). :meth:`take` and :meth:`concat`
    give episodes of the same kind.
    """

    episode_id: list[str]
    subject_id: list[str]
    logged_algorithm: list[str]
    speed_limit_kmh: np.ndarray
    v_des: np.ndarray
    invalid_reason: list[str]
    identified: drv.DriverTraits
    truth: drv.DriverTraits
    flat: dict[str, np.ndarray] = field(metadata=batch.SHARED)
    start: np.ndarray
    length: np.ndarray
    lead: np.ndarray
    entry: dict[str, float] = field(default_factory=dict, metadata=batch.SHARED)
    crossings: list[geometry.Crossing | None] | None = None
    av_replaces: list[str] | None = None
    hv_cab: list[str] | None = None
    log_txn: list[str] | None = None
    logged_length: np.ndarray | None = None

    @property
    def n(self) -> int:
        return len(self.episode_id)

    def group_keys(self) -> list[str]:
        """Rows that can share one batch: the study's ("") or real data by (role, cab)."""
        if self.crossings is None or self.av_replaces is None or self.hv_cab is None:
            return [""] * self.n
        return [
            "" if c is None else f"{a}|{h}"
            for c, a, h in zip(self.crossings, self.av_replaces, self.hv_cab, strict=True)
        ]

    def take(self, idx: np.ndarray) -> LoggedEpisodes:
        """Episodes ``idx`` (an index array), sharing this one's flat columns (no copy of
        any step)."""
        return batch.take(self, np.asarray(idx, dtype=np.int64))

    @functools.cached_property
    def logs(self) -> tuple[types.Trajectory, types.Trajectory]:
        """The AV's and the truck's logs (B, T) from switch-on, padded with each episode's
        last sample (not valid) to one step beyond the longest of them: every log then ends
        with an invalid step, so a replay sees where each one runs out (``log_exhausted``)
        whatever the episodes it is batched with. Column-major: the rollout reads one step of
        every episode at a time. Computed once per batch."""
        return self._padded(self.start + self.lead, self.length - self.lead)

    @functools.cached_property
    def spawn_logs(self) -> tuple[types.Trajectory, types.Trajectory]:
        """The logs as :attr:`logs`, from spawn (step ``lead[i]`` is switch-on)."""
        return self._padded(self.start, self.length)

    def _padded(
        self, start: np.ndarray, length: np.ndarray
    ) -> tuple[types.Trajectory, types.Trajectory]:
        t_max = int(length.max()) + 1 if self.n else 1
        steps = np.arange(t_max)
        at = (start[None, :] + np.minimum(steps[:, None], length[None, :] - 1)).T
        valid = (steps[:, None] < length[None, :]).T
        av_s, av_v, av_a, hv_s, hv_v, hv_a = (self._column(name, at) for name in TRAJECTORY)
        return types.Trajectory(av_s, av_v, av_a, valid), types.Trajectory(hv_s, hv_v, hv_a, valid)

    def truck(self, extend: int, dt: float) -> types.Trajectory:
        """The truck's log (B, T) as a replay against it follows: :attr:`logs`' truck,
        continued past each episode's last logged sample at that sample's speed (arc length
        growing by ``v dt`` a step, acceleration 0) for ``extend`` steps, valid, then one
        invalid step (so a replay outlasting the extension too sees the log run out). Each
        episode's extension is its own, whatever the batch; computed once per batch."""
        cache: dict[tuple[int, float], types.Trajectory] = self.__dict__.setdefault("_trucks", {})
        key = (int(extend), float(dt))
        if key in cache:
            return cache[key]
        start, length = self.start + self.lead, self.length - self.lead  # from switch-on
        t_max = int(length.max()) + int(extend) + 1 if self.n else 1
        steps = np.arange(t_max)
        at = (start[None, :] + np.minimum(steps[:, None], length[None, :] - 1)).T
        beyond = np.maximum(steps[None, :] - (length[:, None] - 1), 0)
        s, v = self._column("hv_s", at), self._column("hv_v", at)
        a = np.where(beyond > 0, 0.0, self._column("hv_a", at))
        s = s + v * (beyond * dt)
        valid = (steps[:, None] < (length + int(extend))[None, :]).T
        cache[key] = types.Trajectory(
            np.asfortranarray(s), np.asfortranarray(v), np.asfortranarray(a), valid
        )
        return cache[key]

    def _column(self, name: str, at: np.ndarray) -> np.ndarray:
        x = self.flat[name][at].astype(float, copy=False)
        return x if name not in self.entry else self.entry[name] - x

    def _steps(self) -> np.ndarray:
        """Positions in ``flat`` of every step of every episode, in episode order."""
        total = int(self.length.sum())
        return np.repeat(self.start - (np.cumsum(self.length) - self.length), self.length) + (
            np.arange(total)
        )

    def subset(self, idx: np.ndarray) -> LoggedEpisodes:
        """Episodes ``idx`` with flat columns of their own steps only (to send to another
        process: no padding, nothing of the other episodes)."""
        sub = self.take(idx)
        at = sub._steps()
        flat = {name: sub._column(name, at) for name in TRAJECTORY}
        return _with_steps(sub, flat, sub.length)

    @staticmethod
    def empty() -> LoggedEpisodes:
        none = np.zeros(0, dtype=np.int64)
        flat = {name: np.zeros(0) for name in TRAJECTORY}
        nan = drivers.nan_traits(0)
        return LoggedEpisodes(
            [],
            [],
            [],
            np.zeros(0),
            np.zeros(0),
            [],
            nan,
            nan,
            flat,
            none,
            none,
            none,
            log_txn=[],
            logged_length=none,
        )

    @staticmethod
    def concat(*parts: LoggedEpisodes) -> LoggedEpisodes:
        """The episodes of every part, in order, with flat columns of their own steps."""
        parts = tuple(p for p in parts if p.n)
        if len(parts) == 1:
            return parts[0]
        if not parts:
            return LoggedEpisodes.empty()
        length = np.concatenate([p.length for p in parts])
        at = [p._steps() for p in parts]
        flat = {
            name: np.concatenate([p._column(name, a) for p, a in zip(parts, at, strict=True)])
            for name in TRAJECTORY
        }
        return _with_steps(batch.concat([_with_real_fields(p) for p in parts]), flat, length)


def _with_steps(
    episodes: LoggedEpisodes, flat: dict[str, np.ndarray], length: np.ndarray
) -> LoggedEpisodes:
    """``episodes`` with these flat columns, one block of ``length`` steps per episode in
    order (no entry: the arc lengths are in ``flat``)."""
    start = np.cumsum(length) - length
    return dataclasses.replace(episodes, flat=flat, start=start, length=length, entry={})


def _with_real_fields(p: LoggedEpisodes) -> LoggedEpisodes:
    """``p`` with its optional fields filled, so that parts concatenate: for study rows the
    real-data fields (the paper's crossing ``None``, the AV replacing the AV "av", the
    parameters' cab ""), an unknown log write (""), the logged length ``length``."""
    optional = (p.crossings, p.av_replaces, p.hv_cab, p.log_txn, p.logged_length)
    if all(x is not None for x in optional):
        return p
    return dataclasses.replace(
        p,
        crossings=list(p.crossings) if p.crossings is not None else [None] * p.n,
        av_replaces=list(p.av_replaces) if p.av_replaces is not None else ["av"] * p.n,
        hv_cab=list(p.hv_cab) if p.hv_cab is not None else [""] * p.n,
        log_txn=list(p.log_txn) if p.log_txn is not None else [""] * p.n,
        logged_length=p.length.copy() if p.logged_length is None else p.logged_length,
    )


#: The ``samples`` column each trajectory field of :class:`LoggedEpisodes` comes from.
SAMPLE_COLUMNS = {
    "av_s": "av_dist",
    "av_v": "av_speed",
    "av_a": "av_accel",
    "hv_s": "hv_dist",
    "hv_v": "hv_speed",
    "hv_a": "hv_accel",
}
#: The ``samples`` columns a replay reads (the others are never loaded).
SAMPLE_INPUTS = ("episode_id", "k", "t_s", *SAMPLE_COLUMNS.values())


def shard_where(shard: tuple[int, int]) -> pl.Expr:
    """A ``where`` selecting the store partitions shard ``(i, n)`` reads: the buckets
    (``tables.BUCKET``) with ``bucket % n == i`` (:func:`tables.shard_buckets`)."""
    return pl.col(tables.BUCKET).is_in(list(tables.shard_buckets(*shard)))


def _snapshot(store: Store | Snapshot) -> Snapshot:
    """The state of the store to read: a snapshot given, or the store's latest."""
    return store if isinstance(store, Snapshot) else store.snapshot()


def episode_groups(
    store: Store | Snapshot, shard: tuple[int, int], max_inputs: int
) -> list[list[str]]:
    """The shard's effective episodes in consecutive groups of at most ``max_inputs``
    replay inputs, about as few as that allows and of about equal size (a real-data
    episode is two inputs, :func:`load_episodes`, never split), in the order one load of
    the whole shard gives them: the study's by id, then the real-data ones by id. A
    replay loads one group at a time (:func:`load_group`), so its memory follows the
    group, not the shard nor the store. Reads two columns of the shard's episodes and
    the crossings' ids."""
    snap = _snapshot(store)
    where = shard_where(shard)
    eps = snap.read("episodes", columns=["episode_id", "failed"], where=where, ordered=False)
    if eps.height == 0:
        return []
    ids = eps.filter(~pl.col("failed").fill_null(False))["episode_id"].drop_nulls()
    cross = snap.read("crossings", columns=["episode_id"], ordered=False)
    real = set(cross["episode_id"].to_list()) if cross.height else set()
    every = sorted(set(ids.to_list()))
    ordered = [e for e in every if e not in real] + [e for e in every if e in real]
    if not ordered:
        return []
    weights = np.array([2 if e in real else 1 for e in ordered], dtype=np.int64)
    total = int(weights.sum())
    before = np.cumsum(weights) - weights
    # As few groups as the bound allows, of about equal size: input j goes to the group
    # its place in the inputs falls in (an episode of two inputs may push one over: then
    # one group more).
    n_groups = -(-total // max(max_inputs, 1))
    while True:
        which = before * n_groups // total
        sizes = np.bincount(which, weights=weights, minlength=n_groups)
        if sizes.max() <= max(max_inputs, 2) or n_groups >= len(ordered):
            break
        n_groups += 1
    cuts = np.searchsorted(which, np.arange(1, n_groups))
    return [g.tolist() for g in np.split(np.array(ordered, dtype=object), cuts) if g.size]


def load_episodes(
    store: Store | Snapshot,
    params: Params,
    shard: tuple[int, int] = (0, 1),
    only: Collection[str] | None = None,
    drivers_of: Collection[str] = (),
) -> LoggedEpisodes:
    """Effective episodes of the store (this shard's share, or just ``only``) on the core's
    step grid, from spawn: the study's episodes, then the real-data ones, each part
    sorted by id. Shard ``(i, n)`` holds the effective episodes
    of the buckets :func:`shard_where` selects: only those partitions of ``episodes`` and
    ``samples`` are read (with ``only``, only those episodes' rows in the partitions they
    are in). ``drivers_of``: the drivers to fill in, ``"identified"`` (the store's
    ``driver_traits``) and ``"true"`` (``driver_truth``); no other table is read."""
    where = shard_where(shard)
    if only is not None:
        where = where & _of_episodes("episodes", only)
    snap = _snapshot(store)  # one state of the store for every table read
    eps = snap.read("episodes", where=where, ordered=False)
    if eps.height == 0:
        return LoggedEpisodes.empty()
    eps = eps.sort("episode_id")
    if "failed" in eps.columns:
        eps = eps.filter(~pl.col("failed").fill_null(False))
    if eps.height == 0:
        return LoggedEpisodes.empty()
    ids = eps["episode_id"].to_list()
    txns = log_txns(snap)
    eps = eps.with_columns(
        pl.col("source").cast(pl.String).replace_strict(txns, default="").alias("_log_txn")
    )
    # Unordered: the samples are sorted by (episode_id, k), their key, where needed
    # (_episode_runs), which needs half the memory of the store-ordered read.
    samples = snap.read("samples", SAMPLE_INPUTS, _of_episodes("samples", ids), ordered=False)
    if samples.height == 0:
        return LoggedEpisodes.empty()
    real_ids: set[str] = set()
    cross = snap.read("crossings", where=pl.col("episode_id").is_in(ids))
    if cross.height:
        real_ids = set(cross["episode_id"].to_list()) & set(eps["episode_id"].to_list())
    if real_ids:
        real = _real_inputs(
            snap, eps.filter(pl.col("episode_id").is_in(list(real_ids))), cross, samples, params
        )
        eps = eps.filter(~pl.col("episode_id").is_in(list(real_ids)))
        loaded = LoggedEpisodes.concat(_study_inputs(eps, samples, params), real)
    else:
        loaded = _study_inputs(eps, samples, params)
    return _with_drivers(snap, loaded, drivers_of)


def _with_drivers(
    snap: Snapshot, episodes: LoggedEpisodes, drivers_of: Collection[str]
) -> LoggedEpisodes:
    """``episodes`` with the drivers ``drivers_of`` filled in from the store."""
    if not episodes.n or not drivers_of:
        return episodes
    identified, truth = episodes.identified, episodes.truth
    if "identified" in drivers_of and "driver_traits" in snap.tables():
        identified = drivers.episode_traits(snap.read("driver_traits"), episodes.episode_id)
    if "true" in drivers_of and "driver_truth" in snap.tables():
        truth = drivers.truth_traits(snap.read("driver_truth"), episodes.episode_id)
    return dataclasses.replace(episodes, identified=identified, truth=truth)


def log_txns(store: Store | Snapshot) -> dict[str, str]:
    """``{source: write}`` of every committed log part (key ``log:<source>``): the write
    (``_txn``) whose rows of ``episodes`` and ``samples`` a replay of its episodes reads."""
    return replay_status.log_txns(_snapshot(store).records)


def load_group(
    store: Store | Snapshot,
    params: Params,
    shard: tuple[int, int],
    group: Sequence[str],
    piece: int,
    drivers_of: Collection[str] = (),
) -> LoggedEpisodes:
    """``load_episodes(only=group)`` (``group``: from :func:`episode_groups`), read
    ``piece`` episodes at a time: each piece's frames are gone, its logs kept from
    spawn only, before the next is read, so memory holds the group's logs, not the
    frames they are read from. The same episodes, steps and values as one load
    (``drivers_of`` as there)."""
    snap = _snapshot(store)
    step = max(piece, 1)
    if len(group) <= step:
        return load_episodes(snap, params, shard, only=group, drivers_of=drivers_of)
    pieces = []
    for a in range(0, len(group), step):
        loaded = load_episodes(snap, params, shard, only=group[a : a + step], drivers_of=drivers_of)
        pieces.append(loaded.subset(np.arange(loaded.n)))
        del loaded
    return LoggedEpisodes.concat(*pieces)


# --------------------------------------------------------------------------------------------
# The study's episodes
# --------------------------------------------------------------------------------------------


def _runs_sorted(runs: pl.DataFrame, k: pl.Series) -> bool:
    """Whether samples with these episode runs (``rle`` of ``episode_id``) and steps ``k``
    are strictly increasing in (episode_id, k), i.e. sorting them would change nothing."""
    ids = runs["value"]
    if ids.null_count() or k.null_count():
        return False
    if ids.len() > 1 and not bool((ids.slice(1) > ids.slice(0, ids.len() - 1)).all()):
        return False
    lens = runs["len"].to_numpy().astype(np.int64)
    steps = k.to_numpy()
    up = np.diff(steps) > 0
    up[(np.cumsum(lens) - lens)[1:] - 1] = True  # the first row of an episode may go down
    return bool(up.all())


#: The ``samples`` columns a replay takes values from (after ``episode_id`` and ``k``).
_VALUES = ("t_s", *SAMPLE_COLUMNS.values())


def _episode_runs(
    eps: pl.DataFrame, samples: pl.DataFrame
) -> tuple[dict[str, np.ndarray], np.ndarray, np.ndarray, np.ndarray]:
    """``(value columns sorted by (episode_id, k), run lengths, run starts, run of each
    episode)``: each episode's samples are one run of rows, located by a join (vectorised
    over all episodes; the runs of other episodes are not read); -1: an episode without
    samples. The columns are gathered one at a time by one sort permutation, so memory
    never holds a sorted copy of the whole frame."""
    # Stores are usually written sorted: the sort is skipped when it would be a no-op.
    runs = samples.select(pl.col("episode_id").rle()).unnest("episode_id")
    perm = None
    if not _runs_sorted(runs, samples["k"]):
        perm = samples.select(pl.arg_sort_by(["episode_id", "k"])).to_series().to_numpy()
        ids = samples["episode_id"].gather(perm)
        runs = ids.rle().struct.unnest()
        del ids
    columns = {}
    for name in _VALUES:
        x = samples[name].to_numpy()
        columns[name] = x if perm is None else x[perm]
    lens = runs["len"].to_numpy().astype(np.int64)
    starts = np.cumsum(lens) - lens
    where = (
        eps.select("episode_id")
        .join(
            pl.DataFrame({"episode_id": runs["value"], "_run": np.arange(runs.height)}),
            on="episode_id",
            how="left",
            maintain_order="left",
        )["_run"]
        .fill_null(-1)
        .to_numpy()
    )
    return columns, lens, starts, where


def _kept_rows(
    values: dict[str, np.ndarray],
    on: np.ndarray,
    n_on: np.ndarray,
    lens: np.ndarray,
    run: np.ndarray,
    length: np.ndarray,
) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """``(flat columns, start)`` of :class:`LoggedEpisodes` for the runs ``run`` (of
    ``lens`` rows, ``n_on`` of them ``on``: those kept): one block of rows of the sample
    columns per episode when its times increase (a stored log's do); else (a NaN or
    unordered time) the kept rows are gathered into columns of their own."""
    on_rows = np.flatnonzero(on)
    on_start = (np.cumsum(n_on) - n_on)[run]
    first = on_rows[on_start]
    columns = {key: values[name] for key, name in SAMPLE_COLUMNS.items()}
    if bool(np.all(on_rows[on_start + length - 1] - first + 1 == length)):
        return columns, first
    kept_run = np.zeros(lens.size, dtype=bool)
    kept_run[run] = True
    rows = on & np.repeat(kept_run, lens)
    return {key: x[rows] for key, x in columns.items()}, np.cumsum(length) - length


def _path_reasons(kept: pl.DataFrame) -> np.ndarray:
    """Why an episode cannot be replayed because a logged vehicle left its path ("": it
    did not)."""

    def flag(name: str) -> np.ndarray:
        if name not in kept.columns:
            return np.zeros(kept.height, dtype=bool)
        return kept[name].cast(pl.Boolean).fill_null(False).to_numpy().astype(bool)

    hv_off, av_off = flag("hv_off_path"), flag("av_off_path")
    return np.where(
        hv_off, "logged truck leaves its path", np.where(av_off, "logged AV leaves its path", "")
    )


def _study_inputs(eps: pl.DataFrame, samples: pl.DataFrame, params: Params) -> LoggedEpisodes:
    """The study's episodes (the paper's crossing), ragged."""
    if eps.height == 0:
        return LoggedEpisodes.empty()
    crossing = geometry.paper_crossing(1, params.scenario)
    av_entry = float(crossing.av_entry_s[0])
    hv_entry = float(crossing.hv_entry_s[0])
    values, lens, starts, where = _episode_runs(eps, samples)
    t = values["t_s"]
    on = t >= -1e-9
    before = t < -1e-9  # NaN times are neither
    n_on = np.add.reduceat(on.astype(np.int64), starts)
    n_before = np.add.reduceat(before.astype(np.int64), starts)
    keep = np.flatnonzero(where >= 0)
    keep = keep[n_on[where[keep]] > 0]
    if keep.size == 0:
        return LoggedEpisodes.empty()
    run = where[keep]  # increasing: episodes and runs are both sorted by episode_id
    # From spawn (the first sample): the steps before switch-on lead each log.
    kept = on | before
    n_kept = np.add.reduceat(kept.astype(np.int64), starts)
    length = n_kept[run]
    columns, start = _kept_rows(values, kept, n_kept, lens, run, length)

    # v_des: the mean logged truck speed before switch-on (one sum per episode).
    hv_speed = values["hv_speed"].astype(float, copy=False)
    nb = n_before[run]
    sums = np.add.reduceat(np.where(before, hv_speed, 0.0), starts)[run]
    with np.errstate(invalid="ignore", divide="ignore"):
        v_des = np.where(nb > 0, sums / nb, hv_speed[starts[run]])
    v_des = np.maximum(v_des, 1.0)
    kept = eps[keep]
    subjects = kept["subject_id"] if "subject_id" in kept.columns else None
    return LoggedEpisodes(
        episode_id=kept["episode_id"].to_list(),
        subject_id=["" if s is None else str(s) for s in subjects]
        if subjects is not None
        else [""] * kept.height,
        logged_algorithm=[str(a) for a in kept["algorithm"].to_list()],
        speed_limit_kmh=kept["speed_limit_kmh"].cast(pl.Float64).to_numpy().copy(),
        v_des=v_des,
        invalid_reason=[str(x) for x in _path_reasons(kept)],
        identified=drivers.nan_traits(kept.height),
        truth=drivers.nan_traits(kept.height),
        flat=columns,
        start=start,
        length=length,
        lead=length - n_on[run],
        entry={"av_s": av_entry, "hv_s": hv_entry},
        log_txn=[str(x) for x in kept["_log_txn"].to_list()],
        logged_length=length.copy(),
    )


# --------------------------------------------------------------------------------------------
# Real-data episodes
# --------------------------------------------------------------------------------------------


def _real_inputs(
    store: Snapshot, eps: pl.DataFrame, cross: pl.DataFrame, samples: pl.DataFrame, params: Params
) -> LoggedEpisodes:
    """Real-data episodes, each twice: the AV replaces the yielder, then the leader.

    The stored episode has the yielder as AV and the leader as HV; for ``leader`` the roles
    (samples and Crossing) are swapped (see :func:`_real_row`)."""
    paths = store.read("paths", where=pl.col("episode_id").is_in(eps["episode_id"].to_list()))
    by_id = {r["episode_id"]: r for r in cross.iter_rows(named=True)}
    pts = {
        (key[0], key[1]): g.sort("point").select("x", "y").to_numpy()
        for key, g in paths.group_by(["episode_id", "role"], maintain_order=True)
    }
    groups = {
        key[0]: g.sort("k")
        for key, g in samples.filter(pl.col("episode_id").is_in(list(by_id))).group_by(
            ["episode_id"], maintain_order=True
        )
    }
    parts: list[LoggedEpisodes] = []
    for ep in eps.sort("episode_id").iter_rows(named=True):
        eid = ep["episode_id"]
        g, row = groups.get(eid), by_id[eid]
        if g is None or (eid, "av") not in pts or (eid, "hv") not in pts:
            continue
        for role in ("yielder", "leader"):
            c = realdata.crossing_of(pts[(eid, "av")], pts[(eid, "hv")], row, swap=role == "leader")
            parts.append(_real_row(ep, row, g, c, role, params))
    return LoggedEpisodes.concat(*parts)


def _real_row(
    ep: dict[str, Any],
    row: dict[str, Any],
    g: pl.DataFrame,
    c: geometry.Crossing,
    role: str,
    params: Params,
) -> LoggedEpisodes:
    """One real-data episode (its ``episodes`` row ``ep``, ``crossings`` row ``row`` and
    samples ``g``, sorted by step) with the AV in the place of ``role`` on crossing ``c``.

    Switch-on follows the core's rule: the first sample at which the HV is within
    ``switch_on_distance_m`` of the area (else the first sample: the data do not reach that
    far). Beyond its last sample the HV continues at its last speed
    (``realdata.EXTEND_S``), so that a replay lasting longer than the logged one still has
    an HV."""
    dt = params.scenario.dt
    n_ext = round(realdata.EXTEND_S / dt)
    swap = role == "leader"
    a, h = ("hv", "av") if swap else ("av", "hv")
    av_d, hv_d = g[f"{a}_dist"].to_numpy(), g[f"{h}_dist"].to_numpy()
    near = np.flatnonzero(hv_d <= params.scenario.switch_on_distance_m)
    k0 = int(near[0]) if near.size else 0
    hv_spd = g[f"{h}_speed"].to_numpy()
    v_des = float(hv_spd[:k0].mean()) if k0 > 0 else float(hv_spd[k0])

    def ext(x: np.ndarray, speed: np.ndarray | None = None) -> np.ndarray:
        tail = np.full(n_ext, x[-1])
        if speed is not None:
            tail = x[-1] + speed[-1] * dt * np.arange(1, n_ext + 1)
        return np.concatenate([x, tail])

    av_s = float(c.av_entry_s[0]) - av_d[k0:]
    hv_s = float(c.hv_entry_s[0]) - hv_d[k0:]
    hv_v = hv_spd[k0:]
    hv_a = np.concatenate([g[f"{h}_accel"].to_numpy()[k0:], np.zeros(n_ext)])
    flat = {
        "av_s": ext(av_s),
        "av_v": ext(g[f"{a}_speed"].to_numpy()[k0:]),
        "av_a": ext(g[f"{a}_accel"].to_numpy()[k0:]),
        "hv_s": ext(hv_s, hv_v),
        "hv_v": ext(hv_v),
        "hv_a": hv_a,
    }
    return LoggedEpisodes(
        episode_id=[ep["episode_id"]],
        subject_id=[""],
        logged_algorithm=[str(ep["algorithm"])],
        speed_limit_kmh=np.array([float(ep["speed_limit_kmh"])]),
        v_des=np.array([max(v_des, 1.0)]),
        invalid_reason=[""],
        identified=drivers.nan_traits(1),
        truth=drivers.nan_traits(1),
        flat=flat,
        start=np.zeros(1, dtype=np.int64),
        length=np.array([hv_s.size + n_ext], dtype=np.int64),
        lead=np.zeros(1, dtype=np.int64),
        crossings=[c],
        av_replaces=[role],
        hv_cab=[str(row["av_cab"] if swap else row["hv_cab"])],
        log_txn=[str(ep.get("_log_txn", ""))],
        logged_length=np.array([hv_s.size], dtype=np.int64),
    )
