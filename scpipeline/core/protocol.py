"""One integration step of the protocol, on the state of every working episode.

docs/model.md section 7.3 orders a step ``k -> k+1``; :func:`step` is that step, in two
halves because the rollout records step ``k`` between them:

- :func:`decide` (items 1-4): read the state at ``k``, switch the decider on, AEB, the
  decision on decision steps, the command applied (:class:`Command`);
- :func:`advance` (items 5-6): the HV update (log, reactive driver or constant speed), the
  AV update (docs/model.md section 5), the end check on the state at ``k+1``.

Neither records nor drops anything: :mod:`scpipeline.core.recording` keeps what a step did,
:mod:`scpipeline.core.rollout` runs the loop. Everything per episode is in :class:`State`
(arrays (B,)), everything shared by the episodes of one rollout in :class:`Config`.
Episodes that are done stay in the batch, frozen, until the rollout drops them.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, fields
from typing import NamedTuple, assert_never

import numpy as np

from scpipeline.contract.vocabulary import DEC_AEB, DEC_GO, DEC_NONE
from scpipeline.core import batch, deciders, dynamics, types, visibility
from scpipeline.core import driver as drv
from scpipeline.core.geometry import Crossing
from scpipeline.core.params import Params
from scpipeline.core.reductions import Online

__all__ = ["Command", "Config", "State", "advance", "decide", "step"]


@dataclass(frozen=True)
class Config:
    """What every step of one rollout shares: parameters, what drives the AV (``av``) and
    the truck (``hv``), the AV's decider (None: the AV follows its log), and periods in
    steps. The logs (B, T) of ``av``, ``hv`` and ``av_reference`` are indexed from the
    rollout's step 0 (rows: :attr:`State.rows`).

    ``record_decisions``: the decider's utilities and F are wanted for the decision
    record (then every due episode is decided, and F is computed for it). ``settled``: the
    decider's command once a vehicle has cleared the area, known without deciding (None:
    always decide). ``groups``: for an AV of ``DecideEach``, the decider and settled
    command of each of its algorithms (``State.group`` indexes them; ``decider`` is then
    None), else None.
    """

    params: Params
    av: types.AVPolicy
    hv: types.TruckSource
    decider: deciders.Decider | None
    record_decisions: bool
    av_reference: types.Trajectory | None
    hv_reference: types.Trajectory | None
    settled: Settled | None
    #: Steps between decisions, between the driver's perceptions; the lag of the driver's
    #: perceived AV acceleration; the steps after the end of the interaction.
    every: int
    perception_every: int
    lag_steps: int
    post_steps: int
    groups: tuple[tuple[deciders.Decider, Settled | None], ...] | None = None

    @staticmethod
    def of(
        params: Params,
        av: types.AVPolicy,
        hv: types.TruckSource,
        options: types.Options | None = None,
    ) -> Config:
        options = options or types.Options()
        if not isinstance(av, types.Decide | types.DecideEach | types.FollowLog):
            raise TypeError(f"not an AV policy: {av!r}")
        if not isinstance(hv, types.LogTruck | types.ReactiveTruck | types.ConstantTruck):
            raise TypeError(f"not a truck source: {hv!r}")
        groups = None
        if isinstance(av, types.DecideEach):
            if options.record_decisions:
                raise ValueError("DecideEach keeps no decision records (use Decide)")
            groups = tuple(_group(types.Decide(a), params) for a in av.present)
            decider, settled = None, None
        else:
            decider = deciders.make(av, params, options.record_decisions)
            settled = (
                None if options.record_decisions else getattr(decider, "settled_command", None)
            )
        sc, dt = params.scenario, params.scenario.dt
        return Config(
            params=params,
            av=av,
            hv=hv,
            decider=decider,
            record_decisions=options.record_decisions,
            av_reference=options.av_reference,
            hv_reference=options.hv_reference,
            settled=settled,
            every=round(sc.decision_period_s / dt),
            perception_every=max(1, round(params.driver.perception_period_s / dt)),
            lag_steps=round(params.driver.perceived_lag_s / dt),
            post_steps=round(sc.post_end_s / dt),
            groups=groups,
        )

    def initial_memory(self, n: int) -> object:
        """The deciders' memory of ``n`` episodes before their first decision: the one
        decider's, a tuple of each group's (``groups``), or None (no decider)."""
        if self.groups is not None:
            return tuple(d.init(n) for d, _ in self.groups)
        return self.decider.init(n) if self.decider is not None else None

    def group_of(self, n: int) -> np.ndarray | None:
        """Each episode's index into ``groups`` (None: one decider or none)."""
        if self.groups is None:
            return None
        assert isinstance(self.av, types.DecideEach)
        out = np.zeros(n, dtype=np.int8)
        for g, a in enumerate(self.av.present):
            out[self.av.algorithms == a] = g
        return out


