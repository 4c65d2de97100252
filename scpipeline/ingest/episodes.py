"""Cut a recording's message stream into episodes and derive their rows with the core.

:class:`EpisodeCutter` consumes messages in log-time order (topics and fields of
``scpipeline.contract.logschema``, data_schema/README.md, after any mapping) and yields, per
interaction, either an :class:`~scpipeline.ingest.derive.EpisodeRows` (rows for
``episodes``, ``samples``, ``decisions``, ``eeg_bandpower``) or a :class:`Quarantined` (an
incomplete or unusable episode, with the reason), in the order the episodes close. Memory
is bounded: the current episode's buffers, the EEG since the previous ``done``, the
messages of one log time, and the closed episodes waiting to be derived together (at most
``batch``, :data:`BATCH_EPISODES`) are held.

The messages of one log time are taken in a fixed order, whatever their order in the file
(:data:`TIE_ORDER`): ``/hv/geometry``; then the ``end`` and ``done`` events, so that an
episode closed at that instant still gets the states of that instant (the ``done`` episode
takes rows until the stream is past it); then ``spawn`` and ``switch_on``, so that an
episode opened at that instant starts with the states of that instant; then every other
message, in file order. A ``done`` and the next ``spawn`` at one instant both get its states.

Per episode everything is computed by the core's own functions:

- the crossing from ``/hv/geometry`` (``geometry.paper_crossing``; defaults if absent);
- arc lengths by ``Paths.project`` (lateral offset > 1 m flags ``*_off_path``);
- the logged states on the core's step grid (on-grid stamps are taken as they are, other
  rates are linearly interpolated), replayed from spawn by
  :func:`scpipeline.ingest.derive.derive` (``rollout(av=FollowLog(..), hv=LogTruck(..))``, so
  the core finds switch-on, end, AEB and done itself; outcomes by ``metrics.compute``; the
  ``episodes`` and ``samples`` rows); the closed episodes of one parameter set are
  derived in one batched rollout (``derive.derive_batch``, the same rows as one at a time);
- EEG stage band power by ``eeg.stage_band_powers``, a batch of episodes at once.

The per-step ``decision`` array of a log replay is filled from the logged ``/av/decision``
(held between decision steps, ``aeb`` where the core's AEB check fires), so that
``decision_switches`` counts the logged algorithm's decisions.

Damage inside an episode quarantines it rather than being smoothed over: a gap of more than
``max_gap_s`` (:data:`MAX_GAP_S`) in ``/hv/state`` or ``/av/state`` between spawn and done,
two messages of a topic with one stamp and different values (identical copies are dropped),
or a non-finite number in one of its events. A gap in ``/hv/controls`` leaves the controls
of the steps inside it empty (with a warning).
"""

from __future__ import annotations

import math
import operator
from collections import deque
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from scpipeline.contract import vocabulary
from scpipeline.core import geometry
from scpipeline.core import params as params_mod
from scpipeline.core.params import ParamError, Params
from scpipeline.core.types import Trajectory
from scpipeline.ingest import derive, fields
from scpipeline.ingest import eeg as eeg_mod
from scpipeline.ingest.derive import EpisodeRows
from scpipeline.ingest.readers import Message, Problem

__all__ = [
    "BATCH_EPISODES",
    "MAX_GAP_S",
    "OFF_PATH_M",
    "TIE_ORDER",
    "EpisodeCutter",
    "Quarantined",
]

#: A lateral offset from the path above this (m) means the vehicle left its path.
OFF_PATH_M = 1.0
#: The longest gap (s) between consecutive ``/hv/state`` or ``/av/state`` samples of an
#: episode (spawn to done) that is interpolated; a longer one quarantines the episode.
MAX_GAP_S = 0.2
#: The order in which the messages of one log time are taken: ``/hv/geometry``, then the
#: ``/episode/event`` kinds in this order, then every other message (file order within each).
TIE_ORDER = ("/hv/geometry", "end", "done", "spawn", "switch_on")
_EVENT_RANK = {kind: i for i, kind in enumerate(TIE_ORDER) if not kind.startswith("/")}
_UNKNOWN_EVENT_RANK = len(TIE_ORDER)
_OTHER_RANK = len(TIE_ORDER) + 1
#: At most this many messages of one log time are held (a log whose log times do not advance
#: is taken in batches of this size).
_TIE_GROUP_MAX = 4096
#: Two stamps this close (s) are one instant (stamps are floats: one instant written by two
#: computations may differ in the last bits).
_SAME_INSTANT_S = 1e-6
#: Episodes derived together in one batched rollout (and held until then); 1: one at a time.
BATCH_EPISODES = 64
#: An episode is finalised once the stream is this far (s) past its ``done`` marker.
_SETTLE_S = 0.5
_LINE_HZ = 50.0
_EVENT_FIELDS = ("session_id", "subject_id", "episode_index", "algorithm", "speed_limit_kmh")
_GEOMETRY_TO_PARAMS = {
    "lane_width": "scenario.lane_width",
    "hv_length": "scenario.hv_length",
    "hv_width": "scenario.hv_width",
    "av_length": "scenario.av_length",
    "av_width": "scenario.av_width",
    "cab_w": "cab.w",
    "cab_w_e": "cab.w_e",
    "cab_l_e": "cab.l_e",
    "cab_h_e": "cab.h_e",
    "cab_h_sm": "cab.h_sm",
    "cab_h_fm": "cab.h_fm",
    "cab_length": "cab.cab_length",
}
_STATE_GET = operator.itemgetter(*fields.RANGES["/hv/state"])
_CONTROL_GET = operator.itemgetter(*fields.RANGES["/hv/controls"])
if tuple(fields.RANGES["/hv/state"]) != ("x", "y", "speed", "accel") or tuple(
    fields.RANGES["/hv/controls"]
) != ("throttle", "brake", "steering"):  # the fast rows below read them in this order
    raise RuntimeError("the field order of fields.RANGES changed")
