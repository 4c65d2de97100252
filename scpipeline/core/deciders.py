"""The AV deciders the rollout calls on decision steps (docs/model.md sections 4, 6 and 7.1).

A decider is told what the AV sees of the episodes that decide at this step
(:class:`Observation`, a sub-batch) and returns their new commands and decision codes, which
the rollout then holds until the next decision. ``sc`` and ``nosc`` are the game of
:mod:`scpipeline.core.game` with two presets, ``rss`` the RSS baseline of
:mod:`scpipeline.core.rss` (:data:`DECIDERS`); an AV that follows a log has no decider.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Final, NamedTuple, Protocol

import numpy as np

from scpipeline.contract.vocabulary import DEC_GO, DEC_YIELD
from scpipeline.core import game, rss, types
from scpipeline.core.params import Params

__all__ = [
    "DECIDERS",
    "Decider",
    "Decision",
    "GameDecider",
    "Observation",
    "RSSDecider",
    "make",
]


@dataclass(frozen=True)
class Observation(game.GameInputs):
    """What a decider sees at one decision step, for the b episodes deciding (b,): the
    situation of :class:`game.GameInputs` (distances to the conflict-area entry, m; speeds
    and speed limits, m/s; vehicle lengths and the conflict area's extent along each path,
    m; whether each vehicle has cleared the area), ``f_now``: F at the present positions
    (None where the decider does not read it, :attr:`Decider.uses_f_now`),
    ``visibility_fn``: F at other distances, and ``readings``: the readings each episode
    takes (None: the parameters').
    """

    f_now: np.ndarray | None
    visibility_fn: game.VisibilityFn
    readings: types.Readings | None = None


class Decision(NamedTuple):
    """A decider's answer for the b episodes deciding (b,): the acceleration command (m/s^2)
    and decision code (``DEC_GO``/``DEC_YIELD``); for the decision record, the utilities
    ``u_av``/``u_hv`` (b, 4) in the order (Y,Y), (Y,N), (N,Y), (N,N) (None: no game, or not
    asked for) and the RSS rule code (-1 for the game)."""

    cmd: np.ndarray
    code: np.ndarray
    u_av: np.ndarray | None
    u_hv: np.ndarray | None
    rule: np.ndarray


class Decider(Protocol):
    """An AV decision algorithm: ``init`` its memory, then ``select`` at decision steps."""

    #: Whether :meth:`select` reads ``Observation.f_now`` (else it may be None).
    uses_f_now: bool

    def init(self, n: int) -> object:
        """The memory of ``n`` episodes before their first decision (None: stateless)."""
        ...

    def select(self, memory: object, obs: Observation) -> tuple[object, Decision]:
        """The new memory and the decision of the deciding episodes."""
        ...


def _flat(u: np.ndarray) -> np.ndarray:
    """(B, 2, 2) -> (B, 4) in the order (Y,Y), (Y,N), (N,Y), (N,N)."""
    # The reverse of the row-major cell order (0,0), (0,1), (1,0), (1,1); one copy.
    return np.ascontiguousarray(u.reshape(u.shape[0], 4)[:, ::-1])


class GameDecider:
    """SC or noSC: the game of :mod:`scpipeline.core.game` with one preset (docs/model.md
    section 4)."""

    def __init__(self, algorithm: str, params: Params, record: bool = False) -> None:
        self.game, self.use_visibility = game.preset(params.game, algorithm)
        #: The utilities are returned for the decision record only.
        self.record = record
        #: The game reads F at the present positions only with visibility_at="current"
        #: (game.utilities; "predicted" evaluates F at predicted positions instead).
        self.uses_f_now = self.use_visibility and self.game.visibility_at == "current"

    def init(self, n: int) -> object:
        return None

    def settled_command(self, av_speed: np.ndarray, av_vmax: np.ndarray) -> np.ndarray:
        """The command once a vehicle has cleared the area (:func:`game.settled_command`):
        the rollout skips the game for those episodes unless it records the utilities."""
        return game.settled_command(av_speed, av_vmax, self.game)

    def select(self, memory: object, obs: Observation) -> tuple[object, Decision]:
        # The observation is the game's situation (GameInputs) and the visibility.
        res = game.decide(
            obs, self.game, self.use_visibility, obs.visibility_fn, obs.f_now, full=self.record
        )
        code = np.where(res.av_yields, DEC_YIELD, DEC_GO)
        rule = np.full(obs.av_dist.shape[0], -1)
        if res.u_av is None or res.u_hv is None:
            return memory, Decision(res.accel_cmd, code, None, None, rule)
        return memory, Decision(res.accel_cmd, code, _flat(res.u_av), _flat(res.u_hv), rule)


class RSSDecider:
    """RSS with ad-rss-lib's intersection semantics and proper response
    (docs/model.md section 6)."""

    def __init__(self, params: Params) -> None:
        self.params = params.rss
        self.uses_f_now = False  # RSS has no visibility model

    def init(self, n: int) -> object:
        return rss.initial_memory(n)

    def select(self, memory: object, obs: Observation) -> tuple[object, Decision]:
        assert isinstance(memory, rss.RSSMemory)
        r = obs.readings
        memory, check, must_brake = rss.step(
            memory,
            obs.av_dist,
            obs.av_speed,
            obs.hv_dist,
            obs.hv_speed,
            self.params,
            av_length=obs.av_length,
            hv_length=obs.hv_length,
            av_conflict_length=obs.av_conflict,
            hv_conflict_length=obs.hv_conflict,
            per_step=None if r is None else r.rss_per_step,
            first_arrival=None if r is None else r.rss_first_arrival,
            stop_and_wait=None if r is None else r.rss_stop_and_wait,
        )
        cmd = rss.decide(must_brake, obs.av_speed, obs.av_vmax, self.params)
        code = np.where(must_brake, DEC_YIELD, DEC_GO)
        return memory, Decision(cmd, code, None, None, np.asarray(check.rule_code))


#: The decider of each algorithm, from the parameters and whether it returns the utilities
#: for the decision record: the game with or without its social terms, and RSS.
DECIDERS: Final[Mapping[str, Callable[[Params, bool], Decider]]] = {
    "sc": lambda params, record: GameDecider("sc", params, record),
    "nosc": lambda params, record: GameDecider("nosc", params, record),
    "rss": lambda params, record: RSSDecider(params),
}


def make(av: types.AVPolicy, params: Params, record: bool = False) -> Decider | None:
    """The decider of the AV policy ``av`` (None: the AV follows a log); ``record``: it
    returns the utilities for the decision record."""
    if isinstance(av, types.FollowLog):
        return None
    if isinstance(av, types.DecideEach):
        raise TypeError("DecideEach has one decider per algorithm (protocol.Config.groups)")
    return DECIDERS[av.algorithm](params, record)
