"""The reactive truck-driver model (MODEL.md section 9; ours, not the paper's).

A model of the person in the simulator, used to synthesise studies and to replay
closed loop. It is deliberately NOT the SC algorithm's own game. Batched over episodes;
every random draw comes from one seeded generator per episode, drawn up front in blocks so
that the same seed gives the same episode whatever the batch it runs in.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from scpipeline.core.params import DriverParams

__all__ = [
    "DriverMemory",
    "DriverTraits",
    "EpisodeNoise",
    "default_traits",
    "initial_memory",
    "speed_keeping",
    "step",
]

GO = 0
YIELD = 1


@dataclass(frozen=True)
class DriverTraits:
    """Per-episode driver parameters (B,): desired speed (m/s) and the drawn ranges (s)."""

    v_des: np.ndarray
    tau_detect: np.ndarray
    rho: np.ndarray
    g_crit: np.ndarray
    g_0: np.ndarray

    @property
    def n(self) -> int:
        return int(self.v_des.shape[0])

    def take(self, idx: np.ndarray) -> DriverTraits:
        return DriverTraits(
            self.v_des[idx], self.tau_detect[idx], self.rho[idx], self.g_crit[idx], self.g_0[idx]
        )


def default_traits(v_des: np.ndarray, driver: DriverParams | None = None) -> DriverTraits:
    """Traits at the middle of every range (for single scenarios without a population)."""
    d = driver or DriverParams()
    ones = np.ones_like(np.asarray(v_des, dtype=float))

    def mid(r: tuple[float, float]) -> np.ndarray:
        return ones * (r[0] + r[1]) / 2

    return DriverTraits(
        v_des=np.asarray(v_des, dtype=float) * ones,
        tau_detect=mid(d.tau_detect_s),
        rho=mid(d.rho_s),
        g_crit=mid(d.g_crit_s),
        g_0=mid(d.g_0_s),
    )


class EpisodeNoise:
    """Per-episode random streams: OU throttle-noise normals and awareness uniforms.

    Each episode owns ``np.random.default_rng(seed)``; numbers are drawn in blocks of
    ``block`` steps as the rollout advances, so the stream of an episode never depends on
    which other episodes share its batch.
    """

    #: Steps per slab: the draws are read step by step, so each slab of ``SLAB`` steps is
    #: copied once into step-major (SLAB, n) rows (a column of the (n, block) draws is a
    #: 4 kB-strided gather; a slab reads each episode's 128 contiguous bytes once).
    SLAB = 16

    def __init__(self, seeds: np.ndarray, block: int = 512) -> None:
        self._rngs = [np.random.default_rng(int(s)) for s in np.asarray(seeds)]
        self._block = block
        self._normals = np.empty((len(self._rngs), 0))
        self._uniforms = np.empty((len(self._rngs), 0))
        self._start = 0
        self._slab_start = -1
        self._slab_normals = np.empty((0, len(self._rngs)))
        self._slab_uniforms = np.empty((0, len(self._rngs)))

    def at(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        """Normals and uniforms for step ``k`` (steps are requested in increasing order)."""
        off = k - self._start
        if off >= self._normals.shape[1]:
            self._start = k
            n = len(self._rngs)
            self._normals = np.empty((n, self._block))
            self._uniforms = np.empty((n, self._block))
            for i, rng in enumerate(self._rngs):
                self._normals[i] = rng.standard_normal(self._block)
                self._uniforms[i] = rng.random(self._block)
            off = 0
            self._slab_start = -1
        row = off - self._slab_start
        if self._slab_start < 0 or not 0 <= row < self._slab_normals.shape[0]:
            self._slab_start = off
            hi = min(off + self.SLAB, self._block)
            self._slab_normals = np.ascontiguousarray(self._normals[:, off:hi].T)
            self._slab_uniforms = np.ascontiguousarray(self._uniforms[:, off:hi].T)
            row = 0
        return self._slab_normals[row], self._slab_uniforms[row]


@dataclass(frozen=True)
class DriverMemory:
    """The driver's state (B,)."""

    noise: np.ndarray  # OU throttle noise, m/s^2
    aware: np.ndarray  # has noticed the AV
    t_aware: np.ndarray  # when, s (nan if not)
    next_eval: np.ndarray  # time of the next evaluation, s (inf until aware)
    decision: np.ndarray  # GO or YIELD (drives on while unaware)
    pending: np.ndarray  # the last evaluation's result, GO or YIELD (-1 none)
    pending_count: np.ndarray  # evaluations in a row with that result
    decided: np.ndarray  # has made a first decision


def initial_memory(n: int) -> DriverMemory:
    return DriverMemory(
        noise=np.zeros(n),
        aware=np.zeros(n, dtype=bool),
        t_aware=np.full(n, np.nan),
        next_eval=np.full(n, np.inf),
        decision=np.full(n, GO, dtype=np.int8),
        pending=np.full(n, -1, dtype=np.int8),
        pending_count=np.zeros(n, dtype=np.intp),
        decided=np.zeros(n, dtype=bool),
    )


