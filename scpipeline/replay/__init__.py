"""Counterfactual replays of logged episodes in the one core (`scpipe replay`).

For every effective episode, each algorithm takes over the AV at the switch-on point from
the logged AV state; the truck either follows its logged trajectory whatever the AV does
(``hv_mode="log"``, open loop, as Waymax and nuPlan do) or is the reactive truck-driver
model of MODEL.md section 9 initialised from the logged truck state (``"reactive"``).

Decisions (named in :data:`REACTIVE_TRAITS`): the reactive driver's desired speed is the
truck's mean logged speed between spawn and switch-on (the subject's own driving before the
algorithm acted); its other traits are the middle of the model's ranges, because a log does
not reveal them; its random stream is seeded from the episode id.

Replaying the logged algorithm with ``hv_mode="log"`` must reproduce the logged AV
trajectory: the largest position deviation is stored as ``fidelity_m``.
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable, Collection, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl

from scpipeline import __version__, paramfile
from scpipeline.core import driver as drv
from scpipeline.core import geometry, metrics, rollout
from scpipeline.core.params import Params
from scpipeline.store import Store

__all__ = ["REACTIVE_TRAITS", "ReplaySummary", "load_inputs", "replay", "replay_batch"]

REACTIVE_TRAITS = "v_des = mean logged truck speed spawn->switch-on; other traits mid-range"
ALGORITHMS = ("sc", "nosc", "rss")
HV_MODES = ("log", "reactive")


@dataclass(frozen=True)
class ReplayInputs:
    """Logged episodes prepared for the core (B episodes, T steps from switch-on)."""

    episode_id: list[str]
    logged_algorithm: list[str]
    speed_limit_kmh: np.ndarray
    av_s: np.ndarray
    av_v: np.ndarray
    av_a: np.ndarray
    hv_s: np.ndarray
    hv_v: np.ndarray
    hv_a: np.ndarray
    valid: np.ndarray
    v_des: np.ndarray
    invalid_reason: list[str]

    @property
    def n(self) -> int:
        return len(self.episode_id)

    def take(self, idx: np.ndarray) -> ReplayInputs:
        def lst(x: list[str]) -> list[str]:
            return [x[i] for i in idx]

        return ReplayInputs(
            lst(self.episode_id),
            lst(self.logged_algorithm),
            self.speed_limit_kmh[idx],
            self.av_s[idx],
            self.av_v[idx],
            self.av_a[idx],
            self.hv_s[idx],
            self.hv_v[idx],
            self.hv_a[idx],
            self.valid[idx],
            self.v_des[idx],
            lst(self.invalid_reason),
        )


@dataclass(frozen=True)
class ReplaySummary:
    episodes: int
    replays: int
    invalid: int
    fidelity_max_m: float
    params_hash: str
    shard: tuple[int, int]

    def to_dict(self) -> dict[str, Any]:
        return {
            "episodes": self.episodes,
            "replays": self.replays,
            "invalid": self.invalid,
            "fidelity_max_m": self.fidelity_max_m,
            "params_hash": self.params_hash,
            "shard": list(self.shard),
        }


def _seed(episode_id: str) -> int:
    return int.from_bytes(hashlib.sha256(episode_id.encode()).digest()[:8], "little") >> 1


def load_inputs(
    store: Store,
    params: Params,
    shard: tuple[int, int] = (0, 1),
    only: Collection[str] | None = None,
) -> ReplayInputs:
    """Effective episodes of the store (this shard's share, or just ``only``) on the core's
    step grid, from switch-on."""
    eps = store.read("episodes")
    if eps.height == 0:
        return _empty()
    eps = eps.sort("episode_id")
    if only is not None:
        eps = eps.filter(pl.col("episode_id").is_in(list(only)))
    if "failed" in eps.columns:
        eps = eps.filter(~pl.col("failed").fill_null(False))
    i, n = shard
    eps = eps.with_row_index("_row").filter(pl.col("_row") % n == i).drop("_row")
    samples = store.read("samples")
    if eps.height == 0 or samples.height == 0:
        return _empty()
    ids = eps["episode_id"].to_list()
    samples = samples.filter(pl.col("episode_id").is_in(ids)).sort(["episode_id", "k"])
    crossing = geometry.paper_crossing(1, params.scenario)
    av_entry = float(crossing.av_entry_s[0])
    hv_entry = float(crossing.hv_entry_s[0])
    groups = {key[0]: g for key, g in samples.group_by(["episode_id"], maintain_order=True)}
    rows = []
    for ep in eps.iter_rows(named=True):
        g = groups.get(ep["episode_id"])
        reason = ""
        if g is None:
            continue
        t = g["t_s"].to_numpy()
        on = t >= -1e-9
        if not on.any():
            continue
        before = g.filter(pl.col("t_s") < -1e-9)
        v_des = float(before["hv_speed"].mean()) if before.height else float(g["hv_speed"][0])
        if ep.get("hv_off_path"):
            reason = "logged truck leaves its path"
        if ep.get("av_off_path"):
            reason = reason or "logged AV leaves its path"
        rows.append(
            (
                ep,
                av_entry - g["av_dist"].to_numpy()[on],
                g["av_speed"].to_numpy()[on],
                g["av_accel"].to_numpy()[on],
                hv_entry - g["hv_dist"].to_numpy()[on],
                g["hv_speed"].to_numpy()[on],
                g["hv_accel"].to_numpy()[on],
                max(v_des, 1.0),
                reason,
            )
        )
    if not rows:
        return _empty()
    t_max = max(r[1].size for r in rows)
    b = len(rows)

    def pad(col: int) -> np.ndarray:
        out = np.zeros((b, t_max))
        for j, r in enumerate(rows):
            a = r[col]
            out[j, : a.size] = a
            out[j, a.size :] = a[-1]
        return out

    valid = np.zeros((b, t_max), dtype=bool)
    for j, r in enumerate(rows):
        valid[j, : r[1].size] = True
    return ReplayInputs(
        episode_id=[r[0]["episode_id"] for r in rows],
        logged_algorithm=[str(r[0]["algorithm"]) for r in rows],
        speed_limit_kmh=np.array([float(r[0]["speed_limit_kmh"]) for r in rows]),
        av_s=pad(1),
        av_v=pad(2),
        av_a=pad(3),
        hv_s=pad(4),
        hv_v=pad(5),
        hv_a=pad(6),
        valid=valid,
        v_des=np.array([r[7] for r in rows]),
        invalid_reason=[r[8] for r in rows],
    )


def _empty() -> ReplayInputs:
    z = np.zeros((0, 1))
    return ReplayInputs([], [], np.zeros(0), z, z, z, z, z, z, z.astype(bool), np.zeros(0), [])


def replay_batch(
    inp: ReplayInputs, algorithm: str, hv_mode: str, params: Params
) -> tuple[rollout.Rollout, metrics.Outcomes, geometry.Crossing]:
    """One batched rollout of ``algorithm`` against the logged episodes ``inp``."""
    n = inp.n
    crossing = geometry.paper_crossing(n, params.scenario)
    start = rollout.Start(
        av_s=inp.av_s[:, 0],
        av_v=inp.av_v[:, 0],
        av_a=inp.av_a[:, 0],
        hv_s=inp.hv_s[:, 0],
        hv_v=inp.hv_v[:, 0],
        hv_a=inp.hv_a[:, 0],
        speed_limit_kmh=inp.speed_limit_kmh,
        switched_on=np.ones(n, dtype=bool),
    )
    hv_log = rollout.Trajectory(inp.hv_s, inp.hv_v, inp.hv_a, inp.valid)
    traits = drv.default_traits(inp.v_des, params.driver)
    traits = drv.DriverTraits(inp.v_des, traits.tau_detect, traits.rho, traits.g_crit, traits.g_0)
    seeds = np.array([_seed(e) for e in inp.episode_id], dtype=np.int64)
    r = rollout.rollout(
        crossing,
        start,
        algorithm=algorithm,
        hv_mode=hv_mode,
        params=params,
        hv_log=hv_log if hv_mode == "log" else None,
        traits=traits,
        seeds=seeds,
    )
    return r, metrics.compute(r, crossing, params, inp.speed_limit_kmh), crossing


def _rows(
    inp: ReplayInputs,
    algorithm: str,
    hv_mode: str,
    r: rollout.Rollout,
    out: metrics.Outcomes,
    crossing: geometry.Crossing,
    phash: str,
) -> dict[str, list[Any]]:
    n = inp.n
    t = min(r.n_steps, inp.av_s.shape[1])
    both = r.valid[:, :t] & inp.valid[:, :t]
    dev = np.where(both, np.abs(r.av_s[:, :t] - inp.av_s[:, :t]), 0.0).max(axis=1)
    self_replay = np.array([a == algorithm for a in inp.logged_algorithm]) & (hv_mode == "log")
    fidelity = np.where(self_replay, dev, np.nan)
    # Invalid cases are flagged, not counted as failures.
    ax, ay, ac, as_ = crossing.av_path.frame(r.av_s[:, 0])
    hx, hy, hc, hs = crossing.hv_path.frame(r.hv_s[:, 0])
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
    reasons = []
    for j in range(n):
        why = inp.invalid_reason[j]
        if not why and overlap0[j]:
            why = "start state already overlaps the other vehicle"
        if not why and r.log_exhausted[j]:
            why = "logged truck trajectory ends before the replayed interaction does"
        if not why and not r.ended[j]:
            why = "interaction did not end within the rollout"
        reasons.append(why)
    cols: dict[str, list[Any]] = {
        "episode_id": list(inp.episode_id),
        "algorithm": [algorithm] * n,
        "hv_mode": [hv_mode] * n,
        "logged_algorithm": list(inp.logged_algorithm),
        "fidelity_m": [float(x) for x in fidelity],
        "invalid_reason": reasons,
        "params_hash": [phash] * n,
        "version": [__version__] * n,
    }
    for name, vals in out.values.items():
        cols[name] = [v.item() if isinstance(v, np.generic) else v for v in vals]
        cols[f"{name}_valid"] = [bool(x) for x in out.valid[name]]
    cols["speed_bin"] = [str(x) for x in out.speed_bin]
    return cols


def _replay_chunk(args: tuple[ReplayInputs, Sequence[str], Sequence[str], Params]) -> pl.DataFrame:
    inp, algorithms, hv_modes, params = args
    phash = paramfile.params_hash(params)
    frames = []
    for alg in algorithms:
        for mode in hv_modes:
            r, out, crossing = replay_batch(inp, alg, mode, params)
            frames.append(pl.DataFrame(_rows(inp, alg, mode, r, out, crossing, phash)))
    return pl.concat(frames, how="vertical_relaxed")


def replay(
    store_dir: Path,
    *,
    algorithms: Sequence[str] = ALGORITHMS,
    hv_modes: Sequence[str] = HV_MODES,
    params: Params | None = None,
    shard: tuple[int, int] = (0, 1),
    workers: int = 1,
    chunk: int = 2000,
    progress: Callable[[str, int, int], None] | None = None,
) -> ReplaySummary:
    """Replay every effective episode of the store (this shard) and store the results in
    the ``replays`` table (part ``replay:<i>/<n>``; other shardings' parts are removed)."""
    params = params or Params()
    for a in algorithms:
        if a not in ALGORITHMS:
            raise ValueError(f"unknown algorithm {a!r} (expected sc, nosc or rss)")
    for m in hv_modes:
        if m not in HV_MODES:
            raise ValueError(f"unknown hv mode {m!r} (expected log or reactive)")
    i, n = shard
    if not (n >= 1 and 0 <= i < n):
        raise ValueError(f"shard {i}/{n} is not valid (need 0 <= I < N)")
    store = Store(store_dir)
    inp = load_inputs(store, params, shard)
    chunks = [inp.take(np.arange(a, min(a + chunk, inp.n))) for a in range(0, inp.n, chunk)]
    jobs = [(c, tuple(algorithms), tuple(hv_modes), params) for c in chunks]
    frames: list[pl.DataFrame] = []
    if workers > 1 and len(jobs) > 1:
        with ProcessPoolExecutor(max_workers=workers) as pool:
            for k, f in enumerate(pool.map(_replay_chunk, jobs), start=1):
                frames.append(f)
                if progress:
                    progress("replay", k, len(jobs))
    else:
        for k, job in enumerate(jobs, start=1):
            frames.append(_replay_chunk(job))
            if progress:
                progress("replay", k, len(jobs))
    phash = paramfile.params_hash(params)
    table = pl.concat(frames, how="vertical_relaxed") if frames else pl.DataFrame()
    with store.lock("replay"):
        for key in list(store.parts()):
            if key.startswith("replay:") and not key.endswith(f"/{n}"):
                store.remove_part(key)
        store.write_part(
            f"replay:{i}/{n}",
            {"replays": table},
            {"kind": "replay", "params_hash": phash, "version": __version__, "episodes": inp.n},
        )
    fid = table["fidelity_m"].drop_nans().drop_nulls() if table.height else pl.Series([])
    invalid = int((table["invalid_reason"] != "").sum()) if table.height else 0
    return ReplaySummary(
        episodes=inp.n,
        replays=table.height,
        invalid=invalid,
        fidelity_max_m=float(fid.max()) if fid.len() else float("nan"),  # type: ignore[arg-type]
        params_hash=phash,
        shard=shard,
    )