#: The logged decisions held between decision steps (AEB comes from the core's own check).
_DECISION_CODES = {
    vocabulary.DECISION_NAMES[c]: c for c in (vocabulary.DEC_GO, vocabulary.DEC_YIELD)
}
_isfinite = math.isfinite


@dataclass(frozen=True)
class Quarantined:
    """An episode that cannot go into ``episodes``: where and why."""

    location: str
    reason: str


@dataclass
class _Episode:
    """Buffers of the open episode."""

    events: dict[str, tuple[float, dict[str, Any]]] = field(default_factory=dict)
    hv: list[tuple[float, ...]] = field(default_factory=list)
    ctrl: list[tuple[float, ...]] = field(default_factory=list)
    av: list[tuple[float, ...]] = field(default_factory=list)
    dec: list[dict[str, Any]] = field(default_factory=list)
    baseline_start: float = 0.0
    geometry: dict[str, Any] | None = None
    refused: str | None = None  # why the episode cannot be used, found while it was open

    @property
    def info(self) -> dict[str, Any]:
        return self.events["spawn"][1]

    @property
    def label(self) -> str:
        info = self.info
        try:
            return f"{info['session_id']}/{int(info['episode_index']):02d}"
        except (KeyError, TypeError, ValueError):
            return f"episode at t={self.events['spawn'][0]:.2f} s"


@dataclass
class _Chunk:
    t0: float
    fs: float
    channels: tuple[str, ...]
    x: np.ndarray  # (n_channels, n)
    t1: float = field(init=False)  # end of the chunk

    def __post_init__(self) -> None:
        self.t1 = self.t0 + self.x.shape[1] / self.fs


@dataclass(frozen=True)
class _Ready:
    """A closed episode ready to be derived: its buffers (for the event warnings), its
    place, identification, parameters and crossing (one row), its logged states on the
    step grid and logged decisions, the EEG chunks it may use, its warnings so far, and its
    slot among the cutter's warnings (filled once it is derived)."""

    ep: _Episode
    where: str
    info: derive.EpisodeInfo
    params: Params
    crossing: geometry.Crossing
    logged: derive.Logged
    decisions: list[dict[str, Any]]
    eeg: list[_Chunk]
    warnings: list[str]
    slot: list[str]


#: What the cutter's steps hand on: rows, a quarantined episode, or one to derive.
_Item = EpisodeRows | Quarantined | _Ready


#: The errors of a derivation that quarantine the episode (not the file).
_CANNOT_DERIVE = (ValueError, ArithmeticError, IndexError, KeyError, TypeError)


def _cannot_derive(where: str, exc: Exception) -> Quarantined:
    text = " ".join(str(exc).split())[:200]
    return Quarantined(where, f"cannot derive the episode: {type(exc).__name__} {text}")


def _state_row(t: float, data: dict[str, Any]) -> tuple[float, ...] | None:
    """``(t, x, y, speed, accel)`` when each is a float within :data:`fields.RANGES` (the
    usual case), else None: :func:`_row` then converts or rejects exactly. NaN fails every
    comparison, so it is never in range."""
    try:
        x, y, v, a = _STATE_GET(data)
    except KeyError:
        return None
    if (
        type(x) is float
        and type(y) is float
        and type(v) is float
        and type(a) is float
        and -1e4 <= x <= 1e4
        and -1e4 <= y <= 1e4
        and 0.0 <= v <= 100.0
        and -50.0 <= a <= 50.0
    ):
        return (t, x, y, v, a)
    return None


def _control_row(t: float, data: dict[str, Any]) -> tuple[float, ...] | None:
    """``(t, throttle, brake, steering)`` when each is a float within range, else None."""
    try:
        th, br, st = _CONTROL_GET(data)
    except KeyError:
        return None
    if (
        type(th) is float
        and type(br) is float
        and type(st) is float
        and 0.0 <= th <= 1.0
        and 0.0 <= br <= 1.0
        and -20.0 <= st <= 20.0
    ):
        return (t, th, br, st)
    return None


def _row(t: float, data: dict[str, Any], topic: str) -> tuple[float, ...]:
    """``(t, *fields)`` of a state or controls message, each field checked
    (:func:`fields.number`); :class:`fields.BadField` names the first bad one."""
    return (t, *(fields.number(data, name, b) for name, b in fields.RANGES[topic].items()))


def _rank(msg: Message) -> int:
    """The place of ``msg`` among the messages of its log time (:data:`TIE_ORDER`)."""
    topic = msg.topic
    if topic == "/episode/event":
        kind = msg.data.get("kind")
        return _EVENT_RANK.get(kind, _UNKNOWN_EVENT_RANK) if type(kind) is str else _OTHER_RANK
    return 0 if topic == "/hv/geometry" else _OTHER_RANK


def _non_finite(data: dict[str, Any]) -> tuple[str, float] | None:
    """The first field of ``data`` holding a non-finite float, and its value; None if none."""
    for name, v in data.items():
        if type(v) is float and not _isfinite(v):
            return name, v
    return None


class _BadMessage(Exception):
    pass