#: A decider's command once a vehicle has cleared the area: (AV speed, AV v_max) -> m/s^2.
Settled = Callable[[np.ndarray, np.ndarray], np.ndarray]


def _group(av: types.Decide, params: Params) -> tuple[deciders.Decider, Settled | None]:
    """The decider of one algorithm of a ``DecideEach`` AV and its settled command."""
    decider = deciders.make(av, params)
    assert decider is not None
    return decider, getattr(decider, "settled_command", None)


@dataclass(frozen=True)
class State(types.Motion):
    """Every per-episode quantity of a rollout at the start of a step, one entry per
    working episode (arrays (B,) unless stated), so that :func:`batch.take` selects
    episodes (a rollout dropping those that are done): the vehicles'
    :class:`~scpipeline.core.types.Motion`, then what follows.
    """

    #: The vehicles' distances from the front bumper to the conflict-area entry (m,
    #: negative once inside).
    av_dist: np.ndarray
    hv_dist: np.ndarray
    #: The protocol (docs/model.md section 7.1): the decider switched on, the interaction
    #: ended, the episode done, and the steps at which (-1: not yet); a log ran out.
    switched: np.ndarray
    k_switch: np.ndarray
    ended: np.ndarray
    k_end: np.ndarray
    done: np.ndarray
    k_done: np.ndarray
    exhausted: np.ndarray
    #: The AV's command: AEB engaged (latched until the end), the decider's command
    #: (m/s^2) and decision code (``DEC_*``) held between decisions, the decider's memory.
    aeb_on: np.ndarray
    cmd: np.ndarray
    code: np.ndarray
    memory: object
    #: Each episode's decider among ``Config.groups`` (None: one decider or none); the
    #: readings each episode takes (None: the parameters', for every episode).
    group: np.ndarray | None
    readings: types.Readings | None
    #: The reactive driver (None for the other HV sources): memory, traits, random
    #: streams, and the AV's accelerations at steps ``k - lag_steps`` to ``k``, oldest
    #: first (m/s^2; (B,) each, the start's before step 0), for its lagged perception.
    driver: drv.DriverMemory | None
    traits: drv.DriverTraits | None
    noise: drv.EpisodeNoise | None
    #: The last step at which the reactive truck is where its followed log puts it (None:
    #: it follows none; ``types.ReactiveTruck.follow``).
    follow_steps: np.ndarray | None
    av_hist: tuple[np.ndarray, ...] | None
    #: Per-episode constants: the crossing, the speed limits in the game (m/s), the arc
    #: lengths at which each vehicle has cleared the conflict area and its extent (m).
    crossing: Crossing
    av_vmax: np.ndarray
    hv_vmax: np.ndarray
    av_clear_s: np.ndarray
    hv_clear_s: np.ndarray
    av_conflict: np.ndarray
    hv_conflict: np.ndarray
    #: Each working episode's row in the logs and in the results (None: the i-th).
    rows: np.ndarray | None
    #: What the recording accumulates (:mod:`scpipeline.core.recording`): the online
    #: reductions (updated in place) and the largest deviation from a reference (m);
    #: the HV's squared speed error from its reference and the steps compared (B, 2).
    online: Online | None
    deviation: np.ndarray | None
    hv_error: np.ndarray | None

    @property
    def n(self) -> int:
        return int(self.av_s.shape[0])

    def evolve(self, **changes: object) -> State:
        """A copy with ``changes``: :func:`dataclasses.replace` without its per-call checks,
        which cost more than a step's arithmetic on small batches."""
        assert changes.keys() <= _STATE_FIELDS, set(changes) - _STATE_FIELDS
        new = object.__new__(State)
        new.__dict__.update(self.__dict__)
        new.__dict__.update(changes)
        return new


