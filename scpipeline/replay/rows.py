"""The rows a replay batch stores: ``replays`` (one per episode) and ``replay_samples``
(one per valid step), with the columns of the table registry (``contract.tables``)."""

from __future__ import annotations

from typing import Any

import numpy as np
import polars as pl

from scpipeline import __version__
from scpipeline.contract import tables, vocabulary
from scpipeline.core import geometry, metrics, rollout, types
from scpipeline.core.params import Params
from scpipeline.replay import closedloop, inputs

__all__ = ["replay_samples", "replays"]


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


def _invalid_reasons(
    inp: inputs.LoggedEpisodes, r: types.Rollout, crossing: geometry.Crossing
) -> np.ndarray:
    """Why each replay is not a valid counterfactual ("": it is), (B,) objects: the
    inputs' own reason first, then overlapping start states, a logged truck that runs out
    and interactions that do not end. Invalid cases are flagged, not counted as failures."""
    n = inp.n
    logged_av, logged_hv = inp.logs
    ax, ay, ac, as_ = crossing.av_path.frame(logged_av.s[:, 0].astype(float))
    hx, hy, hc, hs = crossing.hv_path.frame(logged_hv.s[:, 0].astype(float))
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
    return np.where(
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


def _extrapolated_s(inp: inputs.LoggedEpisodes, hv_mode: str, r: types.Rollout) -> np.ndarray:
    """How long each replay ran past the logged truck's last sample (on its constant-speed
    extension), s, (B,): the steps after it up to the step the replay was done; 0 against
    the reactive truck, which follows no log."""
    if hv_mode != "log":
        return np.zeros(inp.n)
    logged = inp.logged_length if inp.logged_length is not None else inp.length
    logged = logged - inp.lead  # the replay against the log runs from switch-on
    return np.maximum(r.k_done - (logged - 1), 0).astype(float) * r.dt


def replays(
    inp: inputs.LoggedEpisodes,
    algorithm: str,
    hv_mode: str,
    r: types.Rollout,
    out: metrics.Outcomes,
    crossing: geometry.Crossing,
    phash: str,
) -> dict[str, pl.Series | list[Any]]:
    """The ``replays`` columns of one batch replayed by ``algorithm`` against the truck
    ``hv_mode``: outcomes, validity, and the fidelity (m) of a self-replay with the logged
    truck (the logged algorithm against ``"log"``; NaN for every other replay); then
    :data:`SPEED_ERROR`, the reactive truck's RMS speed error from the log in a closed-loop
    replay of the logged algorithm (NaN otherwise), which :func:`split_drivers` moves to
    ``replay_drivers``."""
    n = inp.n
    self_replay = (np.asarray(inp.logged_algorithm, dtype=object) == algorithm) & (hv_mode == "log")
    dev = r.av_deviation_m if r.av_deviation_m is not None else np.full(n, np.nan)
    fidelity = np.where(self_replay, dev, np.nan)
    reasons = closedloop.missing_reasons(inp, hv_mode, _invalid_reasons(inp, r, crossing))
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
    # Which vehicle the AV replaced ("av" for the study's episodes) and where the replay
    # switched on (distances of both to the conflict area, m).
    roles = list(inp.av_replaces) if inp.av_replaces is not None else ["av"] * n
    cols["av_replaces"] = pl.Series(roles, dtype=pl.String)
    logged_av, logged_hv = inp.logs
    av_s0, hv_s0 = logged_av.s[:, 0].astype(float), logged_hv.s[:, 0].astype(float)
    cols["av_switch_on_dist_m"] = pl.Series(crossing.av_entry_s - av_s0, dtype=pl.Float64)
    cols["hv_switch_on_dist_m"] = pl.Series(crossing.hv_entry_s - hv_s0, dtype=pl.Float64)
    cols["extrapolated_s"] = pl.Series(_extrapolated_s(inp, hv_mode, r), dtype=pl.Float64)
    txn = inp.log_txn if inp.log_txn is not None else [""] * n
    cols["log_txn"] = pl.Series([t or None for t in txn], dtype=pl.String)
    own = (np.asarray(inp.logged_algorithm, dtype=object) == algorithm) & (
        hv_mode in closedloop.DRIVER_MODES
    )
    speed_err = np.where(own, closedloop.speed_rmse(r), np.nan)
    cols["hv_speed_rmse_mps"] = pl.Series(speed_err.astype(np.float64), dtype=pl.Float64)
    assert tuple(cols) == (*tables.columns("replays"), SPEED_ERROR)
    return cols


def split_drivers(table: pl.DataFrame) -> tuple[pl.DataFrame, pl.DataFrame]:
    """A batch's :func:`replays` frame (and its other columns, e.g. ``_pos``) as its
    ``replays`` rows and its ``replay_drivers`` rows (the closed-loop replays of the logged
    algorithm: those whose truck speed error is set)."""
    keep = [c for c in table.columns if c not in tables.columns("replays") or c in _DRIVER_KEY]
    own = table.select(keep).filter(pl.col(SPEED_ERROR).is_not_nan())
    return table.drop(SPEED_ERROR), own


#: The truck's speed error of a closed-loop replay (``replay_drivers``), and its key.
SPEED_ERROR = "hv_speed_rmse_mps"
_DRIVER_KEY = ("episode_id", "algorithm", "hv_mode")


def replay_samples(
    inp: inputs.LoggedEpisodes,
    algorithm: str,
    hv_mode: str,
    r: types.Rollout,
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
