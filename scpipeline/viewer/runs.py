"""The runs of one episode on one time axis: the logged run and every stored replay.

A :class:`Run` holds the per-step arrays a viewer draws, with times in seconds from spawn
(the episode's first logged sample), its outcome as the store holds it, and its events
(switch-on, each decision switch, AEB, the end of the interaction, a collision). Replays
start at switch-on, from the logged state there (the first sample with ``t_s >= 0``, as
:mod:`scpipeline.replay` starts them).

Where each run's arrays come from: the logged run from ``samples`` (and ``decisions`` for
the AV's command and decision); a replay from ``replay_samples`` when the store holds it
(``scpipe replay --samples``), else from a replay in the core under the stored replays' own
parameter set, checked against the stored outcome (:mod:`scpipeline.replay.stored`): the
file shows the runs of ``whatif``'s table, invalid ones flagged with their reason.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import polars as pl

from scpipeline.core import geometry
from scpipeline.core.params import CabParams, Params
from scpipeline.replay import stored, whatif
from scpipeline.store import Snapshot, Store, episode_filter

__all__ = ["EpisodeScene", "Event", "Poses", "Run", "episode_scene", "events"]

#: A logged sample at or after this ``t_s`` (s) is at or after switch-on (replay's rule).
SWITCH_ON_TOL_S = 1e-9


class Poses(NamedTuple):
    """Front-bumper centres ``(x, y)`` in m and unit heading vectors ``(cos, sin)``, (T,)."""

    x: np.ndarray
    y: np.ndarray
    cos: np.ndarray
    sin: np.ndarray


class Event(NamedTuple):
    """Something a researcher jumps to: when (s from spawn), at which step, what."""

    t: float
    k: int
    kind: str
    text: str


@dataclass(frozen=True)
class Run:
    """One run of the episode, all arrays (T,).

    ``name``: ``"logged"`` or ``"replay/<algorithm>/<hv_mode>"`` (the file's topic
    prefix without its slash); ``source``: where the arrays come from (``samples``,
    ``replay_samples`` or ``core``). ``t``: s from spawn; ``t_switch``: s from switch-on.
    Speeds m/s, distances to the conflict area m, ``av_cmd`` m/s² (nan where none),
    ``visibility`` F(theta), ``hidden`` the AV in the truck driver's blind zone,
    ``decision`` the AV's decision label (:data:`vocabulary.DECISION_LABELS`).
    ``outcome``: the run's stored row (``episodes`` or ``replays``); ``invalid_reason``:
    why it is not a valid counterfactual ("": it is); ``events``: :func:`events`.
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
    outcome: dict[str, Any] = field(default_factory=dict)
    invalid_reason: str = ""
    events: tuple[Event, ...] = ()


@dataclass(frozen=True)
class EpisodeScene:
    """An episode's crossing (one row), the truck's cab and its runs (logged first).

    ``t_spawn_s`` and ``t_switch_on_s``: the logged ``t_s`` (from switch-on) of spawn and
    of the sample the replays start from; ``log_spawn_s``: the recording's own log time of
    spawn (the session time ``episodes.t_spawn_s``; 0 when unknown); ``params_said``: the
    replays' parameter set."""

    episode_id: str
    logged: dict[str, Any]
    crossing: geometry.Crossing
    cab: CabParams
    t_spawn_s: float
    t_switch_on_s: float
    runs: list[Run]
    log_spawn_s: float = 0.0
    params_said: str = ""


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
    snap: Snapshot, runs: stored.EpisodeReplays, crossing: geometry.Crossing, t0: float
) -> Run:
    s = runs.samples
    t_s = s["t_s"].to_numpy().astype(float)
    av_dist = s["av_dist"].to_numpy().astype(float)
    hv_dist = s["hv_dist"].to_numpy().astype(float)
    dec = pl.DataFrame()
    if "decisions" in snap.tables():
        dec = snap.read("decisions", where=episode_filter("decisions", [runs.episode_id]))
    if dec.height:
        dec = dec.sort("t_s")
    t_dec = dec["t_s"].to_numpy().astype(float) if dec.height else np.zeros(0)
    labels = dec["decision"].to_numpy() if dec.height else np.zeros(0, dtype=object)
    cmds = dec["accel_cmd"].to_numpy().astype(float) if dec.height else np.zeros(0)
    av_cmd = _held(t_dec, cmds, t_s, np.nan).astype(float)
    return _with_events(
        Run(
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
            outcome=dict(runs.logged),
        ),
        crossing,
    )


def _stored_run(r: stored.StoredRun, crossing: geometry.Crossing, t_on: float, t0: float) -> Run:
    """A replay from its steps (``replay_samples`` columns, sorted by ``k``)."""
    rows, alg, mode = r.steps, r.algorithm, r.hv_mode
    t_s = rows["t_s"].to_numpy().astype(float)
    av_dist = rows["av_dist"].to_numpy().astype(float)
    hv_dist = rows["hv_dist"].to_numpy().astype(float)

    def col(name: str) -> np.ndarray:
        return rows[name].to_numpy().astype(float)

    run = Run(
        name=f"replay/{alg}/{mode}",
        algorithm=alg,
        hv_mode=mode,
        source=r.source,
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
        outcome=dict(r.row),
        invalid_reason=r.invalid_reason,
    )
    return _with_events(run, crossing)


