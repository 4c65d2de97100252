"""Counterfactual replays of logged episodes in the one core (`scpipe replay`).

For every effective episode, each algorithm takes over the AV at the switch-on point from
the logged AV state; the truck either follows its logged trajectory whatever the AV does
(``hv_mode="log"``, open loop, as Waymax and nuPlan do) or is the reactive truck-driver
model of MODEL.md section 9 initialised from the logged truck state (``"reactive"``).

Decisions (named in :data:`REACTIVE_TRAITS`): the reactive driver's desired speed is the
truck's mean logged speed between spawn and switch-on (the subject's own driving before the
algorithm acted); its other traits are the middle of the model's ranges, because a log does
not reveal them; its random stream is seeded from the episode id.

Replaying the logged algorithm with ``hv_mode="log"`` must reproduce the logged AV
trajectory: the largest position deviation is stored as ``fidelity_m``.
"""

from __future__ import annotations

import dataclasses
import hashlib
import itertools
import time
from collections.abc import Callable, Collection, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl

from scpipeline import __version__
from scpipeline.common import paramfile
from scpipeline.common.parallel import process_pool
from scpipeline.contract import tables, vocabulary
from scpipeline.core import driver as drv
from scpipeline.core import geometry, metrics, realdata, rollout
from scpipeline.core.params import Params
from scpipeline.store import Store

__all__ = [
    "REACTIVE_TRAITS",
    "LoggedEpisodes",
    "ReplaySummary",
    "load_episodes",
    "load_inputs",
    "replay",
    "replay_batch",
]

REACTIVE_TRAITS = "v_des = mean logged truck speed spawn->switch-on; other traits mid-range"


@dataclass(frozen=True)
class ReplayInputs:
    """Logged episodes prepared for the core (B episodes, T steps from switch-on)."""

    episode_id: list[str]
    logged_algorithm: list[str]
    speed_limit_kmh: np.ndarray
    av_s: np.ndarray
    av_v: np.ndarray
    av_a: np.ndarray
    hv_s: np.ndarray
    hv_v: np.ndarray
    hv_a: np.ndarray
    valid: np.ndarray
    v_des: np.ndarray
    invalid_reason: list[str]
    #: Real-data episodes (issue 9): per row its own Crossing, which vehicle of the pair the
    #: AV replaces ("yielder"/"leader"; "av" for the study's episodes, whose Crossing is the
    #: paper's: ``None``) and the HV's cab preset ("" = the parameters' cab).
    crossings: list[geometry.Crossing | None] | None = None
    av_replaces: list[str] | None = None
    hv_cab: list[str] | None = None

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

    def take(self, idx: np.ndarray) -> ReplayInputs:
        def lst(x: list[str]) -> list[str]:
            return [x[i] for i in idx]

        return ReplayInputs(
            lst(self.episode_id),
            lst(self.logged_algorithm),
            self.speed_limit_kmh[idx],
            self.av_s[idx],
            self.av_v[idx],
            self.av_a[idx],
            self.hv_s[idx],
            self.hv_v[idx],
            self.hv_a[idx],
            self.valid[idx],
            self.v_des[idx],
            lst(self.invalid_reason),
            None if self.crossings is None else [self.crossings[i] for i in idx],
            None if self.av_replaces is None else lst(self.av_replaces),
            None if self.hv_cab is None else lst(self.hv_cab),
        )


#: The logged trajectory columns of :class:`ReplayInputs`, on the core's step grid.
TRAJECTORY = ("av_s", "av_v", "av_a", "hv_s", "hv_v", "hv_a")