_STATE_FIELDS = frozenset(f.name for f in fields(State))


class Command(NamedTuple):
    """The AV command of one step ``k`` and what the step saw to make it (B,).

    ``live``: the episodes not done at ``k`` (those the step moves); ``applied``: the
    command applied (m/s^2); ``shown``: the decision code shown (int8, ``DEC_AEB`` while
    AEB is engaged); ``arrival_gap``: ``|t_AV - t_HV|`` of AEB's constant-speed arrival
    times; ``visibility``: ``(F, theta, in_blind_zone)`` at the present positions if the
    step computed it (the reactive driver's perception steps while a driver is unaware);
    ``av_cleared``: the AV has cleared the conflict area. ``dec_now``: decision step of
    the episode; ``deciding``: the indices of the episodes whose decider ran,
    ``decision`` its answer and ``f_decided`` the F they saw (None: not computed).
    """

    live: np.ndarray
    applied: np.ndarray
    shown: np.ndarray
    arrival_gap: np.ndarray
    visibility: tuple[np.ndarray, np.ndarray, np.ndarray] | None
    av_cleared: np.ndarray
    dec_now: np.ndarray
    deciding: np.ndarray
    decision: deciders.Decision | None
    f_decided: np.ndarray | None


def step(state: State, k: int, config: Config) -> State:
    """One integration step ``k -> k+1`` of every working episode (docs/model.md 7.3)."""
    state, command = decide(state, k, config)
    return advance(state, command, k, config)


def decide(state: State, k: int, config: Config) -> tuple[State, Command]:
    """Items 1-4 of docs/model.md section 7.3: the state at step ``k`` with the decider
    switched on, AEB and the decision updated, and the command applied at ``k``."""
    p = config.params
    live = ~state.done
    # 1. The state at k (and F on the driver's perception steps); switch-on.
    newly_on = live & ~state.switched & (state.hv_dist <= p.scenario.switch_on_distance_m)
    switched, k_switch = state.switched, state.k_switch
    if np.count_nonzero(newly_on):  # (the state's arrays are never written in place)
        switched = switched | newly_on
        k_switch = np.where(newly_on, k, k_switch)
    perceive = isinstance(config.hv, types.ReactiveTruck) and k % config.perception_every == 0
    if perceive and state.driver is not None:
        # Once every driver is aware, perception changes nothing: F is not needed now.
        perceive = int(np.count_nonzero(state.driver.aware)) < state.n
    vis = _visibility_now(state, p) if perceive else None
    av_cleared = state.av_s >= state.av_clear_s  # crossing.av_cleared, threshold computed once
    hv_cleared = state.hv_s >= state.hv_clear_s
    # 2. AEB.
    aeb_on, arrival_gap = _aeb(state, live & switched, k, p)
    # 3. The decision, every decision_period_s from switch-on.
    dec_now = live & switched & ((k - k_switch) % config.every == 0)
    deciding = _decision(state, dec_now, vis, av_cleared, hv_cleared, config)
    code = deciding.code
    if isinstance(config.av, types.FollowLog):
        code = np.where(switched, code, DEC_NONE).astype(np.int8)
    # 4. The command applied.
    applied, shown = _applied(state, switched, aeb_on, deciding.cmd, code, av_cleared, p)
    new = state.evolve(
        switched=switched,
        k_switch=k_switch,
        aeb_on=aeb_on,
        cmd=deciding.cmd,
        code=code,
        memory=deciding.memory,
    )
    return new, Command(
        live=live,
        applied=applied,
        shown=shown,
        arrival_gap=arrival_gap,
        visibility=vis,
        av_cleared=av_cleared,
        dec_now=dec_now,
        deciding=deciding.idx,
        decision=deciding.decision,
        f_decided=deciding.f,
    )


