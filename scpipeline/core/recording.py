"""What a rollout keeps of each step (docs/model.md sections 7.3 and 9).

Every recorded step becomes one :class:`~scpipeline.core.types.Row`: the state at that
step and the command applied there (the recorded columns are declared in
:mod:`scpipeline.core.types`, with where each is read). :func:`record` passes it on to
what the rollout keeps:

- the per-step records, (B, T) arrays (:class:`Recorder`, ``Options(record=True)``),
  with the decision records (utilities, rule, F on decision steps) if asked for;
- the online reductions of the outcome metrics (:class:`~scpipeline.core.reductions.Online`,
  ``Options(record=False)``);
- the largest deviation of the AV from a reference trajectory (``av_reference``), and the
  squared speed error of the truck from one (``hv_reference``).

The last two are per episode and live in the rollout's state, so that they follow the
episodes when finished ones are dropped.
"""

from __future__ import annotations

from typing import Any, Final

import numpy as np

from scpipeline.core import protocol, types
from scpipeline.core.protocol import Command, Config, State

__all__ = ["Recorder", "final_row", "record", "step_row"]

#: Where each recorded column is read at a step: ``(name, from the command?, attribute)``.
_SOURCES: Final = tuple(
    (name, col.of == "command", col.attr) for name, col in types.STEP_COLUMNS.items()
)


def _columns(state: State, command: Command) -> dict[str, Any]:
    """What every row takes from the state and the command in force: the recorded columns
    (:data:`types.STEP_COLUMNS`) and what the reductions read besides."""
    cols = {name: getattr(command if cmd else state, attr) for name, cmd, attr in _SOURCES}
    cols.update(
        av_dist=state.av_dist, hv_dist=state.hv_dist, k_switch=state.k_switch, k_end=state.k_end
    )
    return cols


def step_row(state: State, command: Command, k: int, config: Config) -> types.Row:
    """Step ``k``: the state at ``k`` (after :func:`protocol.decide`) and its command."""
    cols = _columns(state, command)
    cols.update(
        valid=command.live | (state.k_done == k),
        arrival_gap=command.arrival_gap,
        visibility=command.visibility,
        decisions=_decision_columns(command, state.n) if config.record_decisions else None,
    )
    return types.Row.of(cols)


def final_row(state: State, command: Command, j: int) -> types.Row:
    """The last step ``j`` once every episode is done: the final state, with the command
    of the step before (nothing is decided there)."""
    cols = _columns(state, command)
    cols.update(valid=state.k_done == j, arrival_gap=None, visibility=None, decisions=None)
    return types.Row.of(cols)


def _decision_columns(command: Command, n: int) -> dict[str, np.ndarray]:
    """The decision records of one step (B,) (:data:`types.DECISION_COLUMNS`): decision
    step, the deciders' utilities (B, 4), RSS rule and F of the episodes decided (nan, -1
    elsewhere)."""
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


def record(
    state: State, row: types.Row, j: int, recorder: Recorder | None, config: Config
) -> State:
    """Keep step ``j``: in the per-step records (if any), the online reductions and the
    deviation from the reference (if the state has them). Returns the state with the new
    deviation (the online reductions accumulate in place)."""
    if recorder is not None:
        recorder.add(row)
    if state.online is not None:
        state.online.update(row, state.crossing, config.params)
    if state.hv_error is not None:
        assert config.hv_reference is not None
        _speed_error(state.hv_error, config.hv_reference, j, row.hv_v, row.valid, state.rows)
    if state.deviation is not None:
        assert config.av_reference is not None
        dev = _deviation(state.deviation, config.av_reference, j, row.av_s, row.valid, state.rows)
        return state.evolve(deviation=dev)
    return state


def _speed_error(
    err: np.ndarray,
    ref: types.Trajectory,
    k: int,
    hv_v: np.ndarray,
    valid: np.ndarray,
    rows: np.ndarray | None,
) -> None:
    """``err`` (B, 2) updated in place with step ``k``: the squared difference of ``hv_v``
    from ``ref.v`` and one more step where both are valid (``rows`` as for
    :func:`_deviation`)."""
    if k >= ref.v.shape[1]:
        return
    both = valid & protocol.column(ref.valid, k, rows)
    diff = np.where(both, hv_v - protocol.column(ref.v, k, rows), 0.0)
    err[:, 0] += diff * diff
    err[:, 1] += both


def _deviation(
    dev: np.ndarray,
    ref: types.Trajectory,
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


class Recorder:
    """The per-step records of a rollout (:data:`types.STEP_COLUMNS`, and
    :data:`types.DECISION_COLUMNS` with ``decisions``), assembled into C-contiguous
    (B, T, ...) arrays.

    Steps are staged row-wise in a small (stage, B, ...) buffer and written ``stage`` columns
    at a time into preallocated (B, block, ...) arrays: writing single columns of a (B, T)
    array touches one cache line per episode per step. Blocks of columns bound the memory
    when ``max_steps`` is large but the episodes finish early.
    """

    STAGE = 64

    def __init__(self, n: int, max_steps: int, decisions: bool = False) -> None:
        self.n = n
        self.steps = types.STEP_COLUMNS
        self.decisions = types.DECISION_COLUMNS if decisions else {}
        self.fields = {**self.steps, **self.decisions}
        self.block = max_steps if max_steps <= 1024 else 256
        self.count = 0
        self.stage: dict[str, np.ndarray] = {
            key: np.empty((self.STAGE, n, *col.shape), dtype=col.dtype)
            for key, col in self.fields.items()
        }
        self.blocks: dict[str, list[np.ndarray]] = {k: [] for k in self.fields}

    def add(self, row: types.Row) -> None:
        """Stage the next step (the decision records of a step without get their absent
        value)."""
        r = self.count % self.STAGE
        for key in self.steps:
            self.stage[key][r] = getattr(row, key)
        for key, col in self.decisions.items():
            self.stage[key][r] = col.absent if row.decisions is None else row.decisions[key]
        self.count += 1
        if r == self.STAGE - 1:
            self._flush()

    def _flush(self) -> None:
        """Write the staged steps since the last flush into the column blocks."""
        hi = self.count
        lo = hi - ((hi - 1) % self.STAGE + 1)
        while lo < hi:
            if lo % self.block == 0 and len(self.blocks["av_s"]) * self.block <= lo:
                for key, col in self.fields.items():
                    shape = (self.n, self.block, *col.shape)
                    self.blocks[key].append(np.empty(shape, dtype=col.dtype))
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