@dataclass(frozen=True)
class LoggedEpisodes:
    """Logged episodes from switch-on, ragged: trajectory column ``name``
    (:data:`TRAJECTORY`) of episode ``i`` is ``flat[name][start[i] : start[i] + length[i]]``,
    minus from ``entry[name]`` for the names in ``entry`` (arc length = entry - distance).
    :meth:`take` pads a sub-batch to its own longest episode: a store-wide padding to the
    longest log cost gigabytes and seconds. ``flat`` may be the store's whole sample columns
    (other episodes' rows are never read).

    ``meta``: the per-episode fields of :class:`ReplayInputs`, with (n, 0) trajectories."""

    meta: ReplayInputs
    flat: dict[str, np.ndarray]
    start: np.ndarray
    length: np.ndarray
    entry: dict[str, float] = dataclasses.field(default_factory=dict)

    @property
    def n(self) -> int:
        return self.meta.n

    def _column(self, name: str, at: np.ndarray) -> np.ndarray:
        x = self.flat[name][at].astype(float, copy=False)
        return x if name not in self.entry else self.entry[name] - x

    def take(self, idx: np.ndarray) -> ReplayInputs:
        """Episodes ``idx`` as :class:`ReplayInputs`, padded with each one's last sample
        (not valid) to one step beyond the longest of them: every log then ends with an
        invalid step, so a replay sees where each one runs out (``log_exhausted``) whatever
        the episodes it is batched with."""
        idx = np.asarray(idx, dtype=np.int64)
        length = self.length[idx]
        t_max = int(length.max()) + 1 if idx.size else 1
        steps = np.arange(t_max)
        # Column-major (B, T): the rollout reads one step of every episode at a time.
        at = (self.start[idx][None, :] + np.minimum(steps[:, None], length[None, :] - 1)).T
        return dataclasses.replace(
            self.meta.take(idx),
            av_s=self._column("av_s", at),
            av_v=self._column("av_v", at),
            av_a=self._column("av_a", at),
            hv_s=self._column("hv_s", at),
            hv_v=self._column("hv_v", at),
            hv_a=self._column("hv_a", at),
            valid=(steps[:, None] < length[None, :]).T,
        )

    def _steps(self) -> np.ndarray:
        """Positions in ``flat`` of every step of every episode, in episode order."""
        total = int(self.length.sum())
        return np.repeat(self.start - (np.cumsum(self.length) - self.length), self.length) + (
            np.arange(total)
        )

    def select(self, idx: np.ndarray) -> LoggedEpisodes:
        """Episodes ``idx``, sharing this one's flat columns (no copy of any step)."""
        idx = np.asarray(idx, dtype=np.int64)
        return LoggedEpisodes(
            self.meta.take(idx), self.flat, self.start[idx], self.length[idx], self.entry
        )

    def subset(self, idx: np.ndarray) -> LoggedEpisodes:
        """Episodes ``idx`` with flat columns of their own steps only (to send to another
        process: no padding, nothing of the other episodes)."""
        sub = self.select(idx)
        at = sub._steps()
        length = sub.length
        flat = {name: sub._column(name, at) for name in TRAJECTORY}
        return LoggedEpisodes(sub.meta, flat, np.cumsum(length) - length, length)

    @staticmethod
    def empty() -> LoggedEpisodes:
        return LoggedEpisodes.of(_empty())

    @staticmethod
    def of(inp: ReplayInputs) -> LoggedEpisodes:
        """The ragged form of padded inputs (each row's valid steps come first)."""
        length = inp.valid.sum(axis=1).astype(np.int64)
        flat = {name: getattr(inp, name)[inp.valid] for name in TRAJECTORY}
        e = np.zeros((inp.n, 0))
        meta = dataclasses.replace(
            inp, av_s=e, av_v=e, av_a=e, hv_s=e, hv_v=e, hv_a=e, valid=e.astype(bool)
        )
        return LoggedEpisodes(meta, flat, np.cumsum(length) - length, length)

    @staticmethod
    def concat(*parts: LoggedEpisodes) -> LoggedEpisodes:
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
        meta = _concat_inputs(*(p.meta for p in parts))
        return LoggedEpisodes(meta, flat, np.cumsum(length) - length, length)


@dataclass(frozen=True)
class ReplaySummary:
    episodes: int
    replays: int
    invalid: int
    fidelity_max_m: float
    params_hash: str
    shard: tuple[int, int]
    #: Time spent in each "algorithm/mode" (rollouts, metrics and rows, summed over the
    #: chunks, in whichever process ran them), s; for benchmarks, not in :meth:`to_dict`
    #: (whose output is the same for the same inputs).
    seconds: dict[str, float] = dataclasses.field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return {
            "episodes": self.episodes,
            "replays": self.replays,
            "invalid": self.invalid,
            "fidelity_max_m": self.fidelity_max_m,
            "params_hash": self.params_hash,
            "shard": list(self.shard),
        }


def _seed(episode_id: str) -> int:
    return int.from_bytes(hashlib.sha256(episode_id.encode()).digest()[:8], "little") >> 1


#: The ``samples`` columns a replay reads (the others are never loaded).
SAMPLE_INPUTS = (
    "episode_id",
    "k",
    "t_s",
    "av_dist",
    "av_speed",
    "av_accel",
    "hv_dist",
    "hv_speed",
    "hv_accel",
)


def load_inputs(
    store: Store,
    params: Params,
    shard: tuple[int, int] = (0, 1),
    only: Collection[str] | None = None,
) -> ReplayInputs:
    """Effective episodes of the store (this shard's share, or just ``only``) on the core's
    step grid, from switch-on, padded to the longest (see :func:`load_episodes`)."""
    episodes = load_episodes(store, params, shard, only)
    return episodes.take(np.arange(episodes.n))