class EpisodeCutter:
    """Streaming cutter for one recording; see the module docstring.

    ``source`` is written to the ``source`` column; ``name`` prefixes nothing (locations are
    relative to the file). After :meth:`run` is exhausted, ``problems`` holds message-level
    trouble (undecodable fields) and ``warnings`` non-fatal notes (e.g. missing geometry,
    event-time mismatches).
    """

    def __init__(
        self,
        source: str,
        params: Params | None = None,
        *,
        max_gap_s: float = MAX_GAP_S,
        batch: int = BATCH_EPISODES,
    ) -> None:
        self.source = source
        self.params = params or Params()
        self.max_gap_s = max_gap_s
        self.batch = batch
        self._dt = self.params.scenario.dt
        self.problems: list[Problem] = []
        # Warnings in the order they arise; an episode's own (a list) fill in once it is
        # derived, in its place.
        self._warnings: list[str | list[str]] = []
        self._queue: list[EpisodeRows | Quarantined | _Ready] = []
        self._waiting = 0  # _Ready episodes in the queue
        self._trouble: dict[tuple[str, str], int] = {}
        self._geometry: dict[str, Any] | None = None
        self._geometry_warned = False
        self._open: _Episode | None = None
        self._pending: _Episode | None = None
        self._tail_hv: deque[tuple[float, ...]] = deque(maxlen=4)
        self._tail_ctrl: deque[tuple[float, ...]] = deque(maxlen=4)
        self._eeg: list[_Chunk] = []
        self._eeg_warned: set[str] = set()
        self._last_done: float | None = None
        self._first_stamp: float | None = None
        self._last_stamp = 0.0
        # the messages of the latest log time, in arrival order, and whether that may not
        # be their order (a message of an earlier log time, or one with a rank)
        self._group: list[Message] = []
        self._group_ns = -(2**63)
        self._tied = False

    # ------------------------------------------------------------------ streaming

    @property
    def warnings(self) -> list[str]:
        """Non-fatal notes, in the order they arose (an episode's once it is derived)."""
        return [w for item in self._warnings for w in ([item] if type(item) is str else item)]

    def _warn(self, text: str) -> None:
        self._warnings.append(text)

    def run(self, messages: Iterable[Message]) -> Iterator[EpisodeRows | Quarantined]:
        take = self._take
        for msg in messages:
            out = take(msg)
            if out:
                yield from self._out(out)
        yield from self.finish()

    def feed(self, msg: Message) -> Iterator[EpisodeRows | Quarantined]:
        """Take one message; what completes (messages of one log time are taken together,
        when a later log time arrives or at :meth:`finish`; episodes are derived
        ``batch`` at a time)."""
        yield from self._out(self._take(msg) or ())

    def _out(self, items: Iterable[_Item], final: bool = False) -> list[EpisodeRows | Quarantined]:
        """What goes out now, in order: episodes wait to be derived with their batch (the
        next ``batch`` of them, or all at the end), and what came after them waits too."""
        for item in items:
            self._queue.append(item)
            self._waiting += isinstance(item, _Ready)
        if not (final or self._waiting == 0 or self._waiting >= self.batch):
            return []
        queue, self._queue, self._waiting = self._queue, [], 0
        derived = iter(self._derive_all([q for q in queue if isinstance(q, _Ready)]))
        return [next(derived) if isinstance(q, _Ready) else q for q in queue]

    def _take(self, msg: Message) -> list[_Item] | None:
        """Hold ``msg`` with the other messages of its log time; once a later log time
        arrives, step through the held ones in :data:`TIE_ORDER`. What completes, in order."""
        ns = msg.log_time_ns
        out = None
        group = self._group
        if group and (ns > self._group_ns or len(group) >= _TIE_GROUP_MAX):
            out = self._release()
            group = self._group
        if ns > self._group_ns:
            self._group_ns = ns
        elif ns < self._group_ns:
            self._tied = True
        topic = msg.topic
        if topic == "/episode/event" or topic == "/hv/geometry":
            self._tied = True
        group.append(msg)
        return out

    def _release(self) -> list[_Item] | None:
        """Step through the held messages: by log time (a late one first), rank, arrival.
        Most groups hold only messages of one log time without a rank: their arrival order
        is that order, and they are not sorted."""
        group, self._group = self._group, []
        if self._tied and len(group) > 1:
            keyed = [(m.log_time_ns, _rank(m), i, m) for i, m in enumerate(group)]
            keyed.sort(key=_group_key)
            group = [k[3] for k in keyed]
        self._tied = False
        out: list[_Item] | None = None
        step = self._step
        for msg in group:
            done = step(msg)
            if done:
                out = done if out is None else out + done
        return out

    def _time(self, msg: Message) -> float:
        """The message's time (s): its ``stamp``, else (absent, or not finite: counted) its
        log time."""
        stamp: Any = msg.data.get("stamp")
        ts = type(stamp)
        if ts is float:
            if _isfinite(stamp):
                return float(stamp)
        elif ts is int or (ts is not bool and isinstance(stamp, int | float)):
            try:
                t = float(stamp)
            except OverflowError:  # an integer beyond any float
                t = math.inf
            if _isfinite(t):
                return t
        else:
            return msg.log_time_ns / 1e9
        self._count(msg.topic, f"field 'stamp' is not finite ({stamp}): the log time is used")
        return msg.log_time_ns / 1e9

    def _step(self, msg: Message) -> list[_Item] | None:
        """Take one message; what it completes (None: nothing), in order."""
        data = msg.data
        t = data.get("stamp")
        if type(t) is not float or not _isfinite(t):
            t = self._time(msg)
        if self._first_stamp is None:
            self._first_stamp = t
        if t > self._last_stamp:
            self._last_stamp = t
        out: list[_Item] | None = None
        pending = self._pending
        if pending is not None and t > pending.events["done"][0] + _SETTLE_S:
            out = [self._finalise(pending)]
            self._pending = pending = None
        topic = msg.topic
        if topic == "/hv/state":
            row = _state_row(t, data) or self._slow_row(t, msg)
            if row is not None:
                (self._open.hv if self._open is not None else self._tail_hv).append(row)
                if pending is not None:
                    pending.hv.append(row)
        elif topic == "/hv/controls":
            row = _control_row(t, data) or self._slow_row(t, msg)
            if row is not None:
                (self._open.ctrl if self._open is not None else self._tail_ctrl).append(row)
                if pending is not None:
                    pending.ctrl.append(row)
        elif topic == "/av/state":
            row = _state_row(t, data) or self._slow_row(t, msg)
            if row is not None:
                for target in (self._open, pending):
                    if target is not None:
                        target.av.append(row)
        elif topic == "/av/decision":
            self._decision(t, msg)
        elif topic == "/eeg":
            try:
                self._add_eeg(t, data)
            except _BadMessage as exc:
                self._count(topic, str(exc))
        elif topic == "/episode/event":
            done = list(self._event(t, data))
            if done:
                out = done if out is None else out + done
        elif topic == "/hv/geometry":
            self._geometry = dict(data)
        return out

    def _slow_row(self, t: float, msg: Message) -> tuple[float, ...] | None:
        """The row of a state or controls message the fast path declined; None if a field
        breaks its rule (:meth:`_bad`)."""
        try:
            return _row(t, msg.data, msg.topic)
        except fields.BadField as exc:
            self._bad(t, msg.topic, str(exc))
            return None

    def _decision(self, t: float, msg: Message) -> None:
        """An ``/av/decision`` for the episodes it belongs to, checked and normalised."""
        targets = [ep for ep in (self._open, self._pending) if ep is not None]
        try:
            dec = fields.decision(msg.data)
        except fields.BadField as exc:
            self._bad(t, msg.topic, str(exc))
            return
        for ep in targets:
            ep.dec.append({**dec, "stamp": t})

    def _bad(self, t: float, topic: str, reason: str) -> None:
        """A message with a field that breaks its rule: it quarantines the open episode
        and the one waiting after its ``done`` if the message is within it (the first
        reason is kept); one that belongs to no episode is counted as a problem."""
        hit = False
        pending = self._pending
        for ep in (self._open, pending):
            if ep is None or (ep is pending and t > ep.events["done"][0] + self._dt):
                continue
            hit = True
            if ep.refused is None:
                ep.refused = f"the {topic} message at t={t:.2f} s: {reason}: refused"
        if not hit:
            self._count(topic, reason)

    def finish(self) -> Iterator[EpisodeRows | Quarantined]:
        """What the end of the stream completes: the held messages' episodes, the episode
        waiting after its ``done``, the open one (incomplete), every episode still to be
        derived; then the problems."""
        yield from self._out(list(self._finish()), final=True)

    def _finish(self) -> Iterator[_Item]:
        yield from self._release() or ()
        if self._pending is not None:
            yield self._finalise(self._pending)
            self._pending = None
        if self._open is not None:
            ep, self._open = self._open, None
            missing = [k for k in ("switch_on", "end", "done") if k not in ep.events]
            yield Quarantined(
                f"episode {ep.label} (t={ep.events['spawn'][0]:.2f} s)",
                f"incomplete: the recording ends at t={self._last_stamp:.2f} s before its "
                f"{'/'.join(repr(m) for m in missing)} marker",
            )
        for (topic, reason), n in sorted(self._trouble.items()):
            self.problems.append(Problem(f"topic {topic} ({n} messages)", reason))
        self._trouble.clear()

    def _count(self, topic: str, reason: str) -> None:
        key = (topic, reason)
        self._trouble[key] = self._trouble.get(key, 0) + 1

    def _add_eeg(self, t: float, data: dict[str, Any]) -> None:
        try:
            fs = fields.number(data, "fs")
        except fields.BadField as exc:
            raise _BadMessage(str(exc)) from None
        channels = data.get("channels")
        samples = data.get("samples")
        if not isinstance(channels, list) or not channels or not isinstance(samples, list):
            raise _BadMessage("fields 'channels'/'samples' missing or not lists")
        n_ch = len(channels)
        if fs <= 0 or len(samples) % n_ch:
            raise _BadMessage(f"{len(samples)} samples do not divide into {n_ch} channels")
        try:
            x = np.asarray(samples)
        except (TypeError, ValueError):
            raise _BadMessage("samples are not numbers") from None
        if x.size and x.dtype.kind not in "fiu":  # strings or anything else: not numbers
            raise _BadMessage("samples are not numbers")
        x = x.astype(np.float64).reshape(n_ch, -1)
        if not all(isinstance(c, str) for c in channels):
            raise _BadMessage("field 'channels' holds names that are not text")
        if x.shape[1] == 0:
            return
        self._eeg.append(_Chunk(t, fs, tuple(str(c) for c in channels), x))
        if self._open is None and self._pending is None and len(self._eeg) > 1:
            # Free driving: the chunks before the previous done are no one's baseline.
            keep_from = self._last_done if self._last_done is not None else -math.inf
            self._eeg = [c for c in self._eeg if c.t1 > keep_from]

    def _event(self, t: float, data: dict[str, Any]) -> Iterator[_Item]:
        kind = data.get("kind")
        if kind == "spawn":
            yield from self._spawn(t, data)
        elif kind in ("switch_on", "end", "done"):
            cur = self._open
            if cur is None:
                self._warn(f"event {kind!r} at t={t:.2f} s outside any episode: ignored")
                return
            if kind in cur.events:
                self._warn(f"episode {cur.label}: second {kind!r} event at t={t:.2f} s ignored")
                return
            cur.events[kind] = (t, dict(data))
            _refuse_non_finite(cur, str(kind), data)
            for name in _EVENT_FIELDS:
                if name in data and name in cur.info and data[name] != cur.info[name]:
                    self._warn(
                        f"episode {cur.label}: {kind!r} event has {name}={data[name]!r}, "
                        f"spawn had {cur.info[name]!r}"
                    )
            if kind == "done":
                self._open = None
                self._pending = cur
                self._last_done = t
        else:
            self._count("/episode/event", f"unknown event kind {kind!r}")

    def _spawn(self, t: float, data: dict[str, Any]) -> Iterator[_Item]:
        """Open an episode at ``t``: the one waiting after its ``done`` is finalised first,
        unless that ``done`` is at this same instant (it still takes this instant's states,
        see :data:`TIE_ORDER`); an open one is incomplete."""
        pending = self._pending
        if pending is not None and t > pending.events["done"][0] + _SAME_INSTANT_S:
            yield self._finalise(pending)
            self._pending = None
        if self._open is not None:
            old = self._open
            missing = [k for k in ("end", "done") if k not in old.events]
            yield Quarantined(
                f"episode {old.label} (t={old.events['spawn'][0]:.2f} s)",
                f"incomplete: no {'/'.join(repr(m) for m in missing)} marker before the "
                f"next spawn at t={t:.2f} s",
            )
        ep = _Episode()
        ep.events["spawn"] = (t, dict(data))
        _refuse_non_finite(ep, "spawn", data)
        ep.hv.extend(self._tail_hv)
        ep.ctrl.extend(self._tail_ctrl)
        self._tail_hv.clear()
        self._tail_ctrl.clear()
        start = self._last_done if self._last_done is not None else self._first_stamp
        ep.baseline_start = float(start if start is not None else t)
        ep.geometry = self._geometry
        self._open = ep

    # ------------------------------------------------------------------ one episode

    def _finalise(self, ep: _Episode) -> Quarantined | _Ready:
        """The episode closed after its ``done``: ready to derive, or quarantined."""
        where = f"episode {ep.label} (t={ep.events['spawn'][0]:.2f} s)"
        if "end" not in ep.events:
            return Quarantined(where, "incomplete: no 'end' marker before its 'done' marker")
        try:
            if ep.refused is not None:
                return Quarantined(where, ep.refused)
            return self._ready(ep, where)
        except _Unusable as exc:
            return Quarantined(where, str(exc))
        except _CANNOT_DERIVE as exc:
            return _cannot_derive(where, exc)
        finally:
            self._trim_eeg(ep)

    def _trim_eeg(self, ep: _Episode) -> None:
        done = ep.events["done"][0]
        self._eeg = [c for c in self._eeg if c.t1 > done]

    def _episode_params(self, ep: _Episode, warnings: list[str]) -> Params:
        geo = ep.geometry
        if geo is None:
            if not self._geometry_warned:
                self._geometry_warned = True
                self._warn(
                    "no /hv/geometry message: using the default lane width, vehicle and cab "
                    "dimensions (ScenarioParams/CabParams defaults)"
                )
            return self.params
        overrides: dict[str, Any] = {}
        absent = []
        for name, dotted in _GEOMETRY_TO_PARAMS.items():
            v = geo.get(name)
            if isinstance(v, int | float) and not isinstance(v, bool):
                overrides[dotted] = float(v)
            else:
                absent.append(name)
        if absent and not self._geometry_warned:
            self._geometry_warned = True
            self._warn(f"/hv/geometry lacks {', '.join(absent)}: using the defaults for them")
        try:
            return params_mod.replace(self.params, overrides)
        except ParamError as exc:
            raise _Unusable(f"invalid /hv/geometry: {exc}") from None

    def _ready(self, ep: _Episode, where: str) -> _Ready:
        """What deriving the episode needs, taken from its buffers now (the EEG it may
        use too: the buffers move on)."""
        warnings: list[str] = []
        info, limit = _episode_info(ep, self.source)
        p = self._episode_params(ep, warnings)
        crossing = geometry.paper_crossing(1, p.scenario)
        logged, decisions = _logged(
            ep, crossing, p, limit, info.episode_id, warnings, self.max_gap_s
        )
        eeg = [c for c in self._eeg if c.t1 > ep.baseline_start]
        slot: list[str] = []
        self._warnings.append(slot)
        return _Ready(ep, where, info, p, crossing, logged, decisions, eeg, warnings, slot)

    def _derive_all(self, ready: list[_Ready]) -> list[EpisodeRows | Quarantined]:
        """The episodes derived, in order: those of one parameter set (consecutive) in one
        batched rollout when ``batch`` > 1, else one at a time."""
        out: list[EpisodeRows | Quarantined] = []
        i = 0
        while i < len(ready):
            j = i + 1
            while self.batch > 1 and j < len(ready) and ready[j].params == ready[i].params:
                j += 1
            out += self._derive_group(ready[i:j])
            i = j
        return out

    def _derive_group(self, group: list[_Ready]) -> list[EpisodeRows | Quarantined]:
        """Episodes of one parameter set derived in one batch; a batch that fails is
        derived one at a time, so that a bad episode quarantines only itself."""
        if len(group) > 1:
            try:
                items = [(r.logged, r.info) for r in group]
                results = derive.derive_batch(items, group[0].params)
            except _CANNOT_DERIVE:
                pass
            else:
                return self._complete(group, results)
        return [out for r in group for out in self._complete_alone(r)]

    def _complete_alone(self, r: _Ready) -> list[EpisodeRows | Quarantined]:
        """One episode derived by itself (``derive.derive``)."""
        try:
            d = derive.derive(r.logged, r.info, r.crossing, r.params)
        except _CANNOT_DERIVE as exc:
            return [_cannot_derive(r.where, exc)]
        return self._complete([r], [d])

    def _complete(
        self, group: list[_Ready], derived: list[derive.Derived]
    ) -> list[EpisodeRows | Quarantined]:
        """The rows of derived episodes: their decisions, EEG band power (the group's at
        once, ``eeg.stage_band_powers``) and warnings; an episode whose rows fail is
        quarantined by itself."""
        done: list[_Rows | Quarantined] = []
        for r, d in zip(group, derived, strict=True):
            episode_id = r.info.episode_id
            try:
                warnings = r.warnings + _event_warnings(r.ep, d, episode_id, r.params.scenario.dt)
                decisions = [_decision_row(episode_id, dec, d.t_ref) for dec in r.decisions]
                record = self._eeg_record(r, d.t_switch, d.t_end, warnings)
            except _CANNOT_DERIVE as exc:
                done.append(_cannot_derive(r.where, exc))
            else:
                done.append(_Rows(r, d, warnings, decisions, record))
        records = [x.eeg for x in done if isinstance(x, _Rows) and x.eeg is not None]
        powers = _band_powers(records)
        out: list[EpisodeRows | Quarantined] = []
        for x in done:
            power = next(powers) if isinstance(x, _Rows) and x.eeg is not None else []
            if isinstance(x, Quarantined):
                out.append(x)
            elif isinstance(power, Exception):
                out.append(_cannot_derive(x.ready.where, power))
            else:
                x.ready.slot.extend(x.warnings)
                d, eeg_rows = x.derived, _eeg_table_rows(x.ready.info, power)
                episode_id = x.ready.info.episode_id
                out.append(
                    EpisodeRows(episode_id, d.episode, d.samples, x.decisions, eeg_rows, x.warnings)
                )
        return out

    def _eeg_record(
        self,
        r: _Ready,
        t_switch: float | None,
        t_end: float | None,
        warnings: list[str],
    ) -> eeg_mod.Record | None:
        """The episode's EEG record and stages (Baseline from the previous done or the start
        of the recording to switch-on, Interaction from spawn to end, After for
        post_end_s); None (with a warning) if there is none to use."""
        if t_end is None:
            return None
        ep, info = r.ep, r.info
        episode_id, t_spawn = info.episode_id, info.t_spawn_s
        t_after = t_end + r.params.scenario.post_end_s
        chunks = sorted((c for c in r.eeg if c.t0 < t_after), key=lambda c: c.t0)
        if not chunks:
            if "none" not in self._eeg_warned:
                self._eeg_warned.add("none")
                warnings.append(f"episode {episode_id}: no /eeg data: no EEG band power")
            return None
        use = _contiguous(chunks, t_spawn, episode_id, warnings)
        first = use[0]
        times = np.concatenate([c.t0 + np.arange(c.x.shape[1]) / c.fs for c in use])
        x = np.concatenate([c.x for c in use], axis=1)
        if not np.all(np.isfinite(x)):
            warnings.append(f"episode {episode_id}: non-finite EEG samples: no EEG band power")
            return None
        stages: dict[str, tuple[float, float]] = {}
        if t_switch is not None and t_switch > ep.baseline_start:
            stages["Baseline"] = (ep.baseline_start, t_switch)
        if t_end > t_spawn:
            stages["Interaction"] = (t_spawn, t_end)
        stages["After"] = (t_end, t_after)
        return eeg_mod.Record(times, x, first.fs, stages, list(first.channels), _LINE_HZ)