def _applied(
    state: State,
    switched: np.ndarray,
    aeb_on: np.ndarray,
    cmd: np.ndarray,
    code: np.ndarray,
    av_cleared: np.ndarray,
    p: Params,
) -> tuple[np.ndarray, np.ndarray]:
    """The AV command applied (m/s^2): 0 before switch-on, AEB's while it is engaged,
    otherwise the decider's held command ``cmd``; and the decision code shown."""
    applied = np.where(switched, cmd, 0.0)
    if p.av.commit_inside:
        # Inside the conflict area the AV clears it: stopping in the other's path is
        # never the safer choice (AEB, below, still overrides).
        inside = (state.av_dist <= 0) & ~av_cleared
        if np.count_nonzero(inside):
            applied = np.where(inside, np.maximum(applied, 0.0), applied)
    shown = np.where(switched, code, DEC_NONE)
    # Where AEB is engaged (seldom: skipped where it is nowhere, the same values).
    if np.count_nonzero(aeb_on):
        applied = np.where(aeb_on, dynamics.aeb_command(state.av_v, p.aeb), applied)
        shown = np.where(aeb_on, DEC_AEB, shown)
    return applied, shown.astype(np.int8)


def _aeb(state: State, on: np.ndarray, k: int, params: Params) -> tuple[np.ndarray, np.ndarray]:
    """The AEB latch (docs/model.md section 7.2) of the episodes switched on (``on``), and
    the gap of the arrival times it compares. ``aeb.trigger = "predictive"``: engaged where
    triggered before the end, released once the interaction has ended; ``"at_end"``: engaged
    at the end step where the TTA there is in ``[0, tta_threshold_s)``, and kept through the
    post-end time."""
    trigger, arrival_gap = dynamics.aeb_trigger_gap(
        state.av_dist, state.av_v, state.hv_dist, state.hv_v, params.aeb
    )
    at_end = _at_end(state, params)
    if at_end is False:
        aeb_on = state.aeb_on | (on & ~state.ended & trigger)
        aeb_on &= ~state.ended  # AEB overrides the decider until the interaction ends
        return aeb_on, arrival_gap
    predictive = np.logical_not(at_end)
    aeb_on = state.aeb_on | (on & ~state.ended & trigger & predictive)
    aeb_on &= ~(state.ended & predictive)
    ending = on & at_end & (state.k_end == k)
    if np.count_nonzero(ending):
        tta = dynamics.tta_at_end(
            state.av_dist, state.av_v, state.hv_dist, state.hv_v, params.metrics.full_stop_speed
        )
        aeb_on = aeb_on | (ending & (tta >= 0) & (tta < params.aeb.tta_threshold_s))
    return aeb_on, arrival_gap


def _at_end(state: State, params: Params) -> bool | np.ndarray:
    """Where AEB acts at the end (``aeb.trigger = "at_end"``): one value for the batch or
    one per episode."""
    if state.readings is None:
        return params.aeb.trigger == "at_end"
    return state.readings.aeb_at_end


def _visibility_now(state: State, params: Params) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    return visibility.on_paths(
        state.crossing, state.av_s, state.hv_s, params.cab, params.visibility
    )


def _put(a: np.ndarray, idx: np.ndarray | int, values: object) -> np.ndarray:
    """A copy of ``a`` with ``a[idx] = values``."""
    out = a.copy()
    out[idx] = values
    return out


#: No episode decided at a step.
_NO_EPISODES = np.empty(0, dtype=np.intp)
_NO_EPISODES.flags.writeable = False


class _Decided(NamedTuple):
    """The outcome of item 3 of docs/model.md section 7.3: the command, code and decider
    memory of every episode (B,) after the step's decision; the indices of the episodes
    whose decider ran, its answer and the F they saw (None: not computed)."""

    cmd: np.ndarray
    code: np.ndarray
    memory: object
    idx: np.ndarray
    decision: deciders.Decision | None
    f: np.ndarray | None


def _decision(
    state: State,
    dec_now: np.ndarray,
    vis: tuple[np.ndarray, np.ndarray, np.ndarray] | None,
    av_cleared: np.ndarray,
    hv_cleared: np.ndarray,
    config: Config,
) -> _Decided:
    """The deciders run for the episodes due (``dec_now``) and their commands and codes are
    held: the one decider (:func:`_decide`), or each group's for its own episodes
    (``Config.groups``, one sub-batch each)."""
    if config.groups is None:
        if config.decider is None:
            return _Decided(state.cmd, state.code, state.memory, _NO_EPISODES, None, None)
        decider, settled = config.decider, config.settled
        return _decide(state, dec_now, vis, av_cleared, hv_cleared, decider, settled, config)
    assert state.group is not None and isinstance(state.memory, tuple)
    cmd, code, memories = state.cmd, state.code, list(state.memory)
    for g, (decider, settled) in enumerate(config.groups):
        due = dec_now & (state.group == g)
        if not np.count_nonzero(due):
            continue
        part = state.evolve(cmd=cmd, code=code, memory=memories[g])
        out = _decide(part, due, vis, av_cleared, hv_cleared, decider, settled, config)
        cmd, code, memories[g] = out.cmd, out.code, out.memory
    return _Decided(cmd, code, tuple(memories), _NO_EPISODES, None, None)