def load_episodes(
    store: Store,
    params: Params,
    shard: tuple[int, int] = (0, 1),
    only: Collection[str] | None = None,
) -> LoggedEpisodes:
    """:func:`load_inputs` in ragged form (no padding): the study's episodes, then the
    real-data ones."""
    eps = store.read("episodes")
    if eps.height == 0:
        return LoggedEpisodes.empty()
    eps = eps.sort("episode_id")
    if only is not None:
        eps = eps.filter(pl.col("episode_id").is_in(list(only)))
    if "failed" in eps.columns:
        eps = eps.filter(~pl.col("failed").fill_null(False))
    i, n = shard
    eps = eps.with_row_index("_row").filter(pl.col("_row") % n == i).drop("_row")
    samples = store.read("samples", columns=SAMPLE_INPUTS)
    if eps.height == 0 or samples.height == 0:
        return LoggedEpisodes.empty()
    real_ids: set[str] = set()
    cross = store.read("crossings")
    if cross.height:
        real_ids = set(cross["episode_id"].to_list()) & set(eps["episode_id"].to_list())
    if real_ids:
        real = _real_inputs(
            store, eps.filter(pl.col("episode_id").is_in(list(real_ids))), cross, samples, params
        )
        eps = eps.filter(~pl.col("episode_id").is_in(list(real_ids)))
        return LoggedEpisodes.concat(_study_inputs(eps, samples, params), LoggedEpisodes.of(real))
    return _study_inputs(eps, samples, params)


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


def _study_inputs(eps: pl.DataFrame, samples: pl.DataFrame, params: Params) -> LoggedEpisodes:
    """The study's episodes (the paper's crossing), ragged."""
    if eps.height == 0:
        return LoggedEpisodes.empty()
    crossing = geometry.paper_crossing(1, params.scenario)
    av_entry = float(crossing.av_entry_s[0])
    hv_entry = float(crossing.hv_entry_s[0])
    # Sorted by episode, each episode is one run of rows, located by a join (vectorised over
    # all episodes; no per-episode frames; the runs of other episodes are not read). Stores
    # are usually written sorted: the (costly) sort is skipped when (episode_id, k) already
    # increases strictly, as it would be a no-op.
    runs = samples.select(pl.col("episode_id").rle()).unnest("episode_id")
    if not _runs_sorted(runs, samples["k"]):
        samples = samples.sort(["episode_id", "k"])
        runs = samples.select(pl.col("episode_id").rle()).unnest("episode_id")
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
    t = samples["t_s"].to_numpy()
    on = t >= -1e-9
    before = t < -1e-9  # NaN times are neither
    n_on = np.add.reduceat(on.astype(np.int64), starts)
    n_before = np.add.reduceat(before.astype(np.int64), starts)
    keep = np.flatnonzero(where >= 0)
    keep = keep[n_on[where[keep]] > 0]
    if keep.size == 0:
        return LoggedEpisodes.empty()
    run = where[keep]  # increasing: episodes and runs are both sorted by episode_id
    length = n_on[run]
    # Each episode's samples from switch-on: one block of rows of the sample columns when
    # its times increase (a stored log's do); else (a NaN or unordered time) the kept rows
    # are gathered into columns of their own.
    on_rows = np.flatnonzero(on)
    on_start = (np.cumsum(n_on) - n_on)[run]
    first = on_rows[on_start]
    contiguous = bool(np.all(on_rows[on_start + length - 1] - first + 1 == length))
    names = {
        "av_s": "av_dist",
        "av_v": "av_speed",
        "av_a": "av_accel",
        "hv_s": "hv_dist",
        "hv_v": "hv_speed",
        "hv_a": "hv_accel",
    }
    columns = {key: samples[name].to_numpy() for key, name in names.items()}
    hv_speed = columns["hv_v"].astype(float, copy=False)  # all rows, for v_des below
    if contiguous:
        start = first
    else:
        kept_run = np.zeros(runs.height, dtype=bool)
        kept_run[run] = True
        rows = on & np.repeat(kept_run, lens)
        columns = {key: x[rows] for key, x in columns.items()}
        start = np.cumsum(length) - length

    # v_des: the mean logged truck speed before switch-on (one sum per episode).
    nb = n_before[run]
    sums = np.add.reduceat(np.where(before, hv_speed, 0.0), starts)[run]
    with np.errstate(invalid="ignore", divide="ignore"):
        v_des = np.where(nb > 0, sums / nb, hv_speed[starts[run]])
    v_des = np.maximum(v_des, 1.0)
    kept = eps[keep]

    def flag(name: str) -> np.ndarray:
        if name not in kept.columns:
            return np.zeros(keep.size, dtype=bool)
        return kept[name].cast(pl.Boolean).fill_null(False).to_numpy().astype(bool)

    hv_off, av_off = flag("hv_off_path"), flag("av_off_path")
    reasons = np.where(
        hv_off, "logged truck leaves its path", np.where(av_off, "logged AV leaves its path", "")
    )
    empty = np.zeros((keep.size, 0))
    meta = ReplayInputs(
        episode_id=kept["episode_id"].to_list(),
        logged_algorithm=[str(a) for a in kept["algorithm"].to_list()],
        speed_limit_kmh=kept["speed_limit_kmh"].cast(pl.Float64).to_numpy().copy(),
        av_s=empty,
        av_v=empty,
        av_a=empty,
        hv_s=empty,
        hv_v=empty,
        hv_a=empty,
        valid=empty.astype(bool),
        v_des=v_des,
        invalid_reason=[str(x) for x in reasons],
    )
    return LoggedEpisodes(meta, columns, start, length, {"av_s": av_entry, "hv_s": hv_entry})


