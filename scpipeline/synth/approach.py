"""The truck's approach before spawn in a synthetic study (docs/model.md section 7.1).

Two protocols (``study.approach``), both vectorised over the episodes of a study (B,):

- ``run_up`` (:func:`run_up`): the truck starts at rest ``study.run_up_m`` (D_run) before
  its spawn point and accelerates by the speed-keeping law of docs/model.md section 8,
  bounded by its run-up acceleration ``a_run`` (whatever ``driver.run_up_bound`` says: the
  bound is what a run-up is), with its throttle noise, until it reaches the spawn point;
  its speed there is the spawn speed. The noise comes from counter-based per-episode
  streams (:class:`scpipeline.core.driver.EpisodeNoise`) keyed by the run-up seeds, so an
  episode's run-up does not depend on the batch it is computed in.
- ``timed`` (:func:`timed`): the earlier protocol: speed keeping from rest for a fixed
  free-driving time, the normals from ``default_rng([seed, 1])`` per episode.

The same functions serve ``scpipe simulate`` (with the traces, for the logs) and the
population fit (spawn states only).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from scpipeline.core import driver as drv
from scpipeline.core.params import Params

__all__ = ["MAX_RUN_UP_S", "Approach", "run_up", "timed"]

#: A run-up longer than this (s) is refused: the truck would never reach its spawn point.
MAX_RUN_UP_S = 1200.0


@dataclass(frozen=True)
class Approach:
    """The approach of every episode: the truck's speed (m/s) and acceleration (m/s^2) at
    spawn (B,), and, when recorded, each episode's traces from rest to spawn (speeds
    ``n + 1`` values from 0 to the spawn speed, accelerations ``n + 1``, the last repeated)."""

    v: np.ndarray
    a: np.ndarray
    speeds: list[np.ndarray] | None = None
    accels: list[np.ndarray] | None = None


def _traces(
    vs: list[np.ndarray], accs: list[np.ndarray], n_steps: np.ndarray
) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Per-episode traces from the per-step (B,) records of the batch."""
    v_all = np.stack([np.zeros_like(vs[0]), *vs], axis=1) if vs else np.zeros((n_steps.size, 1))
    a_all = np.stack(accs, axis=1) if accs else np.zeros((n_steps.size, 0))
    speeds, accels = [], []
    for j, n in enumerate(n_steps):
        speeds.append(v_all[j, : n + 1].copy())
        a = np.zeros(n + 1)
        a[:n] = a_all[j, :n]
        a[n] = a[n - 1] if n else 0.0
        accels.append(a)
    return speeds, accels


def run_up(
    v_des: np.ndarray,
    a_run: np.ndarray,
    seeds: np.ndarray,
    params: Params,
    *,
    record: bool = False,
    d_run: np.ndarray | None = None,
) -> Approach:
    """The run-up from rest over ``params.study.run_up_m`` of every episode (module
    docstring): ``v_des`` (m/s), ``a_run`` (m/s^2) and integer ``seeds`` (B,). Explicit
    steps of ``scenario.dt``: ``v += a dt`` (clamped at 0), ``s += v dt``, until
    ``s >= D_run``. ``d_run``: the run-up distance per episode instead (m, (B,): run-ups of
    several studies in one batch; each episode's arithmetic is its own)."""
    d, dt = params.driver, params.scenario.dt
    if d_run is None:
        d_run = np.full(np.shape(v_des), params.study.run_up_m)
    v_des, a_run = np.asarray(v_des, dtype=float), np.asarray(a_run, dtype=float)
    n = v_des.size
    noise_of = drv.EpisodeNoise.of(np.asarray(seeds))
    v, s, noise, a = np.zeros(n), np.zeros(n), np.zeros(n), np.zeros(n)
    n_steps = np.zeros(n, dtype=np.int64)
    done = np.zeros(n, dtype=bool) if n else np.ones(0, dtype=bool)
    vs: list[np.ndarray] = []
    accs: list[np.ndarray] = []
    k = 0
    while not done.all():
        if k * dt > MAX_RUN_UP_S:
            stuck = np.flatnonzero(~done)[:5].tolist()
            raise ValueError(
                f"run-up of episodes {stuck} did not reach the spawn point within "
                f"{MAX_RUN_UP_S} s (v_des or a_run too small)"
            )
        live = ~done
        noise = np.where(live, drv.ou_update(noise, noise_of.normal(k), dt, d), noise)
        a = np.where(live, drv.speed_keeping(v, v_des, noise, d, a_run), a)
        v = np.where(live, np.maximum(v + a * dt, 0.0), v)
        s = np.where(live, s + v * dt, s)
        n_steps += live
        if record:
            vs.append(v.copy())
            accs.append(a.copy())
        done = done | (s >= d_run)
        k += 1
    if not record:
        return Approach(v, a)
    speeds, accels = _traces(vs, accs, n_steps)
    return Approach(v, a, speeds, accels)


def timed(
    v_des: np.ndarray,
    free_s: np.ndarray,
    seeds: np.ndarray,
    params: Params,
    *,
    record: bool = False,
) -> Approach:
    """Speed keeping from rest for ``free_s`` seconds (B,) (no run-up bound), the normals
    of episode ``j`` from ``default_rng([seeds[j], 1])``: the earlier protocol, element by
    element the arithmetic of a one-episode loop."""
    d, dt = params.driver, params.scenario.dt
    v_des = np.asarray(v_des, dtype=float)
    n_steps = np.round(np.asarray(free_s, dtype=float) / dt).astype(np.int64)
    n = v_des.size
    t_max = int(n_steps.max()) if n else 0
    normals = np.zeros((n, t_max))
    for j, m in enumerate(n_steps):
        normals[j, :m] = np.random.default_rng([int(seeds[j]), 1]).standard_normal(int(m))
    v, a, noise = np.zeros(n), np.zeros(n), np.zeros(n)
    vs: list[np.ndarray] = []
    accs: list[np.ndarray] = []
    for k in range(t_max):
        live = k < n_steps
        noise = np.where(live, drv.ou_update(noise, normals[:, k], dt, d), noise)
        a = np.where(live, drv.speed_keeping(v, v_des, noise, d), a)
        v = np.where(live, np.maximum(v + a * dt, 0.0), v)
        if record:
            vs.append(v.copy())
            accs.append(a.copy())
    if not record:
        return Approach(v, a)
    speeds, accels = _traces(vs, accs, n_steps)
    return Approach(v, a, speeds, accels)