def _decide(
    state: State,
    dec_now: np.ndarray,
    vis: tuple[np.ndarray, np.ndarray, np.ndarray] | None,
    av_cleared: np.ndarray,
    hv_cleared: np.ndarray,
    decider: deciders.Decider,
    settled: Settled | None,
    config: Config,
) -> _Decided:
    """``decider`` runs for the episodes due (``dec_now``) and its commands and codes are
    held. A stateless game with no conflict left has a known command (``settled``): those
    episodes are not decided. The others decide as one sub-batch (episodes switch on at
    different steps)."""
    cmd, code, memory = state.cmd, state.code, state.memory
    if not np.count_nonzero(dec_now):  # most steps (counting costs less than indexing)
        return _Decided(cmd, code, memory, _NO_EPISODES, None, None)
    idx = np.flatnonzero(dec_now)
    if idx.size and settled is not None:
        clear = av_cleared[idx] | hv_cleared[idx]
        if np.count_nonzero(clear):
            done_idx = idx[clear]
            cmd = _put(cmd, done_idx, settled(state.av_v[done_idx], state.av_vmax[done_idx]))
            code = _put(code, done_idx, DEC_GO)
            idx = idx[~clear]
    if not idx.size:
        return _Decided(cmd, code, memory, idx, None, None)
    sub = _SubBatch(state, idx, config.params)
    # F at the present positions, computed only if it is used: by the decider
    # (``uses_f_now``) or for the decision record.
    f = None
    if vis is not None:
        f = sub.pick(vis[0])
    elif config.record_decisions or decider.uses_f_now:
        f = sub.visibility_now()
    whole = sub.whole or memory is None
    sub_mem = memory if whole else batch.take(memory, idx)
    sub_mem, decision = decider.select(sub_mem, sub.observation(f, av_cleared, hv_cleared))
    memory = sub_mem if whole else batch.put(memory, idx, sub_mem)
    return _Decided(
        _put(cmd, idx, decision.cmd), _put(code, idx, decision.code), memory, idx, decision, f
    )