def _real_inputs(
    store: Store, eps: pl.DataFrame, cross: pl.DataFrame, samples: pl.DataFrame, params: Params
) -> ReplayInputs:
    """Real-data episodes, each twice: the AV replaces the yielder, then the leader.

    The stored episode has the yielder as AV and the leader as HV; for ``leader`` the roles
    (samples and Crossing) are swapped. Switch-on follows the core's rule: the first sample
    at which the HV is within ``switch_on_distance_m`` of the area (else the first sample:
    the data do not reach that far). Beyond its last sample the HV continues at its last
    speed (``realdata.EXTEND_S``), so that a replay lasting longer than the logged one
    still has an HV.
    """

    paths = store.read("paths")
    dt = params.scenario.dt
    n_ext = round(realdata.EXTEND_S / dt)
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
    parts: list[ReplayInputs] = []
    for ep in eps.sort("episode_id").iter_rows(named=True):
        eid = ep["episode_id"]
        g, row = groups.get(eid), by_id[eid]
        if g is None or (eid, "av") not in pts or (eid, "hv") not in pts:
            continue
        for role in ("yielder", "leader"):
            swap = role == "leader"
            c = realdata.crossing_of(pts[(eid, "av")], pts[(eid, "hv")], row, swap=swap)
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
            m = hv_s.size + n_ext
            parts.append(
                ReplayInputs(
                    episode_id=[eid],
                    logged_algorithm=[str(ep["algorithm"])],
                    speed_limit_kmh=np.array([float(ep["speed_limit_kmh"])]),
                    av_s=ext(av_s)[None],
                    av_v=ext(g[f"{a}_speed"].to_numpy()[k0:])[None],
                    av_a=ext(g[f"{a}_accel"].to_numpy()[k0:])[None],
                    hv_s=ext(hv_s, hv_v)[None],
                    hv_v=ext(hv_v)[None],
                    hv_a=hv_a[None],
                    valid=np.ones((1, m), dtype=bool),
                    v_des=np.array([max(v_des, 1.0)]),
                    invalid_reason=[""],
                    crossings=[c],
                    av_replaces=[role],
                    hv_cab=[str(row["av_cab"] if swap else row["hv_cab"])],
                )
            )
    return _concat_inputs(*parts) if parts else _empty()


def _concat_inputs(*parts: ReplayInputs) -> ReplayInputs:
    """Stack inputs (time axes padded as ``load_inputs`` pads: last value, not valid)."""
    parts = tuple(p for p in parts if p.n)
    if not parts:
        return _empty()
    if len(parts) == 1 and parts[0].crossings is not None:
        return parts[0]
    t_max = max(p.av_s.shape[1] for p in parts)

    def pad(name: str) -> np.ndarray:
        out = []
        for p in parts:
            a = getattr(p, name)
            extra = t_max - a.shape[1]
            if name == "valid":
                out.append(np.pad(a, ((0, 0), (0, extra)), constant_values=False))
            else:
                out.append(np.pad(a, ((0, 0), (0, extra)), mode="edge"))
        return np.concatenate(out)

    def lst(p: ReplayInputs, name: str, default: Any) -> list[Any]:
        v = getattr(p, name)
        return list(v) if v is not None else [default] * p.n

    return ReplayInputs(
        episode_id=[e for p in parts for e in p.episode_id],
        logged_algorithm=[e for p in parts for e in p.logged_algorithm],
        speed_limit_kmh=np.concatenate([p.speed_limit_kmh for p in parts]),
        av_s=pad("av_s"),
        av_v=pad("av_v"),
        av_a=pad("av_a"),
        hv_s=pad("hv_s"),
        hv_v=pad("hv_v"),
        hv_a=pad("hv_a"),
        valid=pad("valid"),
        v_des=np.concatenate([p.v_des for p in parts]),
        invalid_reason=[e for p in parts for e in p.invalid_reason],
        crossings=[e for p in parts for e in lst(p, "crossings", None)],
        av_replaces=[e for p in parts for e in lst(p, "av_replaces", "av")],
        hv_cab=[e for p in parts for e in lst(p, "hv_cab", "")],
    )


