"""What a rollout keeps of each step (docs/model.md sections 7.3 and 9).

Every recorded step becomes one :class:`Row`: the state at that step and the command
applied there. :func:`record` passes it on to what the rollout keeps:

- the per-step records, (B, T) arrays (:class:`Recorder`, ``rollout(record=True)``),
  with the decision records (utilities, rule, F on decision steps) if asked for;
- the online reductions of the outcome metrics (:class:`~scpipeline.core.reductions.Online`,
  ``rollout(record=False)``);
- the largest deviation of the AV from a reference trajectory (``av_reference``).

The last two are per episode and live in the rollout's state, so that they follow the
episodes when finished ones are dropped.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import TYPE_CHECKING, Any, Final, NamedTuple

import numpy as np

from scpipeline.contract.vocabulary import DEC_NONE
from scpipeline.core import protocol

if TYPE_CHECKING:
    from scpipeline.core.protocol import Command, Config, State
    from scpipeline.core.rollout import Trajectory

__all__ = ["DECISION_FIELDS", "STEP_FIELDS", "Recorder", "Row", "final_row", "record", "step_row"]


class Row(NamedTuple):
    """One recorded step ``j`` of every working episode (B,).

    The records (named as the fields of :class:`~scpipeline.core.rollout.Rollout`): the
    state at ``j``, the AV command applied there (``av_cmd``), the decision shown and AEB.
    For the reductions: the distances to the entry, whether step ``j`` belongs to the
    episode (``valid``), the steps of switch-on and end as of ``j`` (-1: not yet), and,
    when the step computed them, the AEB's arrival-time gap and ``(F, theta,
    in_blind_zone)``. The decision records (None: nothing decided at ``j``).
    """

    av_s: np.ndarray
    av_v: np.ndarray
    av_a: np.ndarray
    av_cmd: np.ndarray
    hv_s: np.ndarray
    hv_v: np.ndarray
    hv_a: np.ndarray
    decision: np.ndarray
    aeb: np.ndarray
    av_dist: np.ndarray
    hv_dist: np.ndarray
    valid: np.ndarray
    k_switch: np.ndarray
    k_end: np.ndarray
    arrival_gap: np.ndarray | None = None
    visibility: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
    dec_step: np.ndarray | None = None
    dec_u_av: np.ndarray | None = None
    dec_u_hv: np.ndarray | None = None
    dec_rule: np.ndarray | None = None
    dec_f: np.ndarray | None = None


def _state_columns(state: State, command: Command) -> dict[str, Any]:
    """The columns every row takes from the state and the command in force."""
    return {
        "av_s": state.av_s,
        "av_v": state.av_v,
        "av_a": state.av_a,
        "av_cmd": command.applied,
        "hv_s": state.hv_s,
        "hv_v": state.hv_v,
        "hv_a": state.hv_a,
        "decision": command.shown,
        "aeb": state.aeb_on,
        "av_dist": state.av_dist,
        "hv_dist": state.hv_dist,
        "k_switch": state.k_switch,
        "k_end": state.k_end,
    }


def step_row(state: State, command: Command, k: int, config: Config) -> Row:
    """Step ``k``: the state at ``k`` (after :func:`protocol.decide`) and its command."""
    return Row(
        **_state_columns(state, command),
        valid=command.live | (state.k_done == k),
        arrival_gap=command.arrival_gap,
        visibility=command.visibility,
        **(_decision_columns(command, state.n) if config.record_decisions else {}),
    )


def final_row(state: State, command: Command, j: int) -> Row:
    """The last step ``j`` once every episode is done: the final state, with the command
    of the step before (nothing is decided there)."""
    return Row(**_state_columns(state, command), valid=state.k_done == j)


def _decision_columns(command: Command, n: int) -> dict[str, np.ndarray]:
    """The decision records of one step (B,): decision step, the deciders' utilities (B, 4),
    RSS rule and F of the episodes decided (nan, -1 elsewhere)."""
    u_av = np.full((n, 4), np.nan)
    u_hv = np.full((n, 4), np.nan)
    rule = np.full(n, -1)
    f = np.full(n, np.nan)
    idx, decision = command.deciding, command.decision
    if idx.size and decision is not None:
        if decision.u_av is not None and decision.u_hv is not None:
            u_av[idx] = decision.u_av
            u_hv[idx] = decision.u_hv
        rule[idx] = decision.rule
        f[idx] = command.f_decided
    return {
        "dec_step": command.dec_now,
        "dec_u_av": u_av,
        "dec_u_hv": u_hv,
        "dec_rule": rule,
        "dec_f": f,
    }


def record(state: State, row: Row, j: int, recorder: Recorder | None, config: Config) -> State:
    """Keep step ``j``: in the per-step records (if any), the online reductions and the
    deviation from the reference (if the state has them). Returns the state with the new
    deviation (the online reductions accumulate in place)."""
    if recorder is not None:
        recorder.add(row)
    if state.online is not None:
        state.online.update(row, state.crossing, config.params)
    if state.deviation is not None:
        assert config.av_reference is not None
        dev = _deviation(state.deviation, config.av_reference, j, row.av_s, row.valid, state.rows)
        return state.evolve(deviation=dev)
    return state


def _deviation(
    dev: np.ndarray,
    ref: Trajectory,
    k: int,
    av_s: np.ndarray,
    valid: np.ndarray,
    rows: np.ndarray | None,
) -> np.ndarray:
    """``dev`` updated with step ``k``: the largest |av_s - ref.s| where both are valid
    (``rows``: the reference's rows of the working episodes, None for all)."""
    if k >= ref.s.shape[1]:
        return dev
    both = valid & protocol.column(ref.valid, k, rows)
    return np.maximum(dev, np.where(both, np.abs(av_s - protocol.column(ref.s, k, rows)), 0.0))


#: The per-step records: name -> (dtype, shape of one episode's value, value when absent).
STEP_FIELDS: Final[Mapping[str, tuple[type, tuple[int, ...], object]]] = {
    "av_s": (np.float64, (), np.nan),
    "av_v": (np.float64, (), np.nan),
    "av_a": (np.float64, (), np.nan),
    "av_cmd": (np.float64, (), np.nan),
    "hv_s": (np.float64, (), np.nan),
    "hv_v": (np.float64, (), np.nan),
    "hv_a": (np.float64, (), np.nan),
    "decision": (np.int8, (), DEC_NONE),
    "aeb": (np.bool_, (), False),
}
#: The decision records, likewise (absent at a step: nothing decided).
DECISION_FIELDS: Final[Mapping[str, tuple[type, tuple[int, ...], object]]] = {
    "dec_step": (np.bool_, (), False),
    "dec_u_av": (np.float64, (4,), np.nan),
    "dec_u_hv": (np.float64, (4,), np.nan),
    "dec_rule": (np.int64, (), -1),
    "dec_f": (np.float64, (), np.nan),
}


class Recorder:
    """The per-step records of a rollout (:data:`STEP_FIELDS`, and :data:`DECISION_FIELDS`
    with ``decisions``), assembled into C-contiguous (B, T, ...) arrays.

    Steps are staged row-wise in a small (stage, B, ...) buffer and written ``stage`` columns
    at a time into preallocated (B, block, ...) arrays: writing single columns of a (B, T)
    array touches one cache line per episode per step. Blocks of columns bound the memory
    when ``max_steps`` is large but the episodes finish early.
    """

    STAGE = 64

    def __init__(self, n: int, max_steps: int, decisions: bool = False) -> None:
        self.n = n
        self.fields = {**STEP_FIELDS, **(DECISION_FIELDS if decisions else {})}
        self.block = max_steps if max_steps <= 1024 else 256
        self.count = 0
        self.stage: dict[str, np.ndarray] = {
            key: np.empty((self.STAGE, n, *shape), dtype=dtype)
            for key, (dtype, shape, _) in self.fields.items()
        }
        self.blocks: dict[str, list[np.ndarray]] = {k: [] for k in self.fields}

    def add(self, row: Row) -> None:
        """Stage the next step (its fields absent from ``row`` get their absent value)."""
        r = self.count % self.STAGE
        for key, (_, _, absent) in self.fields.items():
            x = getattr(row, key)
            self.stage[key][r] = absent if x is None else x
        self.count += 1
        if r == self.STAGE - 1:
            self._flush()

    def _flush(self) -> None:
        """Write the staged steps since the last flush into the column blocks."""
        hi = self.count
        lo = hi - ((hi - 1) % self.STAGE + 1)
        while lo < hi:
            if lo % self.block == 0 and len(self.blocks["av_s"]) * self.block <= lo:
                for key, (dtype, shape, _) in self.fields.items():
                    self.blocks[key].append(np.empty((self.n, self.block, *shape), dtype=dtype))
            end = min(hi, (lo // self.block + 1) * self.block)
            r0 = lo % self.STAGE
            c0 = lo % self.block
            for key in self.fields:
                staged = self.stage[key][r0 : r0 + end - lo]
                self.blocks[key][-1][:, c0 : c0 + end - lo] = np.swapaxes(staged, 0, 1)
            lo = end

    def result(self) -> dict[str, np.ndarray]:
        """Every record, (B, T, ...) with T the steps added."""
        if self.count % self.STAGE:
            self._flush()
        out = {}
        for key, blocks in self.blocks.items():
            a = blocks[0] if len(blocks) == 1 else np.concatenate(blocks, axis=1)
            # C-contiguous (B, T), as np.stack gives (later row reductions depend on it).
            out[key] = a if a.shape[1] == self.count else np.ascontiguousarray(a[:, : self.count])
        return out