class _SubBatch:
    """The episodes ``idx`` deciding at one step: their values, and their crossing, taken
    once and only if the visibility is evaluated."""

    def __init__(self, state: State, idx: np.ndarray, params: Params) -> None:
        self.state, self.idx, self.params = state, idx, params
        self.whole = idx.size == state.n
        self._crossing: Crossing | None = None

    def pick(self, a: np.ndarray) -> np.ndarray:
        """The values of the deciding episodes."""
        return a if self.whole else a[self.idx]

    @property
    def crossing(self) -> Crossing:
        """The crossing of the deciding episodes (taken at the first call)."""
        if self._crossing is None:
            c = self.state.crossing
            self._crossing = c if self.whole else c.take(self.idx)
        return self._crossing

    def visibility_now(self) -> np.ndarray:
        """F at the present positions."""
        st, p, pick = self.state, self.params, self.pick
        return visibility.on_paths(
            self.crossing, pick(st.av_s), pick(st.hv_s), p.cab, p.visibility
        )[0]

    def visibility(self, av_dist: np.ndarray, hv_dist: np.ndarray) -> np.ndarray:
        """F at these distances, (b,) or (K, b) for the b deciding episodes."""
        c, p, pick = self.state.crossing, self.params, self.pick
        if c.axis_starts is not None:
            # The paper's layout, shared by every episode: the arc lengths from the
            # deciding episodes' own values, without taking their crossing.
            av_s, hv_s = pick(c.av_entry_s) - av_dist, pick(c.hv_entry_s) - hv_dist
            l_front = None if c.hv_l_front is None else pick(c.hv_l_front)
            # The deciding episodes' blind zones along the last axis, as the arc lengths.
            fast = visibility.observe_paper(c, av_s, hv_s, p.cab, p.visibility, l_front)
            if fast is not None:  # element-wise: any shape, the batch as the last axis
                return fast[0]
        sub = self.crossing
        av_s, hv_s = sub.av_entry_s - av_dist, sub.hv_entry_s - hv_dist
        if av_dist.ndim == 2:  # on_paths takes (b, K)
            return visibility.on_paths(sub, av_s.T, hv_s.T, p.cab, p.visibility)[0].T
        return visibility.on_paths(sub, av_s, hv_s, p.cab, p.visibility)[0]

    def observation(
        self, f: np.ndarray | None, av_cleared: np.ndarray, hv_cleared: np.ndarray
    ) -> deciders.Observation:
        """What the deciders see, with F now ``f``."""
        st, pick = self.state, self.pick
        return deciders.Observation(
            av_dist=pick(st.av_dist),
            av_speed=pick(st.av_v),
            hv_dist=pick(st.hv_dist),
            hv_speed=pick(st.hv_v),
            av_vmax=pick(st.av_vmax),
            hv_vmax=pick(st.hv_vmax),
            f_now=f,
            av_length=pick(st.crossing.av_length),
            hv_length=pick(st.crossing.hv_length),
            av_conflict=pick(st.av_conflict),
            hv_conflict=pick(st.hv_conflict),
            av_cleared=pick(av_cleared),
            hv_cleared=pick(hv_cleared),
            visibility_fn=self.visibility,
            readings=self.readings,
        )

    @property
    def readings(self) -> types.Readings | None:
        """The readings of the deciding episodes (None: the parameters')."""
        r = self.state.readings
        return r if r is None or self.whole else r.take(self.idx)


def advance(state: State, command: Command, k: int, config: Config) -> State:
    """Items 5-6 of docs/model.md section 7.3: the HV and AV updates under the command of
    step ``k``, then the end check on the state at ``k+1``. Episodes already done keep
    their state (the reactive driver's memory runs on)."""
    live = command.live
    # 5. The HV, then the AV (a logged one may run out).
    hv_s, hv_v, hv_a, driver, hv_out = _hv_update(state, command, k, config)
    av_s, av_v, av_a, av_out = _av_update(state, command, k, config)
    exhausted = state.exhausted
    for out in (hv_out, av_out):
        if out is not None:
            exhausted = exhausted | (live & out)
    if np.count_nonzero(state.done):
        # Done episodes are frozen: their old values go back into the new arrays (each made
        # afresh this step, or the old array itself for the constant-speed truck's speed).
        frozen = np.flatnonzero(state.done)
        for new, old in (
            (av_s, state.av_s),
            (av_v, state.av_v),
            (av_a, state.av_a),
            (hv_s, state.hv_s),
            (hv_v, state.hv_v),
            (hv_a, state.hv_a),
        ):
            if new is not old:
                new[frozen] = old[frozen]
    av_hist = state.av_hist
    if av_hist is not None:  # in the dtype of the start's accelerations, as they came
        av_hist = (*av_hist[1:], av_a.astype(av_hist[-1].dtype, copy=False))

    # 6. The end check on the state at k + 1, and the post-end time.
    crossing = state.crossing
    av_dist, hv_dist = crossing.av_distance(av_s), crossing.hv_distance(hv_s)
    reached = (av_dist <= 0) | (hv_dist <= 0)
    newly_end = live & ~state.ended & reached & ~exhausted
    # Only where something happens (the state's arrays are never written in place).
    ended, k_end, done, k_done = state.ended, state.k_end, state.done, state.k_done
    if np.count_nonzero(newly_end):
        ended = ended | newly_end
        k_end = np.where(newly_end, k + 1, k_end)
    if np.count_nonzero(ended) or np.count_nonzero(exhausted):
        finish = live & ((ended & (k + 1 - k_end >= config.post_steps)) | exhausted)
        done = done | finish
        k_done = np.where(finish, np.where(exhausted, k, k + 1), k_done)
    return state.evolve(
        av_s=av_s,
        av_v=av_v,
        av_a=av_a,
        hv_s=hv_s,
        hv_v=hv_v,
        hv_a=hv_a,
        av_dist=av_dist,
        hv_dist=hv_dist,
        ended=ended,
        k_end=k_end,
        done=done,
        k_done=k_done,
        exhausted=exhausted,
        driver=driver,
        av_hist=av_hist,
    )