def _empty() -> ReplayInputs:
    z = np.zeros((0, 1))
    return ReplayInputs([], [], np.zeros(0), z, z, z, z, z, z, z.astype(bool), np.zeros(0), [])


def batch_setting(inp: ReplayInputs, params: Params) -> tuple[geometry.Crossing, Params]:
    """The crossing of a batch of replay inputs and the parameters it runs with: the
    paper's crossing for study episodes; for real-data rows (one group key) their own
    crossings, with the HV's cab and the real-data post-end time."""
    keys = set(inp.group_keys())
    if keys == {""}:
        return geometry.paper_crossing(inp.n, params.scenario), params

    if len(keys) != 1 or inp.crossings is None or inp.hv_cab is None:
        raise ValueError("replay_batch: mixed study/real-data rows (group them first)")
    crossing = geometry.concat([c for c in inp.crossings if c is not None])
    return crossing, realdata.real_params(params, inp.hv_cab[0])


def replay_batch(
    inp: ReplayInputs,
    algorithm: str,
    hv_mode: str,
    params: Params,
    *,
    record: bool = True,
    setting: tuple[geometry.Crossing, Params] | None = None,
) -> tuple[rollout.Rollout, metrics.Outcomes, geometry.Crossing]:
    """One batched rollout of ``algorithm`` against the logged episodes ``inp``.

    ``record=False``: outcomes only (no per-step arrays; see ``rollout(record=False)``).
    With ``hv_mode="log"`` the rollout tracks its deviation from the logged AV
    (``Rollout.av_deviation_m``, the fidelity of a self-replay).

    Real-data rows (their own Crossing) must share one :meth:`ReplayInputs.group_keys` key
    (``replay`` groups them): their params get the HV's cab and the real-data post-end time.
    ``setting``: :func:`batch_setting` of ``inp``, if the caller has it already.
    """
    n = inp.n
    crossing, params = setting if setting is not None else batch_setting(inp, params)
    start = rollout.Start(
        av_s=inp.av_s[:, 0],
        av_v=inp.av_v[:, 0],
        av_a=inp.av_a[:, 0],
        hv_s=inp.hv_s[:, 0],
        hv_v=inp.hv_v[:, 0],
        hv_a=inp.hv_a[:, 0],
        speed_limit_kmh=inp.speed_limit_kmh,
        switched_on=np.ones(n, dtype=bool),
    )
    hv_log = rollout.Trajectory(inp.hv_s, inp.hv_v, inp.hv_a, inp.valid)
    traits = drv.default_traits(inp.v_des, params.driver)
    traits = drv.DriverTraits(inp.v_des, traits.tau_detect, traits.rho, traits.g_crit, traits.g_0)
    seeds = np.array([_seed(e) for e in inp.episode_id], dtype=np.int64)
    r = rollout.rollout(
        crossing,
        start,
        algorithm=algorithm,
        hv_mode=hv_mode,
        params=params,
        hv_log=hv_log if hv_mode == "log" else None,
        traits=traits,
        seeds=seeds,
        record=record,
        av_reference=rollout.Trajectory(inp.av_s, inp.av_v, inp.av_a, inp.valid)
        if hv_mode == "log"
        else None,
    )
    return r, metrics.compute(r, crossing, params, inp.speed_limit_kmh), crossing


def _const(value: str, n: int) -> pl.Series:
    return (
        pl.Series([value], dtype=pl.String).new_from_index(0, n)
        if n
        else pl.Series([], dtype=pl.String)
    )


def _column(vals: np.ndarray) -> pl.Series | list[Any]:
    """A metric's values as ``replays`` stores them: numeric and bool arrays as they are
    (ints as Int64, floats as Float64), anything else value by value."""
    kind = vals.dtype.kind
    if kind == "b":
        return pl.Series(vals, dtype=pl.Boolean)
    if kind in "iu":
        return pl.Series(vals.astype(np.int64), dtype=pl.Int64)
    if kind == "f":
        return pl.Series(vals.astype(np.float64), dtype=pl.Float64)
    return [v.item() if isinstance(v, np.generic) else v for v in vals]