@dataclass(frozen=True)
class _Rows:
    """A derived episode's rows but its EEG band power: the episode, its derivation,
    warnings, decision rows and EEG record (None: no band power)."""

    ready: _Ready
    derived: derive.Derived
    warnings: list[str]
    decisions: list[dict[str, Any]]
    eeg: eeg_mod.Record | None


def _band_powers(records: list[eeg_mod.Record]) -> Iterator[list[dict[str, Any]] | Exception]:
    """Each record's band power rows (``eeg.stage_band_powers``, all at once), or the
    error of a record that fails (then each is computed by itself)."""
    try:
        results = eeg_mod.stage_band_powers(records)
    except _CANNOT_DERIVE:
        pass
    else:
        yield from results
        return
    for rec in records:
        try:
            yield eeg_mod.stage_band_powers([rec])[0]
        except _CANNOT_DERIVE as exc:
            yield exc


def _eeg_table_rows(info: derive.EpisodeInfo, rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The ``eeg_bandpower`` rows of an episode's band power (invalid power: null)."""
    return [
        {
            "subject_id": info.subject_id,
            "episode_id": info.episode_id,
            "algorithm": info.algorithm,
            "channel": rw["channel"],
            "band": rw["band"],
            "stage": rw["stage"],
            "power": rw["power"] if rw["valid"] else None,
            "n_segments": rw["n_segments"],
            "n_rejected": rw["n_rejected"],
            "valid": rw["valid"],
        }
        for rw in rows
    ]


def _contiguous(
    chunks: list[_Chunk], t_spawn: float, episode_id: str, warnings: list[str]
) -> list[_Chunk]:
    """The EEG chunks (sorted by start) that make one record with the first's rate and
    channels: overlapping ones are left out, a pause before spawn restarts the record, a
    gap after it is warned of."""
    first = chunks[0]
    use = [first]
    for c in chunks[1:]:
        if c.fs != first.fs or c.channels != first.channels:
            warnings.append(
                f"episode {episode_id}: EEG chunk at t={c.t0:.2f} s has another rate or "
                "channel set: left out"
            )
            continue
        if c.t0 < use[-1].t1 - 0.5 / first.fs:
            warnings.append(f"episode {episode_id}: EEG chunk at t={c.t0:.2f} s overlaps: left out")
            continue
        if c.t0 > use[-1].t1 + 1.5 / first.fs:
            if c.t0 <= t_spawn:
                # A pause before this interaction's free driving (no EEG by protocol):
                # the baseline is the contiguous record after it.
                use = [c]
                continue
            warnings.append(
                f"episode {episode_id}: EEG gap of {c.t0 - use[-1].t1:.2f} s at "
                f"t={use[-1].t1:.2f} s"
            )
        use.append(c)
    return use


class _Unusable(Exception):
    """The episode cannot be derived (the message says why)."""


def _refuse_non_finite(ep: _Episode, kind: str, data: dict[str, Any]) -> None:
    """Mark ``ep`` unusable if its ``kind`` event holds a non-finite number (the first one
    found is named)."""
    bad = _non_finite(data)
    if bad is not None and ep.refused is None:
        name, value = bad
        ep.refused = f"the {kind!r} event's field {name!r} is not finite ({value}): refused"


_group_key = operator.itemgetter(0, 1, 2)


def _episode_info(ep: _Episode, source: str) -> tuple[derive.EpisodeInfo, float]:
    """The episode's identification from its spawn event, and its speed limit (km/h)."""
    info = ep.info
    try:
        session_id = fields.text(info, "session_id")
        subject_id = fields.text(info, "subject_id")
        index = fields.index(info, "episode_index")
        algorithm = fields.algorithm(info)
        limit = fields.speed_limit(info)
    except fields.BadField as exc:
        raise _Unusable(f"the 'spawn' event's {exc}: refused") from None
    episode_id = f"{session_id}/{index:02d}"
    t_spawn = ep.events["spawn"][0]
    return (
        derive.EpisodeInfo(episode_id, session_id, subject_id, index, algorithm, source, t_spawn),
        limit,
    )


def _logged(
    ep: _Episode,
    crossing: geometry.Crossing,
    p: Params,
    limit: float,
    episode_id: str,
    warnings: list[str],
    max_gap_s: float = MAX_GAP_S,
) -> tuple[derive.Logged, list[dict[str, Any]]]:
    """The logged states on the core's step grid from spawn (on the grid when spawn is),
    and the logged decisions within it, sorted by stamp; warns of a vehicle off its path.
    Unusable when a state topic has a gap of more than ``max_gap_s`` (s) before done, or
    conflicting copies of a message (:func:`_prepare`)."""
    dt = p.scenario.dt
    t_spawn = ep.events["spawn"][0]
    t_done_logged = ep.events["done"][0]
    g = t_spawn / dt
    t0 = round(g) * dt if abs(g - round(g)) < 1e-6 else t_spawn
    hv = _prepare(ep.hv, t0 - 1.0, t_done_logged + dt, "/hv/state")
    av = _prepare(ep.av, t0 - 1.0, t_done_logged + dt, "/av/state")
    t_last = min(hv[-1, 0], av[-1, 0])
    n = math.floor((t_last - t0) / dt + 1e-6) + 1
    if n < 2:
        raise _Unusable("fewer than two steps of /hv/state and /av/state after spawn")
    t_grid = t0 + np.arange(n) * dt
    hv_g, hv_ok = derive.on_grid(hv, t0, dt, n)
    av_g, av_ok = derive.on_grid(av, t0, dt, n)
    if not (hv_ok[0] and av_ok[0]):
        raise _Unusable(
            f"no /hv/state or /av/state at spawn (t={t_spawn:.2f} s): cannot start the replay"
        )
    for arr, topic in ((hv, "/hv/state"), (av, "/av/state")):
        gap = _gap(arr[:, 0], t0, t_done_logged, max_gap_s, topic)
        if gap is not None:
            raise _Unusable(f"{gap}: not interpolated across")
    controls = _controls(ep.ctrl, t0, t_done_logged, max_gap_s, episode_id, warnings)
    hv_s, hv_lat = crossing.hv_path.project(hv_g[None, :, 0], hv_g[None, :, 1])
    av_s, av_lat = crossing.av_path.project(av_g[None, :, 0], av_g[None, :, 1])
    hv_off = bool(np.any(np.abs(hv_lat[0][hv_ok]) > OFF_PATH_M))
    av_off = bool(np.any(np.abs(av_lat[0][av_ok]) > OFF_PATH_M))
    if hv_off:
        warnings.append(f"episode {episode_id}: the HV left its path (> {OFF_PATH_M} m)")
    if av_off:
        warnings.append(f"episode {episode_id}: the AV left its path (> {OFF_PATH_M} m)")
    decisions = _unique_decisions(
        sorted(
            (d for d in ep.dec if t0 - dt / 2 <= d["stamp"] <= t_grid[-1] + dt / 2),
            key=lambda d: float(d["stamp"]),
        )
    )
    marks: dict[int, int] = {}
    for d in decisions:
        code = _DECISION_CODES.get(str(d.get("decision", "")))
        if code is not None:
            marks[round((float(d["stamp"]) - t0) / dt)] = code
    logged = derive.Logged(
        t0,
        limit,
        av=Trajectory(av_s, av_g[None, :, 2], av_g[None, :, 3], av_ok[None, :]),
        hv=Trajectory(hv_s, hv_g[None, :, 2], hv_g[None, :, 3], hv_ok[None, :]),
        av_xy=av_g[:, :2],
        hv_xy=hv_g[:, :2],
        controls=controls,
        decisions=marks,
        av_off_path=av_off,
        hv_off_path=hv_off,
        controls_max_gap_s=max_gap_s,
    )
    return logged, decisions


def _event_warnings(ep: _Episode, d: derive.Derived, episode_id: str, dt: float) -> list[str]:
    """Where the core's switch-on and end differ from the logged events by more than a step,
    or the log ends before the interaction does."""
    warnings: list[str] = []
    for kind, core_t in (("switch_on", d.t_switch), ("end", d.t_end)):
        logged = ep.events.get(kind)
        if core_t is None:
            warnings.append(f"episode {episode_id}: the core finds no {kind!r}")
        elif logged is not None and abs(logged[0] - core_t) > dt * (1 + 1e-6):
            warnings.append(
                f"episode {episode_id}: logged {kind!r} at {logged[0]:.3f} s, the core "
                f"finds {core_t:.3f} s ({abs(logged[0] - core_t):.3f} s apart)"
            )
    if bool(d.rollout.log_exhausted[0]) and not bool(d.rollout.ended[0]):
        warnings.append(f"episode {episode_id}: the log ends before the interaction ends")
    return warnings


def _prepare(rows: list[tuple[float, ...]], t_min: float, t_max: float, topic: str) -> np.ndarray:
    """Rows in [t_min, t_max], sorted by stamp, one per stamp (:func:`_unique_stamps`)."""
    arr = np.asarray([r for r in rows if t_min <= r[0] <= t_max], dtype=np.float64)
    if arr.shape[0] < 2:
        raise _Unusable(f"fewer than two {topic} messages in the episode")
    return _unique_stamps(arr[np.argsort(arr[:, 0], kind="stable")], topic)


def _unique_stamps(arr: np.ndarray, topic: str) -> np.ndarray:
    """Rows ``(t, ...)`` sorted by stamp, one per stamp: identical copies of a row are
    dropped; copies with other values make the episode unusable (no copy is more right)."""
    same = np.diff(arr[:, 0]) == 0
    if same.any():
        differ = same & np.any(arr[1:, 1:] != arr[:-1, 1:], axis=1)
        if differ.any():
            i = int(np.argmax(differ))
            raise _Unusable(
                f"conflicting {topic} messages at t={arr[i, 0]:.3f} s: one stamp, different values"
            )
    return np.asarray(arr[np.append(~same, True)])


def _unique_decisions(decisions: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Decisions sorted by stamp, identical copies dropped; unusable if two differ."""
    out: list[dict[str, Any]] = []
    for d in decisions:
        if out and float(out[-1]["stamp"]) == float(d["stamp"]):
            if out[-1] != d:
                raise _Unusable(
                    f"conflicting /av/decision messages at t={float(d['stamp']):.3f} s: one "
                    "stamp, different values"
                )
            continue
        out.append(d)
    return out


def _gap(t: np.ndarray, t0: float, t1: float, max_gap_s: float, topic: str) -> str | None:
    """Where the sorted stamps ``t`` leave more than ``max_gap_s`` (s) of [t0, t1] without a
    sample (between two samples, or from the last one to ``t1``); None if nowhere."""
    d = np.diff(t)
    wide = (d > max_gap_s) & (t[1:] > t0) & (t[:-1] < t1)
    if wide.any():
        i = int(np.argmax(wide))
        return f"a gap of {d[i]:.2f} s in {topic} after t={t[i]:.2f} s (more than {max_gap_s:g} s)"
    if t1 - t[-1] > max_gap_s:
        return (
            f"{topic} ends at t={t[-1]:.2f} s, {t1 - t[-1]:.2f} s before the 'done' marker "
            f"(more than {max_gap_s:g} s)"
        )
    return None


def _controls(
    rows: list[tuple[float, ...]],
    t0: float,
    t1: float,
    max_gap_s: float,
    episode_id: str,
    warnings: list[str],
) -> list[tuple[float, ...]]:
    """The HV's controls, one row per stamp (:func:`_unique_stamps`); warns of a gap of
    more than ``max_gap_s`` between ``t0`` and ``t1`` (its steps get no controls)."""
    if not rows:
        return []
    arr = np.asarray(rows, dtype=np.float64)
    arr = _unique_stamps(arr[np.argsort(arr[:, 0], kind="stable")], "/hv/controls")
    if arr.shape[0] > 1:
        t = arr[:, 0]
        d = np.diff(t)
        wide = (d > max_gap_s) & (t[1:] > t0) & (t[:-1] < t1)
        if wide.any():
            i = int(np.argmax(wide))
            warnings.append(
                f"episode {episode_id}: a gap of {d[i]:.2f} s in /hv/controls after "
                f"t={t[i]:.2f} s: no controls there"
            )
    return [tuple(float(v) for v in r) for r in arr]


def _float_or_none(v: Any) -> float | None:
    if isinstance(v, bool) or not isinstance(v, int | float):
        return None
    return float(v)


def _decision_row(episode_id: str, d: dict[str, Any], t_ref: float) -> dict[str, Any]:
    row: dict[str, Any] = {
        "episode_id": episode_id,
        "t_s": float(d["stamp"]) - t_ref,
        "decision": str(d.get("decision", "")),
        "accel_cmd": _float_or_none(d.get("accel_cmd")),
        "visibility": _float_or_none(d.get("visibility")),
        "rule": str(d.get("rule", "") or ""),
    }
    for who in ("av", "hv"):
        u = d.get(f"u_{who}")
        ok = isinstance(u, list) and len(u) == 4
        for i, cell in enumerate(("yy", "yn", "ny", "nn")):
            row[f"u_{who}_{cell}"] = _float_or_none(u[i]) if ok and u is not None else None
    return row