def column(x: np.ndarray, k: int, rows: np.ndarray | None) -> np.ndarray:
    """Column ``k`` of a (B, T) array for the working episodes ``rows`` (None: all), as a
    contiguous copy (cheapest from a column-major array, as replays pass their logs)."""
    return x[:, k].copy() if rows is None else x[rows, k]


def _from_log(
    log: types.Trajectory, k: int, rows: np.ndarray | None
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Arc length, speed and acceleration at step ``k`` of a log, as floats, and where the
    log has run out."""
    # Contiguous copies, not column views of the log.
    s, v, a = (column(x, k, rows).astype(float, copy=False) for x in (log.s, log.v, log.a))
    return s, v, a, ~column(log.valid, k, rows)


def _hv_update(
    state: State, command: Command, k: int, config: Config
) -> tuple[np.ndarray, np.ndarray, np.ndarray, drv.DriverMemory | None, np.ndarray | None]:
    """The HV at step ``k+1``: ``(s, v, a, driver memory, where the log ran out)`` (the last
    None but for a logged HV)."""
    dt = config.params.scenario.dt
    match config.hv:
        case types.LogTruck(trajectory=log):
            s, v, a, out = _from_log(log, k + 1, state.rows)
            return s, v, a, state.driver, out
        case types.ReactiveTruck(follow=follow):
            driver, a_new = _driver_step(state, command, k, config)
            hv_s, hv_v = dynamics.integrate(state.hv_s, state.hv_v, a_new, dt)
            hv_a = np.where(hv_v <= 0, np.maximum(a_new, 0.0), a_new)
            if follow is not None and state.follow_steps is not None:
                on_log = k + 1 <= state.follow_steps
                if np.count_nonzero(on_log):
                    s, v, a, _ = _from_log(follow, k + 1, state.rows)
                    hv_s, hv_v, hv_a = (
                        np.where(on_log, x, y) for x, y in ((s, hv_s), (v, hv_v), (a, hv_a))
                    )
            return hv_s, hv_v, hv_a, driver, None
        case types.ConstantTruck():
            return state.hv_s + state.hv_v * dt, state.hv_v, np.zeros(state.n), state.driver, None
    assert_never(config.hv)


def _driver_step(
    state: State, command: Command, k: int, config: Config
) -> tuple[drv.DriverMemory, np.ndarray]:
    """The reactive driver's step ``k`` (docs/model.md section 8): its new memory and the HV
    acceleration. It perceives the AV's acceleration ``lag_steps`` ago (the oldest in
    ``State.av_hist``) and F at the present positions (computed by :func:`decide` on perception
    steps)."""
    assert state.driver is not None and state.noise is not None and state.traits is not None
    assert state.av_hist is not None
    p, n = config.params, state.n
    perceive = k % config.perception_every == 0
    # The awareness draws are read on perception steps only.
    normal, uniform = state.noise.normal(k), state.noise.uniform(k) if perceive else None
    f_now = command.visibility[0] if command.visibility is not None else np.zeros(n)
    return drv.step(
        state.driver,
        k * p.scenario.dt,
        k,
        p.scenario.dt,
        state.hv_dist,
        state.hv_v,
        state.av_dist,
        state.av_v,
        state.av_hist[0],
        command.av_cleared,
        f_now,
        state.traits,
        p.driver,
        normal,
        uniform,
        perceive,
        np.ones(n, dtype=bool),
    )


def _av_update(
    state: State, command: Command, k: int, config: Config
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]:
    """The AV at step ``k+1`` (docs/model.md section 5, or its log): ``(s, v, a, where the
    log ran out)`` (the last None but for a logged AV)."""
    match config.av:
        case types.FollowLog(trajectory=log):
            return _from_log(log, k + 1, state.rows)
        case types.Decide() | types.DecideEach():
            p = config.params
            dt = p.scenario.dt
            av_a, av_v = dynamics.av_step(state.av_v, state.av_a, command.applied, dt, p.av)
            return state.av_s + av_v * dt, av_v, av_a, None
    assert_never(config.av)