def _rows(
    inp: ReplayInputs,
    algorithm: str,
    hv_mode: str,
    r: rollout.Rollout,
    out: metrics.Outcomes,
    crossing: geometry.Crossing,
    phash: str,
) -> dict[str, pl.Series | list[Any]]:
    n = inp.n
    self_replay = (np.asarray(inp.logged_algorithm, dtype=object) == algorithm) & (hv_mode == "log")
    dev = r.av_deviation_m if r.av_deviation_m is not None else np.full(n, np.nan)
    fidelity = np.where(self_replay, dev, np.nan)
    # Invalid cases are flagged, not counted as failures.
    av_s0, hv_s0 = inp.av_s[:, 0].astype(float), inp.hv_s[:, 0].astype(float)
    ax, ay, ac, as_ = crossing.av_path.frame(av_s0)
    hx, hy, hc, hs = crossing.hv_path.frame(hv_s0)
    overlap0 = geometry.rectangles_overlap(
        ax,
        ay,
        ac,
        as_,
        crossing.av_length,
        crossing.av_width,
        hx,
        hy,
        hc,
        hs,
        crossing.hv_length,
        crossing.hv_width,
    )
    given = np.asarray(inp.invalid_reason, dtype=object).reshape(n)
    reasons = np.where(
        given != "",
        given,
        np.where(
            overlap0,
            "start state already overlaps the other vehicle",
            np.where(
                r.log_exhausted,
                "logged truck trajectory ends before the replayed interaction does",
                np.where(~r.ended, "interaction did not end within the rollout", ""),
            ),
        ),
    )
    cols: dict[str, pl.Series | list[Any]] = {
        "episode_id": pl.Series(inp.episode_id, dtype=pl.String),
        "algorithm": _const(algorithm, n),
        "hv_mode": _const(hv_mode, n),
        "logged_algorithm": pl.Series(inp.logged_algorithm, dtype=pl.String),
        "fidelity_m": pl.Series(fidelity.astype(np.float64), dtype=pl.Float64),
        "invalid_reason": pl.Series(reasons.tolist(), dtype=pl.String),
        "params_hash": _const(phash, n),
        "version": _const(__version__, n),
    }
    for name, vals in out.values.items():
        cols[name] = _column(np.asarray(vals))
        cols[f"{name}_valid"] = pl.Series(np.asarray(out.valid[name], dtype=bool))
    cols["speed_bin"] = pl.Series([str(x) for x in out.speed_bin], dtype=pl.String)
    # Issue 9: which vehicle the AV replaced ("av" for the study's episodes) and where the
    # replay switched on (distances of both to the conflict area, m).
    roles = list(inp.av_replaces) if inp.av_replaces is not None else ["av"] * n
    cols["av_replaces"] = pl.Series(roles, dtype=pl.String)
    cols["av_switch_on_dist_m"] = pl.Series(crossing.av_entry_s - av_s0, dtype=pl.Float64)
    cols["hv_switch_on_dist_m"] = pl.Series(crossing.hv_entry_s - hv_s0, dtype=pl.Float64)
    return cols


def _sample_rows(
    inp: ReplayInputs,
    algorithm: str,
    hv_mode: str,
    r: rollout.Rollout,
    crossing: geometry.Crossing,
    params: Params,
) -> pl.DataFrame:
    """The per-step arrays of a recorded replay batch, one row per valid step
    (the ``replay_samples`` table); ``t_s`` from switch-on (the replay's step 0)."""
    rows, k = np.nonzero(r.valid)
    ax, ay, _, _ = crossing.av_path.frame(r.av_s)
    hx, hy, _, _ = crossing.hv_path.frame(r.hv_s)
    f, _, hidden = rollout.visibility_now(crossing, r.av_s, r.hv_s, params)
    decision = vocabulary.decision_labels(r.decision[rows, k])
    ids = np.asarray(inp.episode_id, dtype=object)[rows]

    def col(a: np.ndarray) -> pl.Series:
        return pl.Series(np.asarray(a[rows, k], dtype=np.float64), dtype=pl.Float64)

    cols: dict[str, pl.Series] = {
        "episode_id": pl.Series(ids.tolist(), dtype=pl.String),
        "algorithm": _const(algorithm, rows.size),
        "hv_mode": _const(hv_mode, rows.size),
        "k": pl.Series(k.astype(np.int64), dtype=pl.Int64),
        "t_s": pl.Series(k * r.dt, dtype=pl.Float64),
        "av_x": col(ax),
        "av_y": col(ay),
        "av_speed": col(r.av_v),
        "av_accel": col(r.av_a),
        "hv_x": col(hx),
        "hv_y": col(hy),
        "hv_speed": col(r.hv_v),
        "hv_accel": col(r.hv_a),
        "av_dist": pl.Series(crossing.av_entry_s[rows] - r.av_s[rows, k], dtype=pl.Float64),
        "hv_dist": pl.Series(crossing.hv_entry_s[rows] - r.hv_s[rows, k], dtype=pl.Float64),
        "visibility": col(f),
        "in_blind_zone": pl.Series(hidden[rows, k], dtype=pl.Boolean),
        "av_cmd": col(r.av_cmd),
        "decision": pl.Series(decision.tolist(), dtype=pl.String),
    }
    assert tuple(cols) == tables.columns("replay_samples")
    return pl.DataFrame(cols)


