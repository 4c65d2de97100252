"""The per-episode containers of a rollout: what it starts from, what it is given to follow,
what it keeps of each step and what it returns.

Every container here is a frozen dataclass of values with one entry per episode along axis
0, so that :mod:`scpipeline.core.batch` takes and concatenates episodes of any of them.

The per-step columns a rollout records are declared once, as the fields of
:class:`StepColumns` (with their dtype, the value of a step without one, and where a step's
value comes from, :class:`Column`): :class:`Row` (one step, arrays (B,)) and
:class:`Rollout` (every step, arrays (B, T)) both have them, and the recorder keeps
them (:mod:`scpipeline.core.recording`), so recording a new quantity is one field here.
The decision records (``dec_*`` of :class:`Rollout`) are declared the same way.

Who drives: the AV decides with an algorithm (:class:`Decide`) or follows a given
trajectory (:class:`FollowLog`); the truck follows its log (:class:`LogTruck`), is the
reactive truck-driver model (:class:`ReactiveTruck`) or keeps its speed
(:class:`ConstantTruck`). Each carries what it needs and nothing else; :class:`Options`
says what a rollout keeps and how it runs.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Final, Literal

import numpy as np

from scpipeline.contract import vocabulary
from scpipeline.contract.vocabulary import DEC_NONE
from scpipeline.core import batch
from scpipeline.core import driver as drv
from scpipeline.core.params import DriverParams, Params

__all__ = [
    "DECISION_COLUMNS",
    "STEP_COLUMNS",
    "AVPolicy",
    "Column",
    "ConstantTruck",
    "Decide",
    "DecideEach",
    "Facts",
    "FollowLog",
    "LogTruck",
    "Motion",
    "Options",
    "ReactiveTruck",
    "Readings",
    "Rollout",
    "Row",
    "Start",
    "StepColumns",
    "Trajectory",
    "TruckSource",
    "kmh",
]


def kmh(v_kmh: np.ndarray | float) -> np.ndarray:
    """km/h to m/s (speed limits are given in km/h, the core's speeds are m/s)."""
    return np.asarray(v_kmh, dtype=float) / 3.6


@dataclass(frozen=True)
class Motion:
    """The two vehicles' arc lengths (m), speeds (m/s) and accelerations (m/s^2), (B,)."""

    av_s: np.ndarray
    av_v: np.ndarray
    av_a: np.ndarray
    hv_s: np.ndarray
    hv_v: np.ndarray
    hv_a: np.ndarray


@dataclass(frozen=True)
class Start(Motion):
    """Initial state per episode (B,): the vehicles' :class:`Motion`, the speed limit (km/h)
    and ``switched_on``: the decider is already on at the start (a replay from switch-on).
    """

    speed_limit_kmh: np.ndarray
    switched_on: np.ndarray

    @property
    def n(self) -> int:
        return int(self.av_s.shape[0])


@dataclass(frozen=True)
class Trajectory:
    """A given trajectory (B, T) at the rollout's step: arc length, speed, acceleration and
    a validity mask (False beyond the end of the log). The rollout reads one column per
    step: column-major (Fortran-order) arrays read fastest."""

    s: np.ndarray
    v: np.ndarray
    a: np.ndarray
    valid: np.ndarray

    def take(self, idx: np.ndarray | slice) -> Trajectory:
        """The trajectories of the episodes ``idx`` (rows)."""
        return batch.take(self, idx)


@dataclass(frozen=True)
class Decide:
    """The AV decides with one of the study's algorithms (``vocabulary.ALGORITHMS``:
    :mod:`scpipeline.core.deciders`)."""

    algorithm: str = field(metadata=batch.SHARED)

    def __post_init__(self) -> None:
        if self.algorithm not in vocabulary.ALGORITHMS:
            raise ValueError(
                f"unknown algorithm {self.algorithm!r} (expected one of {vocabulary.ALGORITHMS})"
            )


@dataclass(frozen=True)
class DecideEach:
    """The AV of each episode decides with its own algorithm (``algorithms`` (B,), each one
    of ``vocabulary.ALGORITHMS``): the episodes of several algorithms in one rollout, which
    then pay a step's fixed cost once (a study's algorithms together). Each episode's
    results are those it has under ``Decide(its algorithm)``. A rollout of it keeps no
    decision records."""

    algorithms: np.ndarray

    def __post_init__(self) -> None:
        unknown = set(np.unique(self.algorithms).tolist()) - set(vocabulary.ALGORITHMS)
        if unknown:
            raise ValueError(
                f"unknown algorithms {sorted(unknown)} (expected {vocabulary.ALGORITHMS})"
            )

    @property
    def present(self) -> tuple[str, ...]:
        """The algorithms of the episodes, in ``vocabulary.ALGORITHMS`` order."""
        here = set(np.unique(self.algorithms).tolist())
        return tuple(a for a in vocabulary.ALGORITHMS if a in here)

    def take(self, idx: np.ndarray | slice) -> DecideEach:
        """The AVs of the episodes ``idx``."""
        return batch.take(self, idx)


@dataclass(frozen=True)
class FollowLog:
    """The AV follows a given trajectory, indexed from the rollout's step 0 (a logged
    episode replayed as it was): no decider runs."""

    trajectory: Trajectory


#: What drives the AV.
AVPolicy = Decide | DecideEach | FollowLog


@dataclass(frozen=True)
class LogTruck:
    """The truck follows a given trajectory, indexed from the rollout's step 0, whatever
    the AV does (open loop)."""

    trajectory: Trajectory


@dataclass(frozen=True)
class ReactiveTruck:
    """The reactive truck-driver model (docs/model.md section 8) with per-episode traits and
    integer seeds (B,); defaults (None): mid-range traits with ``v_des`` the start speed,
    seeds ``0..B-1`` (:meth:`filled`).

    ``follow``, ``follow_steps``: the truck of episode ``i`` is where ``follow`` (indexed
    from the rollout's step 0, like a :class:`LogTruck`'s) puts it up to and including step
    ``follow_steps[i]`` (B,), while the driver perceives and decides from step 0 (its
    acceleration unused); from then on the driver drives. A replay from spawn so keeps the
    logged truck until switch-on and hands over a driver whose awareness and decision were
    simulated (docs/model.md section 8.2). ``follow`` None: the driver drives from step 0
    (``follow_steps`` is read only with a ``follow``)."""

    traits: drv.DriverTraits | None = None
    seeds: np.ndarray | None = None
    follow: Trajectory | None = None
    follow_steps: np.ndarray | None = None

    def filled(self, start: Start, driver: DriverParams) -> ReactiveTruck:
        """This truck with its defaults filled in for the episodes of ``start``."""
        if self.traits is not None and self.seeds is not None:
            return self
        traits = self.traits if self.traits is not None else drv.default_traits(start.hv_v, driver)
        seeds = np.arange(start.n) if self.seeds is None else np.asarray(self.seeds)
        return dataclasses.replace(self, traits=traits, seeds=seeds)


@dataclass(frozen=True)
class ConstantTruck:
    """The truck keeps its start speed."""


#: What drives the truck.
TruckSource = LogTruck | ReactiveTruck | ConstantTruck


@dataclass(frozen=True)
class Readings:
    """The readings of the paper each episode takes (B,), where the episodes of one rollout
    take different ones (a population fit runs its design points in one batch): True where
    the episode takes the non-default value of ``aeb.trigger`` (``at_end``, docs/model.md
    section 7.2), ``rss.response`` (``per_step``, 6.4), ``rss.priority_rule``
    (``first_arrival``) and ``rss.not_to_go`` (``stop_and_wait``, 6.5). Without it a
    rollout takes the parameters' readings for every episode (:meth:`of`)."""

    aeb_at_end: np.ndarray
    rss_per_step: np.ndarray
    rss_first_arrival: np.ndarray
    rss_stop_and_wait: np.ndarray

    @staticmethod
    def of(params: Params, n: int) -> Readings:
        """The readings of ``params`` for ``n`` episodes."""

        def flag(on: bool) -> np.ndarray:
            return np.full(n, on, dtype=bool)

        return Readings(
            aeb_at_end=flag(params.aeb.trigger == "at_end"),
            rss_per_step=flag(params.rss.response == "per_step"),
            rss_first_arrival=flag(params.rss.priority_rule == "first_arrival"),
            rss_stop_and_wait=flag(params.rss.not_to_go == "stop_and_wait"),
        )

    def take(self, idx: np.ndarray | slice) -> Readings:
        """The readings of the episodes ``idx``."""
        return batch.take(self, idx)


@dataclass(frozen=True)
class Options:
    """What a rollout keeps and how it runs (:func:`scpipeline.core.rollout.rollout`).

    ``record``: the per-step records (False: outcomes only, the reductions accumulated
    online); ``record_decisions``: the decision records too (needs ``record``);
    ``max_steps``: a cap on the steps (default: ``scenario.max_duration_s``);
    ``av_reference``: a trajectory to compare the AV with (``Rollout.av_deviation_m``);
    ``hv_reference``: a trajectory to compare the truck's speed with
    (``Rollout.hv_speed_sse``, ``Rollout.hv_speed_steps``);
    ``compact`` and ``timeline``: the two speed-ups of outcomes-only rollouts, which
    change no result.
    """

    record: bool = True
    record_decisions: bool = False
    max_steps: int | None = None
    compact: bool = True
    timeline: bool = True
    av_reference: Trajectory | None = None
    hv_reference: Trajectory | None = None

    def __post_init__(self) -> None:
        if self.record_decisions and not self.record:
            raise ValueError("record_decisions needs record=True")


@dataclass(frozen=True)
class Column:
    """How a recorded column is kept: the dtype, the shape of one episode's value at one
    step, the value of a step that has none, and where a step's value is read (``of``):
    the attribute ``attr`` of the rollout's state or of the step's command
    (:mod:`scpipeline.core.protocol`), or the decision record of the step."""

    dtype: type
    absent: object
    of: Literal["state", "command", "decision"]
    attr: str = ""
    shape: tuple[int, ...] = ()


def _recorded(
    dtype: type,
    absent: object,
    of: Literal["state", "command", "decision"],
    attr: str = "",
    shape: tuple[int, ...] = (),
) -> dict[str, Any]:
    """The metadata of a recorded field."""
    return {"column": Column(dtype, absent, of, attr, shape)}


def _columns(cls: type, of: tuple[str, ...]) -> Mapping[str, Column]:
    """The recorded fields of ``cls`` whose values come from ``of``, by name."""
    out = {}
    for f in dataclasses.fields(cls):
        col = f.metadata.get("column")
        if col is not None and col.of in of:
            out[f.name] = col
    return out


@dataclass(frozen=True, kw_only=True)
class StepColumns:
    """The columns a rollout records at every step (docs/model.md section 7.3): the state of
    the vehicles, the AV command applied (m/s^2), the decision code shown (``DEC_*``) and
    whether AEB is engaged. (B,) in a :class:`Row`, (B, T) in a :class:`Rollout`."""

    av_s: np.ndarray = field(metadata=_recorded(np.float64, np.nan, "state", "av_s"))
    av_v: np.ndarray = field(metadata=_recorded(np.float64, np.nan, "state", "av_v"))
    av_a: np.ndarray = field(metadata=_recorded(np.float64, np.nan, "state", "av_a"))
    av_cmd: np.ndarray = field(metadata=_recorded(np.float64, np.nan, "command", "applied"))
    hv_s: np.ndarray = field(metadata=_recorded(np.float64, np.nan, "state", "hv_s"))
    hv_v: np.ndarray = field(metadata=_recorded(np.float64, np.nan, "state", "hv_v"))
    hv_a: np.ndarray = field(metadata=_recorded(np.float64, np.nan, "state", "hv_a"))
    decision: np.ndarray = field(metadata=_recorded(np.int8, DEC_NONE, "command", "shown"))
    aeb: np.ndarray = field(metadata=_recorded(np.bool_, False, "state", "aeb_on"))


@dataclass(frozen=True, kw_only=True)
class Row(StepColumns):
    """One recorded step ``j`` of every working episode (B,).

    The recorded columns (:class:`StepColumns`), and for the reductions: the distances to
    the entry (m), whether step ``j`` belongs to the episode (``valid``), the steps of
    switch-on and end as of ``j`` (-1: not yet), and, when the step computed them, the
    AEB's arrival-time gap (s) and ``(F, theta, in_blind_zone)``. ``decisions``: the
    decision records of the step (:data:`DECISION_COLUMNS`; None: nothing decided at ``j``).
    """

    av_dist: np.ndarray
    hv_dist: np.ndarray
    valid: np.ndarray
    k_switch: np.ndarray
    k_end: np.ndarray
    arrival_gap: np.ndarray | None = None
    visibility: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
    decisions: Mapping[str, np.ndarray] | None = None

    @staticmethod
    def of(values: Mapping[str, Any]) -> Row:
        """The row of ``values`` (every field by name), without the per-field checks of a
        frozen dataclass's constructor, which cost more than a step's arithmetic on small
        batches (a rollout makes a row every step)."""
        assert values.keys() == _ROW_FIELDS, set(values) ^ _ROW_FIELDS
        row = object.__new__(Row)
        row.__dict__.update(values)
        return row


_ROW_FIELDS = frozenset(f.name for f in dataclasses.fields(Row))


@dataclass(frozen=True)
class Facts:
    """Per-episode reductions (B,) of one rollout batch (docs/model.md section 9).

    Empty reductions keep their identity element: ``inf`` for minima, ``-inf`` for maxima
    (0 for the jerk, which is non-negative), ``nan`` for event times that never happen.
    """

    #: HV speed, AV arc length and AV speed at switch-on (at step 0 if never switched on).
    init_hv_v: np.ndarray
    init_av_s: np.ndarray
    init_av_v: np.ndarray
    #: AV/HV arc length and speed at the end (at step 0 if the interaction never ended).
    end_av_s: np.ndarray
    end_av_v: np.ndarray
    end_hv_s: np.ndarray
    end_hv_v: np.ndarray
    #: First valid time the front bumper reached the entry / the rear cleared the area, s.
    t_enter_av: np.ndarray
    t_enter_hv: np.ndarray
    t_clear_av: np.ndarray
    t_clear_hv: np.ndarray
    #: AEB on at a valid step.
    aeb_any: np.ndarray
    #: Largest HV speed from the start to the end (valid steps), m/s.
    hv_v_max_until_end: np.ndarray
    #: Minimum time advantage over the interaction steps with both vehicles outside.
    min_ta: np.ndarray
    min_ta_any: np.ndarray
    #: Footprints overlapped at a valid step.
    collision: np.ndarray
    #: Interaction steps, those with the AV in the blind zone, and F over them.
    inter_steps: np.ndarray
    hidden_steps: np.ndarray
    f_min: np.ndarray
    f_sum: np.ndarray
    #: Changes between go and yield in the interaction (AEB and no-decision steps skipped).
    switches: np.ndarray
    #: Largest deceleration (-a) of the AV and HV over the interaction steps, m/s^2.
    av_neg_a_max: np.ndarray
    hv_neg_a_max: np.ndarray
    #: Largest |jerk| over consecutive interaction steps (0 if none), m/s^3.
    jerk_max: np.ndarray
    jerk_any: np.ndarray


@dataclass(frozen=True, kw_only=True)
class Rollout(StepColumns):
    """Per-step arrays (B, T) and per-episode markers (B,) of one batched rollout.

    The recorded columns (:class:`StepColumns`). ``valid[b, k]``: step ``k`` belongs to
    episode ``b`` (up to and including the step at which it is done).
    ``k_switch``/``k_end``/``k_done``: step indices (-1 if never). ``ended``: the
    interaction ended (either vehicle reached the conflict area). ``hv_t_aware``: when the
    reactive driver noticed the AV (nan if never / not reactive). Decision arrays ``dec_*``
    are filled on decision steps only (``dec_step``; (B, 0) and None without the decision
    records).

    A rollout run with ``record=False`` holds no per-step arrays (they have 0 columns);
    ``facts`` then holds the per-episode reductions the metrics need, accumulated online.
    """

    dt: float = field(metadata=batch.SHARED)
    valid: np.ndarray
    k_switch: np.ndarray
    k_end: np.ndarray
    k_done: np.ndarray
    ended: np.ndarray
    log_exhausted: np.ndarray
    hv_t_aware: np.ndarray
    #: The decision records: decision step, the game's utilities (B, T, 4) in the order
    #: (Y,Y), (Y,N), (N,Y), (N,N), the RSS rule code and F seen by the decider.
    dec_step: np.ndarray = field(metadata=_recorded(np.bool_, False, "decision"))
    dec_u_av: np.ndarray | None = field(
        default=None, metadata=_recorded(np.float64, np.nan, "decision", shape=(4,))
    )
    dec_u_hv: np.ndarray | None = field(
        default=None, metadata=_recorded(np.float64, np.nan, "decision", shape=(4,))
    )
    dec_rule: np.ndarray | None = field(default=None, metadata=_recorded(np.int64, -1, "decision"))
    dec_f: np.ndarray | None = field(
        default=None, metadata=_recorded(np.float64, np.nan, "decision")
    )
    facts: Facts | None = None
    av_deviation_m: np.ndarray | None = None
    #: With ``Options.hv_reference``: the sum of (HV speed - reference speed)^2 over the
    #: steps valid in both ((m/s)^2) and the number of those steps; None otherwise.
    hv_speed_sse: np.ndarray | None = None
    hv_speed_steps: np.ndarray | None = None

    @property
    def n_steps(self) -> int:
        """Recorded steps (0 for ``record=False``)."""
        return int(self.av_s.shape[1])

    @property
    def t(self) -> np.ndarray:
        return np.arange(self.n_steps) * self.dt


#: The columns recorded at every step (:class:`StepColumns`), by name.
STEP_COLUMNS: Final[Mapping[str, Column]] = _columns(StepColumns, ("state", "command"))
#: The decision records (``Rollout.dec_*``), by name: absent at a step where nothing decided.
DECISION_COLUMNS: Final[Mapping[str, Column]] = _columns(Rollout, ("decision",))
