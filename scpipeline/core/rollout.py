"""The rollout loop every command uses: simulation, replay and the synthetic studies.

A rollout runs a batch of episodes ``(B,)`` of the protocol of docs/model.md section 7
(AV decider, HV source, AEB, the end of the interaction and the time after it) step by step
until each is done, and returns per-step arrays ``(B, T)``
(:class:`~scpipeline.core.types.Rollout`), or, with ``Options(record=False)``, only what
the outcome metrics need (:mod:`scpipeline.core.reductions`). The AV decides with an
algorithm (``Decide``: ``sc``, ``nosc``, ``rss``) or follows a given trajectory
(``FollowLog``); the truck follows its log (``LogTruck``, non-reactive), is the
truck-driver model (``ReactiveTruck``) or keeps its speed (``ConstantTruck``): the types of
:mod:`scpipeline.core.types`. A single episode is a batch of one.

Where things are: one step of the protocol, on the per-episode :class:`~scpipeline.core.
protocol.State`, is :mod:`scpipeline.core.protocol`; the deciders are
:mod:`scpipeline.core.deciders`; what is kept of each step is
:mod:`scpipeline.core.recording`. This module sets the state up from the caller's inputs
(:func:`rollout`, :func:`initial_state`), runs the loop (:func:`_loop`) and gathers the
results. Outcomes-only rollouts run faster two ways that change no result: the episodes
in timeline order (:func:`timeline_order`) and finished episodes dropped from the batch
(:func:`_compact`).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from scpipeline.contract.vocabulary import DEC_NONE
from scpipeline.core import batch, protocol, recording, types, visibility
from scpipeline.core import driver as drv
from scpipeline.core.geometry import Crossing
from scpipeline.core.params import Params
from scpipeline.core.reductions import Online
from scpipeline.core.types import Facts, Rollout, Start, Trajectory

__all__ = ["initial_state", "rollout", "timeline_order", "visibility_now"]

#: Compaction of outcomes-only rollouts: when this share of the working episodes (and at
#: least COMPACT_MIN of them) are done, they are dropped from the working arrays.
COMPACT_SHARE = 0.125
COMPACT_MIN = 16

_DEFAULT = types.Options()


def visibility_now(
    crossing: Crossing, av_s: np.ndarray, hv_s: np.ndarray, params: Params
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(F, theta, in_blind_zone)`` for AV/HV arc lengths (B,) or (B, T)
    (:func:`visibility.on_paths`)."""
    return visibility.on_paths(crossing, av_s, hv_s, params.cab, params.visibility)