def _replay_chunk(
    args: tuple[LoggedEpisodes, Sequence[str], Sequence[str], Params, bool, np.ndarray],
) -> tuple[pl.DataFrame, pl.DataFrame | None, dict[str, float]]:
    """``(replays rows, replay_samples rows or None, seconds per "algorithm/mode")`` of one
    batch of episodes (padded here), with a ``_pos`` column: each row's position in the
    whole inputs (``positions``)."""
    episodes, algorithms, hv_modes, params, samples, positions = args
    inp = episodes.take(np.arange(episodes.n))
    phash = paramfile.params_hash(params)
    frames = []
    sample_frames = []
    keys = inp.group_keys()
    groups = [np.array([j for j, k in enumerate(keys) if k == g]) for g in dict.fromkeys(keys)]
    # Each group's inputs, crossing and parameters, once for all algorithms and HV modes.
    subs = [inp if idx.size == inp.n else inp.take(idx) for idx in groups]
    settings = [batch_setting(sub, params) for sub in subs]
    seconds: dict[str, float] = {}
    for alg in algorithms:
        for mode in hv_modes:
            t0 = time.perf_counter()
            for idx, sub, setting in zip(groups, subs, settings, strict=True):
                r, out, crossing = replay_batch(
                    sub, alg, mode, params, record=samples, setting=setting
                )
                pos = positions[idx]
                rows = pl.DataFrame(_rows(sub, alg, mode, r, out, crossing, phash))
                frames.append(rows.with_columns(_pos=pl.Series(pos, dtype=pl.Int64)))
                if samples:
                    steps = _sample_rows(sub, alg, mode, r, crossing, setting[1])
                    at = pos[np.nonzero(r.valid)[0]]
                    sample_frames.append(steps.with_columns(_pos=pl.Series(at, dtype=pl.Int64)))
            seconds[f"{alg}/{mode}"] = time.perf_counter() - t0
    table = pl.concat(frames, how="vertical_relaxed")
    steps_table = pl.concat(sample_frames, how="vertical_relaxed") if samples else None
    return table, steps_table, seconds


def _input_order(table: pl.DataFrame) -> pl.DataFrame:
    """Rows sorted by algorithm, HV mode and the position ``_pos`` of their episode in the
    inputs (stable: the steps of one replay keep their order), whatever the chunks."""
    modes = {m: i for i, m in enumerate(vocabulary.REPLAY_HV_MODES)}
    algs = {a: i for i, a in enumerate(vocabulary.ALGORITHMS)}
    return (
        table.with_columns(
            pl.col("algorithm").replace_strict(algs, return_dtype=pl.Int64).alias("_alg"),
            pl.col("hv_mode").replace_strict(modes, return_dtype=pl.Int64).alias("_mode"),
        )
        .sort(["_alg", "_mode", "_pos"], maintain_order=True)
        .drop(["_pos", "_alg", "_mode"])
    )


#: Effective episodes (per shard) from which ``replay(workers=N > 1)`` uses worker processes.
POOL_MIN_EPISODES = 1000


def _warm() -> None:
    """A no-op run in each worker as the pool starts: importing this module is the work."""