def speed_keeping(
    v: np.ndarray, v_des: np.ndarray, noise: np.ndarray, driver: DriverParams
) -> np.ndarray:
    """``a = k_v (v_des - v) + e``, bounded to ``[accel_min, accel_max]``."""
    return np.clip(driver.k_v * (v_des - v) + noise, driver.accel_min, driver.accel_max)


def ou_update(noise: np.ndarray, normal: np.ndarray, dt: float, driver: DriverParams) -> np.ndarray:
    """Exact Ornstein-Uhlenbeck step of the throttle noise."""
    decay = np.exp(-dt / driver.noise_tau_s)
    return noise * decay + driver.noise_sigma * np.sqrt(1 - decay * decay) * normal


def _gap_decision(
    hv_dist: np.ndarray,
    hv_speed: np.ndarray,
    av_dist: np.ndarray,
    av_speed: np.ndarray,
    av_accel_perceived: np.ndarray,
    g_crit: np.ndarray,
    g_0: np.ndarray,
    driver: DriverParams,
) -> np.ndarray:
    """The result of one evaluation, GO or YIELD (int8), per driver."""
    with np.errstate(divide="ignore", invalid="ignore"):
        t_hv = np.where(hv_dist <= 0, 0.0, np.where(hv_speed > 1e-6, hv_dist / hv_speed, np.inf))
        t_av = np.where(av_dist <= 0, 0.0, np.where(av_speed > 1e-6, av_dist / av_speed, np.inf))
    gap = np.where(np.isinf(t_av), np.inf, np.where(np.isinf(t_hv), -np.inf, t_av - t_hv))
    cannot_stop = hv_speed**2 / (2 * driver.comfortable_decel) > hv_dist
    sees_yield = av_accel_perceived <= driver.seen_yield_accel
    go = cannot_stop | sees_yield | (gap >= g_crit)
    yld = ~go & (gap <= -g_crit)
    contested_go = ~go & ~yld & (gap > g_0)
    return np.where(go | contested_go, GO, YIELD).astype(np.int8)


def step(
    mem: DriverMemory,
    t: float,
    k: int,
    dt: float,
    hv_dist: np.ndarray,
    hv_speed: np.ndarray,
    av_dist: np.ndarray,
    av_speed: np.ndarray,
    av_accel_perceived: np.ndarray,
    av_cleared: np.ndarray,
    visibility: np.ndarray,
    traits: DriverTraits,
    driver: DriverParams,
    normal: np.ndarray,
    uniform: np.ndarray,
    perceive: bool,
    av_present: np.ndarray,
) -> tuple[DriverMemory, np.ndarray]:
    """One integration step of the driver: returns the new memory and the HV acceleration.

    ``perceive`` is true on perception steps (every ``perception_period_s``); ``visibility``
    is F of the AV at the present positions (0 in the blind zone).
    """
    noise = ou_update(mem.noise, normal, dt, driver)
    aware = mem.aware
    t_aware = mem.t_aware
    next_eval = mem.next_eval
    if perceive:
        p = 1.0 - np.exp(-visibility * driver.perception_period_s / traits.tau_detect)
        newly = av_present & ~aware & (uniform < p)
        aware = aware | newly
        t_aware = np.where(newly, t, t_aware)
        next_eval = np.where(newly, t + traits.rho, next_eval)

    evaluate = aware & (t >= next_eval - 1e-9)
    # Only the drivers that evaluate at this step (a few per cent: every reevaluate_s
    # each) need the gap-acceptance result: it is computed on that sub-batch only, with
    # the same element-wise arithmetic, and scattered into copies of the memory.
    count, pending, decision = mem.pending_count, mem.pending, mem.decision
    ev = np.flatnonzero(evaluate)
    if ev.size:
        result = _gap_decision(
            hv_dist[ev],
            hv_speed[ev],
            av_dist[ev],
            av_speed[ev],
            av_accel_perceived[ev],
            traits.g_crit[ev],
            traits.g_0[ev],
            driver,
        )
        same = result == mem.pending[ev]
        count = count.copy()
        count[ev] = np.where(same, mem.pending_count[ev] + 1, 1)
        pending = pending.copy()
        pending[ev] = result
        decided_ev = mem.decided[ev]
        first = ~decided_ev
        change = decided_ev & (result != mem.decision[ev]) & (count[ev] >= driver.confirmations)
        decision = decision.copy()
        decision[ev[first | change]] = result[first | change]
        next_eval = next_eval.copy()
        next_eval[ev] = next_eval[ev] + driver.reevaluate_s
    decided = mem.decided | evaluate
    # Inside the conflict area, or once the AV has cleared it, the question is settled.
    decision = np.where((hv_dist <= 0) | av_cleared, GO, decision).astype(np.int8)

    keep = speed_keeping(hv_speed, traits.v_des, noise, driver)
    stop_dist = np.maximum(hv_dist - driver.stop_margin_m, driver.min_stop_distance_m)
    brake = -np.minimum(driver.yield_decel_max, hv_speed**2 / (2 * stop_dist))
    accel = np.where(decision == YIELD, brake, keep)
    accel = np.maximum(accel, -driver.hard_decel)
    new = DriverMemory(
        noise=noise,
        aware=aware,
        t_aware=t_aware,
        next_eval=next_eval,
        decision=decision,
        pending=pending,
        pending_count=count,
        decided=decided,
    )
    return new, accel