def _with_events(run: Run, crossing: geometry.Crossing) -> Run:
    """``run`` with its :func:`events`."""
    return dataclasses.replace(run, events=tuple(events(run, crossing)))


def events(run: Run, crossing: geometry.Crossing) -> list[Event]:
    """The run's events, in time order: switch-on (its first step at or after it), every
    change of the AV's decision (AEB among them), the end of the interaction (the first
    vehicle reaching the conflict area) and the first step the footprints overlap (a
    collision, by the core's rule: docs/model.md section 9)."""
    out: list[Event] = []
    on = np.flatnonzero(run.t_switch >= -SWITCH_ON_TOL_S)
    if on.size:
        out.append(Event(float(run.t[on[0]]), int(on[0]), "switch_on", "switch-on"))
    labels = np.asarray(run.decision, dtype=object)
    for k in np.flatnonzero(labels[1:] != labels[:-1]) + 1:
        before, now = str(labels[k - 1]), str(labels[k])
        kind = "aeb" if now == "aeb" else "decision"
        text = "AEB engaged" if now == "aeb" else f"decision {before} -> {now}"
        out.append(Event(float(run.t[k]), int(k), kind, text))
    reach = np.flatnonzero((run.av_dist <= 0) | (run.hv_dist <= 0))
    if reach.size:
        who = "AV" if run.av_dist[reach[0]] <= 0 else "truck"
        out.append(
            Event(
                float(run.t[reach[0]]),
                int(reach[0]),
                "end",
                f"end: {who} reached the conflict area",
            )
        )
    hit = np.flatnonzero(_overlap(run, crossing))
    if hit.size:
        out.append(
            Event(
                float(run.t[hit[0]]), int(hit[0]), "collision", "collision: the footprints overlap"
            )
        )
    if run.invalid_reason:
        out.append(Event(float(run.t[0]), 0, "invalid", f"INVALID: {run.invalid_reason}"))
    return sorted(out, key=lambda e: (e.t, e.k))


def _overlap(run: Run, crossing: geometry.Crossing) -> np.ndarray:
    """Whether the two footprints overlap at each step (T,)."""
    n = run.t.size
    one = np.ones(n)
    return np.asarray(
        geometry.rectangles_overlap(
            run.av.x, run.av.y, run.av.cos, run.av.sin,
            one * float(crossing.av_length[0]), one * float(crossing.av_width[0]),
            run.hv.x, run.hv.y, run.hv.cos, run.hv.sin,
            one * float(crossing.hv_length[0]), one * float(crossing.hv_width[0]),
        ),
        dtype=bool,
    )  # fmt: skip


def episode_scene(
    store_dir: Path | str, episode_id: str, params: Params | None = None
) -> EpisodeScene:
    """The logged run and every current stored replay of ``episode_id``, as ``whatif``'s
    table shows them (:func:`scpipeline.replay.stored.episode_replays`; ``params``: a set
    to recognise the replays' own by its hash when their part does not record it).

    Study episodes only (the paper's crossing); a real-data pair is refused with
    :class:`~scpipeline.replay.whatif.WhatIfError`, as is a replay that cannot be shown as
    it was stored.
    """
    snap = Store(store_dir).snapshot()
    if "crossings" in snap.tables():
        cross = snap.read("crossings", ["episode_id"])
        if episode_id in set(cross["episode_id"].to_list()):
            raise whatif.WhatIfError(
                f"episode {episode_id!r} is a real-data pair: only study episodes are written"
            )
    known = (params,) if params is not None else ()
    try:
        er = stored.episode_replays(snap, episode_id, steps=True, known=known)
    except KeyError:
        raise whatif.WhatIfError(f"no episode {episode_id!r} in {store_dir}") from None
    except stored.ReplayMismatch as exc:
        raise whatif.WhatIfError(str(exc)) from None
    if er.samples.height == 0:
        raise whatif.WhatIfError(f"no samples for episode {episode_id!r}")
    crossing = geometry.paper_crossing(1, er.params.scenario)
    t_s = er.samples["t_s"].to_numpy().astype(float)
    on = np.flatnonzero(t_s >= -SWITCH_ON_TOL_S)
    t0 = float(t_s[0])
    t_on = float(t_s[on[0]]) if on.size else 0.0
    runs = [_logged_run(snap, er, crossing, t0)]
    runs += [_stored_run(r, crossing, t_on, t0) for r in er.runs]
    spawn = er.logged.get("t_spawn_s")
    log_spawn = float(spawn) if isinstance(spawn, int | float) and math.isfinite(spawn) else 0.0
    return EpisodeScene(
        episode_id, er.logged, crossing, er.params.cab, t0, t_on, runs, log_spawn, er.said
    )