def _batches(length: np.ndarray, chunk: int, workers: int, max_cells: int) -> list[tuple[int, int]]:
    """Consecutive ranges of episodes sorted by logged ``length`` (ascending) to run as one
    batch each: the fewest, in a multiple of ``workers``, that hold about equal shares of
    the logged steps with none over ``chunk`` episodes or ``max_cells`` padded steps. (A
    batch costs a fixed overhead per step of its longest episode, so fewer are faster;
    compaction keeps each one's cost near the sum of its episodes' steps.)"""
    n = int(length.size)
    if n == 0:
        return []
    w = max(workers, 1)
    work = np.cumsum(length)
    parts = -(-max(-(-n // max(chunk, 1)), 1) // w) * w
    while True:
        cuts = np.searchsorted(work, work[-1] * np.arange(1, parts) / parts, side="right")
        bounds = sorted({0, n, *(int(c) for c in cuts if 0 < c < n)})
        ranges = list(itertools.pairwise(bounds))
        if all(
            b - a <= chunk and (b - a) * (int(length[b - 1]) + 1) <= max_cells for a, b in ranges
        ):
            return ranges
        if len(ranges) >= n:  # one episode per batch: nothing smaller exists
            return ranges
        parts += w


def replay(
    store_dir: Path,
    *,
    algorithms: Sequence[str] = vocabulary.ALGORITHMS,
    hv_modes: Sequence[str] = vocabulary.REPLAY_HV_MODES,
    params: Params | None = None,
    shard: tuple[int, int] = (0, 1),
    workers: int = 1,
    chunk: int = 8000,
    samples: bool = False,
    progress: Callable[[str, int, int], None] | None = None,
    max_cells: int = 12_000_000,
) -> ReplaySummary:
    """Replay every effective episode of the store (this shard) and store the results in
    the ``replays`` table (part ``replay:<i>/<n>``; other shardings' parts are removed).

    Rollouts are outcomes only (no per-step arrays) unless ``samples``: then the per-step
    arrays of every replay go into ``replay_samples`` too.

    Episodes run in batches (:func:`_batches`) of at most ``chunk`` episodes and
    ``max_cells`` padded episode-steps (12 M: about 600 MB of logged inputs; a quarter of
    that with ``samples``, whose records hold more per step), at least one per worker.
    The batching changes no result (tested)."""
    params = params or Params()
    for a in algorithms:
        if a not in vocabulary.ALGORITHMS:
            raise ValueError(f"unknown algorithm {a!r} (expected sc, nosc or rss)")
    for m in hv_modes:
        if m not in vocabulary.REPLAY_HV_MODES:
            raise ValueError(f"unknown hv mode {m!r} (expected log or reactive)")
    i, n = shard
    if not (n >= 1 and 0 <= i < n):
        raise ValueError(f"shard {i}/{n} is not valid (need 0 <= I < N)")
    store = Store(store_dir)
    # Worker processes pay off on large stores only (a spawned worker takes a second or
    # two to start); they start while this process reads the logs.
    eps = store.read("episodes")
    failed = int(eps["failed"].fill_null(False).sum()) if "failed" in eps.columns else 0
    effective = eps.height - failed
    pool = process_pool(workers) if workers > 1 and effective >= POOL_MIN_EPISODES * n else None
    results: list[tuple[pl.DataFrame, pl.DataFrame | None, dict[str, float]]] = []
    try:
        for _ in range(workers if pool is not None else 0):
            pool.submit(_warm)  # type: ignore[union-attr]
        inp = load_episodes(store, params, shard)
        # A batch runs until its longest episode is done, so batches hold episodes of
        # similar logged length (a stable sort), each padded to its own longest; the rows
        # are put back in episode order below.
        order = np.argsort(inp.length, kind="stable")
        cells = max_cells // 4 if samples else max_cells
        ranges = _batches(inp.length[order], chunk, workers if pool else 1, cells)
        # Each batch is padded when it runs; workers get their episodes' own steps.
        jobs = (
            (
                inp.subset(order[a:b]) if pool is not None else inp.select(order[a:b]),
                tuple(algorithms),
                tuple(hv_modes),
                params,
                samples,
                order[a:b],
            )
            for a, b in ranges
        )
        done = pool.map(_replay_chunk, jobs) if pool is not None else map(_replay_chunk, jobs)
        for k, res in enumerate(done, start=1):
            results.append(res)
            if progress:
                progress("replay", k, len(ranges))
    finally:
        if pool is not None:
            pool.shutdown()
    phash = paramfile.params_hash(params)
    frames = [t for t, _, _ in results]
    seconds = {f"{a}/{m}": 0.0 for a in algorithms for m in hv_modes}
    for _, _, sec in results:
        for key, x in sec.items():
            seconds[key] += x
    table = pl.concat(frames, how="vertical_relaxed") if frames else pl.DataFrame()
    if table.height:
        table = _input_order(table)
    tables_out = {"replays": table}
    if samples:
        parts = [s for _, s, _ in results if s is not None]
        samples_table = pl.concat(parts, how="vertical_relaxed") if parts else pl.DataFrame()
        if samples_table.height:
            samples_table = _input_order(samples_table)
        tables_out["replay_samples"] = samples_table
    with store.lock("replay"):
        for key in list(store.parts()):
            if key.startswith("replay:") and not key.endswith(f"/{n}"):
                store.remove_part(key)
        store.write_part(
            f"replay:{i}/{n}",
            tables_out,
            {"kind": "replay", "params_hash": phash, "version": __version__, "episodes": inp.n},
        )
    fid = table["fidelity_m"].drop_nans().drop_nulls() if table.height else pl.Series([])
    invalid = int((table["invalid_reason"] != "").sum()) if table.height else 0
    return ReplaySummary(
        episodes=inp.n,
        replays=table.height,
        invalid=invalid,
        fidelity_max_m=float(fid.max()) if fid.len() else float("nan"),  # type: ignore[arg-type]
        params_hash=phash,
        shard=shard,
        seconds=seconds,
    )
