"""The runs of one episode on one time axis: the logged run and every stored replay.

A :class:`Run` holds the per-step arrays a viewer draws, with times in seconds from spawn
(the episode's first logged sample). Replays start at switch-on, from the logged state
there (the first sample with ``t_s >= 0``, as :mod:`scpipeline.replay` starts them).

Where each run's arrays come from: the logged run from ``samples`` (and ``decisions`` for
the AV's command and decision); a replay from ``replay_samples`` when the store holds it
(``scpipe replay --samples``), else from a fresh replay of the episode in the core
(:func:`scpipeline.replay.whatif.episode_runs`).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import polars as pl

from scpipeline.contract import vocabulary
from scpipeline.core import geometry, rollout
from scpipeline.core.params import CabParams, Params
from scpipeline.replay import whatif
from scpipeline.store import Store, episode_filter

__all__ = ["EpisodeScene", "Poses", "Run", "episode_scene"]

#: A logged sample at or after this ``t_s`` (s) is at or after switch-on (replay's rule).
SWITCH_ON_TOL_S = 1e-9


class Poses(NamedTuple):
    """Front-bumper centres ``(x, y)`` in m and unit heading vectors ``(cos, sin)``, (T,)."""

    x: np.ndarray
    y: np.ndarray
    cos: np.ndarray
    sin: np.ndarray


@dataclass(frozen=True)
class Run:
    """One run of the episode, all arrays (T,).

    ``name``: ``"logged"`` or ``"replay/<algorithm>/<hv_mode>"`` (the file's topic
    prefix without its slash); ``source``: where the arrays come from (``samples``,
    ``replay_samples`` or ``core``). ``t``: s from spawn; ``t_switch``: s from switch-on.
    Speeds m/s, distances to the conflict area m, ``av_cmd`` m/s² (nan where none),
    ``visibility`` F(theta), ``hidden`` the AV in the truck driver's blind zone,
    ``decision`` the AV's decision label (:data:`vocabulary.DECISION_LABELS`).
    """

    name: str
    algorithm: str
    hv_mode: str
    source: str
    t: np.ndarray
    t_switch: np.ndarray
    av: Poses
    hv: Poses
    av_speed: np.ndarray
    hv_speed: np.ndarray
    av_dist: np.ndarray
    hv_dist: np.ndarray
    av_accel: np.ndarray
    av_cmd: np.ndarray
    visibility: np.ndarray
    hidden: np.ndarray
    decision: np.ndarray


@dataclass(frozen=True)
class EpisodeScene:
    """An episode's crossing (one row), the truck's cab and its runs (logged first).

    ``t_spawn_s`` and ``t_switch_on_s``: the logged ``t_s`` (from switch-on) of spawn and
    of the sample the replays start from."""

    episode_id: str
    logged: dict[str, Any]
    crossing: geometry.Crossing
    cab: CabParams
    t_spawn_s: float
    t_switch_on_s: float
    runs: list[Run]


def _poses(path: geometry.Paths, s: np.ndarray, x: np.ndarray, y: np.ndarray) -> Poses:
    """Positions ``(x, y)`` as given, headings of ``path`` at arc lengths ``s``."""
    _, _, c, sn = path.frame(s[None])
    return Poses(x, y, np.asarray(c[0], dtype=float), np.asarray(sn[0], dtype=float))


def _held(t_event: np.ndarray, values: np.ndarray, t: np.ndarray, before: Any) -> np.ndarray:
    """``values`` held from each event time ``t_event`` (sorted) on, sampled at ``t``."""
    at = np.searchsorted(t_event, t + SWITCH_ON_TOL_S, side="right") - 1
    out = np.asarray(values, dtype=object)[np.maximum(at, 0)] if values.size else None
    if out is None:
        return np.full(t.shape, before, dtype=object)
    return np.where(at >= 0, out, before)


def _logged_run(
    store: Store, runs: whatif.EpisodeRuns, crossing: geometry.Crossing, t0: float
) -> Run:
    s = runs.samples
    t_s = s["t_s"].to_numpy().astype(float)
    av_dist = s["av_dist"].to_numpy().astype(float)
    hv_dist = s["hv_dist"].to_numpy().astype(float)
    dec = store.read("decisions", where=episode_filter("decisions", [runs.episode_id]))
    if dec.height:
        dec = dec.sort("t_s")
    t_dec = dec["t_s"].to_numpy().astype(float) if dec.height else np.zeros(0)
    labels = dec["decision"].to_numpy() if dec.height else np.zeros(0, dtype=object)
    cmds = dec["accel_cmd"].to_numpy().astype(float) if dec.height else np.zeros(0)
    av_cmd = _held(t_dec, cmds, t_s, np.nan).astype(float)
    return Run(
        name="logged",
        algorithm=str(runs.logged.get("algorithm", "")),
        hv_mode="",
        source="samples",
        t=t_s - t0,
        t_switch=t_s,
        av=_poses(
            crossing.av_path,
            crossing.av_entry_s[0] - av_dist,
            s["av_x"].to_numpy().astype(float),
            s["av_y"].to_numpy().astype(float),
        ),
        hv=_poses(
            crossing.hv_path,
            crossing.hv_entry_s[0] - hv_dist,
            s["hv_x"].to_numpy().astype(float),
            s["hv_y"].to_numpy().astype(float),
        ),
        av_speed=s["av_speed"].to_numpy().astype(float),
        hv_speed=s["hv_speed"].to_numpy().astype(float),
        av_dist=av_dist,
        hv_dist=hv_dist,
        av_accel=s["av_accel"].to_numpy().astype(float),
        av_cmd=av_cmd,
        visibility=s["visibility"].to_numpy().astype(float),
        hidden=s["in_blind_zone"].fill_null(False).to_numpy().astype(bool),
        decision=_held(t_dec, labels, t_s, "none"),
    )


def _stored_run(
    rows: pl.DataFrame, alg: str, mode: str, crossing: geometry.Crossing, t_on: float, t0: float
) -> Run:
    """A replay from its ``replay_samples`` rows (sorted by ``k``)."""
    t_s = rows["t_s"].to_numpy().astype(float)
    av_dist = rows["av_dist"].to_numpy().astype(float)
    hv_dist = rows["hv_dist"].to_numpy().astype(float)

    def col(name: str) -> np.ndarray:
        return rows[name].to_numpy().astype(float)

    return Run(
        name=f"replay/{alg}/{mode}",
        algorithm=alg,
        hv_mode=mode,
        source="replay_samples",
        t=t_on - t0 + t_s,
        t_switch=t_on + t_s,
        av=_poses(crossing.av_path, crossing.av_entry_s[0] - av_dist, col("av_x"), col("av_y")),
        hv=_poses(crossing.hv_path, crossing.hv_entry_s[0] - hv_dist, col("hv_x"), col("hv_y")),
        av_speed=col("av_speed"),
        hv_speed=col("hv_speed"),
        av_dist=av_dist,
        hv_dist=hv_dist,
        av_accel=col("av_accel"),
        av_cmd=col("av_cmd"),
        visibility=col("visibility"),
        hidden=rows["in_blind_zone"].fill_null(False).to_numpy().astype(bool),
        decision=rows["decision"].to_numpy().astype(object),
    )


def _core_run(run: whatif.ReplayRun, params: Params, t_on: float, t0: float) -> Run:
    """A fresh replay (row 0 of its rollout): every valid step, ``t_s = k dt`` from
    switch-on, positions on the crossing's paths (as ``replay_samples`` stores them)."""
    r, sub = run.rollout, run.crossing.take(np.array([0]))
    k = np.flatnonzero(r.valid[0])
    av_s, hv_s = r.av_s[0:1, k], r.hv_s[0:1, k]
    ax, ay, ac, as_ = sub.av_path.frame(av_s)
    hx, hy, hc, hs = sub.hv_path.frame(hv_s)
    f, _, hidden = rollout.visibility_now(sub, av_s, hv_s, params)
    t_s = k * r.dt
    return Run(
        name=f"replay/{run.algorithm}/{run.hv_mode}",
        algorithm=run.algorithm,
        hv_mode=run.hv_mode,
        source="core",
        t=t_on - t0 + t_s,
        t_switch=t_on + t_s,
        av=Poses(ax[0], ay[0], np.asarray(ac[0], dtype=float), np.asarray(as_[0], dtype=float)),
        hv=Poses(hx[0], hy[0], np.asarray(hc[0], dtype=float), np.asarray(hs[0], dtype=float)),
        av_speed=r.av_v[0, k],
        hv_speed=r.hv_v[0, k],
        av_dist=sub.av_distance(av_s)[0],
        hv_dist=sub.hv_distance(hv_s)[0],
        av_accel=r.av_a[0, k],
        av_cmd=r.av_cmd[0, k],
        visibility=f[0],
        hidden=np.asarray(hidden[0], dtype=bool),
        decision=vocabulary.decision_labels(r.decision[0, k]),
    )