def timeline_order(crossing: Crossing, start: Start) -> np.ndarray | None:
    """The episodes sorted by the time either vehicle would reach the conflict area at its
    start speed (stable; None if they already are in that order)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        t_av = np.where(start.av_v > 0, crossing.av_distance(start.av_s) / start.av_v, np.inf)
        t_hv = np.where(start.hv_v > 0, crossing.hv_distance(start.hv_s) / start.hv_v, np.inf)
    key = np.nan_to_num(np.minimum(t_av, t_hv), nan=np.inf)
    if key.size < 2 or bool(np.all(key[1:] >= key[:-1])):
        return None
    return np.argsort(key, kind="stable")


def rollout(
    crossing: Crossing,
    start: Start,
    *,
    av: types.AVPolicy,
    hv: types.TruckSource,
    params: Params,
    options: types.Options = _DEFAULT,
    readings: types.Readings | None = None,
) -> Rollout:
    """Run all episodes of the batch until each is done (or ``options.max_steps``): the AV
    driven by ``av``, the truck by ``hv`` (:mod:`scpipeline.core.types`).

    ``readings``: the readings of the paper each episode takes, where they differ between
    the episodes (None: the parameters' for every episode).

    ``options.record=False``: outcomes only. No per-step arrays are kept; the reductions
    the metrics need are accumulated step by step (``Rollout.facts``), and
    :func:`scpipeline.core.metrics.compute` gives the same values as from the records.

    ``options.av_reference``: a trajectory to compare the AV with (a replay's log):
    ``Rollout.av_deviation_m`` is then the largest |AV arc length - reference| over the
    steps valid in both (0 if none). ``options.hv_reference``: a trajectory to compare the
    truck's speed with (a logged truck, for a reactive one): ``Rollout.hv_speed_sse`` is
    the sum of the squared speed differences over the steps valid in both,
    ``Rollout.hv_speed_steps`` their number.

    ``options.compact`` (outcomes only): drop the episodes that are done from the working
    arrays once they are :data:`COMPACT_SHARE` of them, so that a batch of episodes of
    different lengths costs the sum of their steps rather than its longest times its size.
    Each episode's arithmetic is unchanged, so are its results (tested).

    ``options.timeline`` (outcomes only, with ``compact``): run the episodes sorted by when
    their interaction should end (:func:`timeline_order`), so that the per-episode masks of
    a step (switched on, ended, done, ...) are long runs rather than scattered: numpy's
    masked selections are several times slower on scattered masks. The results are per
    episode and in the given order, as without it.
    """
    sc = params.scenario
    max_steps = options.max_steps
    if max_steps is None:
        max_steps = round(sc.max_duration_s / sc.dt) + 1
    for log in _logs(av, hv):
        max_steps = min(max_steps, log.s.shape[1])
    if isinstance(hv, types.ReactiveTruck):
        # Before any reordering: the default seeds are the episodes' given positions.
        hv = hv.filled(start, params.driver)
    if readings is not None and readings.aeb_at_end.shape != (start.n,):
        raise ValueError(f"readings for {readings.aeb_at_end.shape} episodes, not {start.n}")
    compacting = options.compact and not options.record
    rows = None
    if compacting and options.timeline:
        crossing, start, hv, rows = _in_timeline_order(crossing, start, hv)
        if rows is not None and readings is not None:
            readings = readings.take(rows)
        if rows is not None and isinstance(av, types.DecideEach):
            av = av.take(rows)
    config = protocol.Config.of(params, av, hv, options)
    state = initial_state(crossing, start, config, rows, options.record, readings)
    recorder = None
    if options.record:
        recorder = recording.Recorder(start.n, max_steps, options.record_decisions)
    state, dropped, n_rec = _loop(state, config, max_steps, recorder, compacting)
    return _rollout_of(state, dropped, n_rec, recorder, config)


def _logs(av: types.AVPolicy, hv: types.TruckSource) -> list[Trajectory]:
    """The trajectories the vehicles follow (the rollout ends with the shorter)."""
    logs = []
    if isinstance(hv, types.LogTruck):
        logs.append(hv.trajectory)
    if isinstance(av, types.FollowLog):
        logs.append(av.trajectory)
    return logs


def _in_timeline_order(
    crossing: Crossing, start: Start, hv: types.TruckSource
) -> tuple[Crossing, Start, types.TruckSource, np.ndarray | None]:
    """The episodes in :func:`timeline_order`, and the original index of each (None: they
    already are in that order). A reactive truck's traits and seeds follow their episodes;
    the logs are read at the original rows (:attr:`protocol.State.rows`)."""
    rows = timeline_order(crossing, start)
    if rows is None:
        return crossing, start, hv, None
    if isinstance(hv, types.ReactiveTruck):
        # The followed log is read at the original rows, like a logged truck's.
        follow = hv.follow
        hv = dataclasses.replace(
            batch.take(dataclasses.replace(hv, follow=None), rows), follow=follow
        )
    return crossing.take(rows), batch.take(start, rows), hv, rows


def initial_state(
    crossing: Crossing,
    start: Start,
    config: protocol.Config,
    rows: np.ndarray | None = None,
    record: bool = True,
    readings: types.Readings | None = None,
) -> protocol.State:
    """The state at step 0: the start, nothing switched on or ended (but for the
    episodes that start switched on), the decider's and the driver's initial memories.
    ``rows``: each episode's row in the logs (None: the i-th); ``record``: the rollout
    keeps its steps (else the state accumulates the reductions); ``readings``: each
    episode's readings (None: the parameters')."""
    n, p = start.n, config.params
    traits = driver = noise = av_hist = follow_steps = None
    if isinstance(config.hv, types.ReactiveTruck):
        truck = config.hv.filled(start, p.driver)
        assert truck.traits is not None and truck.seeds is not None
        traits = truck.traits
        if truck.follow is not None and truck.follow_steps is not None:
            follow_steps = np.asarray(truck.follow_steps, dtype=np.int64)
        noise = drv.EpisodeNoise.of(truck.seeds)
        driver = drv.initial_memory(n)
        av_hist = (np.array(start.av_a),) * (config.lag_steps + 1)
    av_s, hv_s = start.av_s.astype(float), start.hv_s.astype(float)
    switched = start.switched_on.astype(bool).copy()
    return protocol.State(
        av_s=av_s,
        av_v=start.av_v.astype(float),
        av_a=start.av_a.astype(float),
        hv_s=hv_s,
        hv_v=start.hv_v.astype(float),
        hv_a=start.hv_a.astype(float),
        av_dist=crossing.av_distance(av_s),
        hv_dist=crossing.hv_distance(hv_s),
        switched=switched,
        k_switch=np.where(switched, 0, -1),
        ended=np.zeros(n, dtype=bool),
        k_end=np.full(n, -1),
        done=np.zeros(n, dtype=bool),
        k_done=np.full(n, -1),
        exhausted=np.zeros(n, dtype=bool),
        aeb_on=np.zeros(n, dtype=bool),
        cmd=np.zeros(n),
        code=np.full(n, DEC_NONE, dtype=np.int8),
        memory=config.initial_memory(n),
        group=config.group_of(n),
        readings=readings,
        driver=driver,
        traits=traits,
        noise=noise,
        follow_steps=follow_steps,
        av_hist=av_hist,
        crossing=crossing,
        av_vmax=types.kmh(start.speed_limit_kmh) * np.ones(n),
        hv_vmax=types.kmh(start.speed_limit_kmh + p.scenario.hv_vmax_margin_kmh) * np.ones(n),
        av_clear_s=crossing.av_exit_s + crossing.av_length,
        hv_clear_s=crossing.hv_exit_s + crossing.hv_length,
        # Per-episode constants, computed once (Crossing's properties recompute them).
        av_conflict=crossing.av_conflict_length,
        hv_conflict=crossing.hv_conflict_length,
        rows=rows,
        online=None if record else Online.start(crossing, p.scenario.dt),
        deviation=np.zeros(n) if config.av_reference is not None else None,
        hv_error=np.zeros((n, 2)) if config.hv_reference is not None else None,
    )


@dataclass(frozen=True)
class _Results:
    """The per-episode results (B,) of the working episodes, from their state; ``rows``:
    their index in the given batch (None: the i-th)."""

    rows: np.ndarray | None
    k_switch: np.ndarray
    k_end: np.ndarray
    k_done: np.ndarray
    ended: np.ndarray
    exhausted: np.ndarray
    t_aware: np.ndarray
    deviation: np.ndarray | None
    hv_error: np.ndarray | None
    facts: Facts | None


def _results(state: protocol.State) -> _Results:
    return _Results(
        rows=state.rows,
        k_switch=state.k_switch,
        k_end=state.k_end,
        k_done=state.k_done,
        ended=state.ended,
        exhausted=state.exhausted,
        t_aware=state.driver.t_aware if state.driver is not None else np.full(state.n, np.nan),
        deviation=state.deviation,
        hv_error=state.hv_error,
        facts=state.online.result() if state.online is not None else None,
    )


def _loop(
    state: protocol.State,
    config: protocol.Config,
    max_steps: int,
    recorder: recording.Recorder | None,
    compacting: bool,
) -> tuple[protocol.State, list[_Results], int]:
    """Step every episode until all are done, or for ``max_steps`` steps: returns the
    final state of the working episodes, the results of those dropped (``compacting``)
    and the number of steps recorded.

    Each step is :func:`protocol.step` in its two halves, with step ``k`` recorded between
    them (docs/model.md section 7.3). Once every episode is done, their final state is
    recorded as one more step; at ``max_steps`` the last step's command is recorded and
    nothing moves any more.
    """
    dropped: list[_Results] = []
    n_rec = 0
    for k in range(max_steps):
        if compacting and k > 0:
            state = _compact(state, k, dropped)
        state, command = protocol.decide(state, k, config)
        row = recording.step_row(state, command, k, config)
        state = recording.record(state, row, k, recorder, config)
        n_rec += 1
        if k == max_steps - 1:
            break
        state = protocol.advance(state, command, k, config)
        if np.count_nonzero(state.done) == state.done.size:
            row = recording.final_row(state, command, k + 1)
            state = recording.record(state, row, k + 1, recorder, config)
            n_rec += 1
            break
    return state, dropped, n_rec


def _compact(state: protocol.State, k: int, dropped: list[_Results]) -> protocol.State:
    """The state without the episodes done before step ``k`` (their last step is
    recorded) once they are at least :data:`COMPACT_SHARE` of the batch and
    :data:`COMPACT_MIN`; their results go to ``dropped``."""
    gone = state.done & (state.k_done < k)
    n, n_gone = state.n, int(np.count_nonzero(gone))
    if n_gone < max(COMPACT_MIN, COMPACT_SHARE * n) or n_gone == n:
        return state
    if state.rows is None:
        state = state.evolve(rows=np.arange(n))
    dropped.append(batch.take(_results(state), np.flatnonzero(gone)))
    return batch.take(state, np.flatnonzero(~gone))


def _rollout_of(
    state: protocol.State,
    dropped: list[_Results],
    n_rec: int,
    recorder: recording.Recorder | None,
    config: protocol.Config,
) -> Rollout:
    """The :class:`Rollout` of the final state, the dropped episodes' results and the
    records, in the given order of the episodes."""
    res = _results(state)
    # Episodes not done when the steps ran out end at the last recorded step.
    res = dataclasses.replace(res, k_done=np.where(res.k_done < 0, n_rec - 1, res.k_done))
    if res.rows is not None:
        # Back to the given order: the dropped episodes, then the working ones.
        res = batch.concat([*dropped, res])
        assert res.rows is not None
        order = np.empty(res.rows.size, dtype=np.int64)
        order[res.rows] = np.arange(res.rows.size)
        res = batch.take(res, order)
    n, dt = res.k_done.shape[0], config.params.scenario.dt
    if recorder is not None:
        recorded = recorder.result()
        valid = np.arange(n_rec)[None, :] <= res.k_done[:, None]
    else:  # outcomes only: no step columns
        recorded = {k: np.empty((n, 0), dtype=c.dtype) for k, c in types.STEP_COLUMNS.items()}
        valid = np.zeros((n, 0), dtype=bool)
    if not config.record_decisions:
        recorded["dec_step"] = np.zeros((n, 0), dtype=bool)
    # The driver model runs on for episodes already done (their state is frozen): an
    # awareness after the episode's last step does not count (compacted rollouts drop the
    # episode before it could happen).
    t_aware = np.where(np.rint(res.t_aware / dt) <= res.k_done, res.t_aware, np.nan)
    return Rollout(
        dt=dt,
        **recorded,
        valid=valid,
        k_switch=res.k_switch,
        k_end=res.k_end,
        k_done=res.k_done,
        ended=res.ended,
        log_exhausted=res.exhausted,
        hv_t_aware=t_aware,
        facts=res.facts,
        av_deviation_m=res.deviation,
        hv_speed_sse=None if res.hv_error is None else res.hv_error[:, 0],
        hv_speed_steps=None if res.hv_error is None else res.hv_error[:, 1].astype(np.int64),
    )