def _stored_replays(store: Store, episode_id: str) -> list[tuple[str, str]]:
    """``(algorithm, hv_mode)`` of every replay of the episode in ``replays``, in the
    vocabulary's order."""
    reps = store.read("replays")
    if reps.height == 0:
        return []
    rows = reps.filter(pl.col("episode_id") == episode_id)
    have = set(zip(rows["algorithm"].to_list(), rows["hv_mode"].to_list(), strict=True))
    return [
        (a, m) for a in vocabulary.ALGORITHMS for m in vocabulary.REPLAY_HV_MODES if (a, m) in have
    ]


def episode_scene(store_dir: Path | str, episode_id: str, params: Params) -> EpisodeScene:
    """The logged run and every replay of ``episode_id`` in the store's ``replays``.

    Study episodes only (the paper's crossing); a real-data pair is refused with
    :class:`~scpipeline.replay.whatif.WhatIfError`.
    """
    store = Store(store_dir)
    cross = store.read("crossings")
    if cross.height and episode_id in set(cross["episode_id"].to_list()):
        raise whatif.WhatIfError(
            f"episode {episode_id!r} is a real-data pair: only study episodes are written"
        )
    wanted = _stored_replays(store, episode_id)
    stored = store.read("replay_samples", where=episode_filter("replay_samples", [episode_id]))
    have = set()
    if stored.height:
        have = set(zip(stored["algorithm"].to_list(), stored["hv_mode"].to_list(), strict=True))
    fresh = [w for w in wanted if w not in have]
    gathered = whatif.episode_runs(store_dir, episode_id, params, runs=fresh)
    crossing = geometry.paper_crossing(1, params.scenario)
    t_s = gathered.samples["t_s"].to_numpy().astype(float)
    on = np.flatnonzero(t_s >= -SWITCH_ON_TOL_S)
    t0 = float(t_s[0])
    t_on = float(t_s[on[0]]) if on.size else 0.0
    runs = [_logged_run(store, gathered, crossing, t0)]
    by_key = {(r.algorithm, r.hv_mode): r for r in gathered.replays}
    for alg, mode in wanted:
        if (alg, mode) in by_key:
            runs.append(_core_run(by_key[(alg, mode)], params, t_on, t0))
            continue
        rows = stored.filter((pl.col("algorithm") == alg) & (pl.col("hv_mode") == mode))
        runs.append(_stored_run(rows.sort("k"), alg, mode, crossing, t_on, t0))
    return EpisodeScene(episode_id, gathered.logged, crossing, params.cab, t0, t_on, runs)
