"""The reactive truck-driver model (docs/model.md section 8; ours, not the paper's).

A model of the person in the simulator, used to synthesise studies and to replay
closed loop. It is deliberately NOT the SC algorithm's own game. Batched over episodes;
every random draw comes from a counter-based stream per episode (:class:`EpisodeNoise`), so
that the same seed gives the same episode whatever the batch it runs in.

One step of the driver (:func:`step`): the throttle noise, perception (:func:`perceive`),
the gap evaluations (:func:`evaluate`, :func:`gap_decision`), then the acceleration
(:func:`acceleration`: yielding or speed keeping).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from scpipeline.contract.vocabulary import STOPPED_SPEED_MPS
from scpipeline.core import batch
from scpipeline.core.params import DriverParams

__all__ = [
    "DriverMemory",
    "DriverTraits",
    "EpisodeNoise",
    "acceleration",
    "default_traits",
    "evaluate",
    "gap_decision",
    "initial_memory",
    "perceive",
    "speed_keeping",
    "step",
]

GO = 0
YIELD = 1


@dataclass(frozen=True)
class DriverTraits:
    """Per-episode driver parameters (B,): desired speed (m/s), the drawn times (s), the
    run-up acceleration ``a_run`` and the comfortable yielding deceleration ``b_yield``
    (m/s^2, per subject and block)."""

    v_des: np.ndarray
    tau_detect: np.ndarray
    rho: np.ndarray
    g_crit: np.ndarray
    g_0: np.ndarray
    a_run: np.ndarray
    b_yield: np.ndarray

    @property
    def n(self) -> int:
        return int(self.v_des.shape[0])

    def take(self, idx: np.ndarray) -> DriverTraits:
        """The traits of the episodes ``idx``."""
        return batch.take(self, idx)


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
        a_run=mid(d.a_run_mps2),
        b_yield=mid(d.b_yield_mps2),
    )


_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_MIX1 = np.uint64(0xBF58476D1CE4E5B9)
_MIX2 = np.uint64(0x94D049BB133111EB)
_KEY = np.uint64(0xD1B54A32D192ED03)
_TO_UNIT = 2.0**-53
# The shifts and masks as uint64 scalars made once (each np.uint64(...) costs a call).
_S11, _S27, _S30, _S31, _S32 = (np.uint64(k) for k in (11, 27, 30, 31, 32))
_LOW32 = np.uint64(0xFFFFFFFF)
_F32_UNIT = np.float32(2.0**-32)
_F32_TWO_PI = np.float32(2.0 * np.pi)


def _mix64(z: np.ndarray) -> np.ndarray:
    """The SplitMix64 finaliser on uint64 arrays (wrapping arithmetic)."""
    z = (z ^ (z >> _S30)) * _MIX1
    z = (z ^ (z >> _S27)) * _MIX2
    return z ^ (z >> _S31)


@dataclass(frozen=True)
class EpisodeNoise:
    """Per-episode random streams: OU throttle-noise normals and awareness uniforms.

    Counter-based: the numbers of episode ``e`` at step ``k`` are SplitMix64 outputs of
    the episode's ``key`` (a hash of its seed, :meth:`of`) advanced to the counters ``2k+1``
    and ``2k+2``, so they depend on the seed and the step only, never on the batch or on
    earlier draws, and a step costs a few vectorised integer operations for the whole batch.

    Normals: Box-Muller on the two 32-bit halves of the first output (``u1`` in (0, 1],
    ``u2`` in [0, 1); the cosine in single precision, ample for a throttle noise and
    several times faster). Uniforms: the top 53 bits of the second output, in [0, 1).
    """

    #: (B,) uint64, one key per episode.
    key: np.ndarray

    @staticmethod
    def of(seeds: np.ndarray) -> EpisodeNoise:
        """The streams of episodes with these integer seeds (B,)."""
        s = np.asarray(seeds).astype(np.int64).view(np.uint64)
        return EpisodeNoise(_mix64(s * _KEY + _GOLDEN))

    def _bits(self, counter: int) -> np.ndarray:
        step = np.uint64((counter * int(_GOLDEN)) % 2**64)  # Python ints: no overflow
        return _mix64(self.key + step)

    def at(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        """Standard normals and uniforms (B,) for step ``k``."""
        return self.normal(k), self.uniform(k)

    def normal(self, k: int) -> np.ndarray:
        """Standard normals (B,) for step ``k``."""
        z = self._bits(2 * int(k) + 1)
        u1 = ((z >> _S32).astype(np.float64) + 1.0) * 2.0**-32
        u2 = (z & _LOW32).astype(np.float32) * _F32_UNIT
        angle = _F32_TWO_PI * u2
        return np.sqrt(-2.0 * np.log(u1)) * np.cos(angle).astype(np.float64)

    def uniform(self, k: int) -> np.ndarray:
        """Uniforms in [0, 1) (B,) for step ``k`` (independent of the normals: each step's
        two streams are separate counters, so either can be drawn alone)."""
        return (self._bits(2 * int(k) + 2) >> _S11).astype(np.float64) * _TO_UNIT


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
    v: np.ndarray,
    v_des: np.ndarray,
    noise: np.ndarray,
    driver: DriverParams,
    a_run: np.ndarray | None = None,
) -> np.ndarray:
    """``a = k_v (v_des - v) + e``, bounded to ``[accel_min, accel_max]``, and above by the
    run-up acceleration ``a_run`` (B,) when given (docs/model.md section 8, acceleration
    bound), m/s^2."""
    upper = driver.accel_max if a_run is None else np.minimum(driver.accel_max, a_run)
    # The method: np.clip's own ufunc, without its dispatch.
    return (driver.k_v * (v_des - v) + noise).clip(driver.accel_min, upper)


def ou_update(noise: np.ndarray, normal: np.ndarray, dt: float, driver: DriverParams) -> np.ndarray:
    """Exact Ornstein-Uhlenbeck step of the throttle noise."""
    decay = np.exp(-dt / driver.noise_tau_s)
    return noise * decay + driver.noise_sigma * np.sqrt(1 - decay * decay) * normal


def gap_decision(
    hv_dist: np.ndarray,
    hv_speed: np.ndarray,
    av_dist: np.ndarray,
    av_speed: np.ndarray,
    av_accel_perceived: np.ndarray,
    g_crit: np.ndarray,
    g_0: np.ndarray,
    driver: DriverParams,
) -> np.ndarray:
    """The result of one evaluation, GO or YIELD (int8), per driver: the first test that
    applies decides (docs/model.md section 8, Decision): cannot stop comfortably, sees the
    AV yield, ``g >= g_crit``: go; ``g <= -g_crit``: yield; between: go if ``g > g_0``.
    ``g = t_AV - t_HV`` of constant-speed arrival times (s; positive: the truck first)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        t_hv = np.where(
            hv_dist <= 0, 0.0, np.where(hv_speed > STOPPED_SPEED_MPS, hv_dist / hv_speed, np.inf)
        )
        t_av = np.where(
            av_dist <= 0, 0.0, np.where(av_speed > STOPPED_SPEED_MPS, av_dist / av_speed, np.inf)
        )
        # inf - inf where both are stopped: np.where takes the inf branch there
        gap = np.where(np.isinf(t_av), np.inf, np.where(np.isinf(t_hv), -np.inf, t_av - t_hv))
    cannot_stop = hv_speed**2 / (2 * driver.comfortable_decel) > hv_dist
    sees_yield = av_accel_perceived <= driver.seen_yield_accel
    go = cannot_stop | sees_yield | (gap >= g_crit)
    yld = ~go & (gap <= -g_crit)
    contested_go = ~go & ~yld & (gap > g_0)
    return np.where(go | contested_go, GO, YIELD).astype(np.int8)


def perceive(
    mem: DriverMemory,
    t: float,
    visibility: np.ndarray,
    uniform: np.ndarray,
    av_present: np.ndarray,
    traits: DriverTraits,
    driver: DriverParams,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A perception step (docs/model.md section 8, Perception): an unaware driver notices
    the AV with probability ``1 - exp(-F * perception_period_s / tau_detect)`` (``uniform``
    the draws in [0, 1)); awareness is kept. Returns ``(aware, t_aware, next_eval)``: the
    first evaluation is due ``rho`` s after noticing."""
    p = 1.0 - np.exp(-visibility * driver.perception_period_s / traits.tau_detect)
    newly = av_present & ~mem.aware & (uniform < p)
    aware = mem.aware | newly
    t_aware = np.where(newly, t, mem.t_aware)
    next_eval = np.where(newly, t + traits.rho, mem.next_eval)
    return aware, t_aware, next_eval


def evaluate(
    mem: DriverMemory,
    due: np.ndarray,
    next_eval: np.ndarray,
    situation: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray],
    traits: DriverTraits,
    driver: DriverParams,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The gap evaluations of the drivers ``due`` (docs/model.md section 8, Decision): the
    first result is acted on at once, a change of mind needs ``confirmations`` results in a
    row; the next evaluation is ``reevaluate_s`` later. ``situation``: ``(hv_dist, hv_speed,
    av_dist, av_speed, av_accel_perceived)`` (B,). Returns ``(pending, pending_count,
    decision, next_eval)``.

    Only the drivers that evaluate at this step (a few per cent: every ``reevaluate_s``
    each) need the gap-acceptance result: it is computed on that sub-batch only, with the
    same element-wise arithmetic, and scattered into copies of the memory."""
    count, pending, decision = mem.pending_count, mem.pending, mem.decision
    if not np.count_nonzero(due):  # most steps (counting costs less than indexing)
        return pending, count, decision, next_eval
    ev = np.flatnonzero(due)
    hv_dist, hv_speed, av_dist, av_speed, av_accel = (x[ev] for x in situation)
    result = gap_decision(
        hv_dist, hv_speed, av_dist, av_speed, av_accel, traits.g_crit[ev], traits.g_0[ev], driver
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
    return pending, count, decision, next_eval


def acceleration(
    decision: np.ndarray,
    hv_dist: np.ndarray,
    hv_speed: np.ndarray,
    noise: np.ndarray,
    traits: DriverTraits,
    driver: DriverParams,
) -> np.ndarray:
    """The HV acceleration, m/s^2 (docs/model.md section 8, Yielding): a yielding driver
    brakes at least at its comfortable deceleration ``b_yield`` while moving and as hard
    as needed to stop ``stop_margin_m`` before the area, at most ``yield_decel_max``
    (``-min(4.43, max(b_yield, v^2 / (2 max(L - 2, 0.5))))``); a truck that stopped short
    waits; otherwise speed keeping (bounded by ``a_run`` with ``driver.run_up_bound``);
    never below ``-hard_decel``."""
    a_run = traits.a_run if driver.run_up_bound else None
    keep = speed_keeping(hv_speed, traits.v_des, noise, driver, a_run)
    if not np.count_nonzero(decision == YIELD):  # nobody yields (usual): the same values
        return np.maximum(keep, -driver.hard_decel)
    stop_dist = np.maximum(hv_dist - driver.stop_margin_m, driver.min_stop_distance_m)
    floor = np.where(hv_speed > STOPPED_SPEED_MPS, traits.b_yield, 0.0)
    need = np.maximum(floor, hv_speed**2 / (2 * stop_dist))
    brake = -np.minimum(driver.yield_decel_max, need)
    accel = np.where(decision == YIELD, brake, keep)
    return np.maximum(accel, -driver.hard_decel)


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
    uniform: np.ndarray | None,
    perceive_now: bool,
    av_present: np.ndarray,
) -> tuple[DriverMemory, np.ndarray]:
    """One integration step ``k`` (at time ``t``, s) of the driver (docs/model.md section 8):
    returns the new memory and the HV acceleration (B,).

    ``perceive_now`` is true on perception steps (every ``perception_period_s``);
    ``visibility`` is F of the AV at the present positions (0 in the blind zone);
    ``uniform``, the awareness draws, is read on perception steps only (it may be None on
    the others); ``av_accel_perceived`` is the AV acceleration ``perceived_lag_s`` ago.
    Inside the conflict area, or once the AV has cleared it, the driver goes.
    """
    noise = ou_update(mem.noise, normal, dt, driver)
    aware, t_aware, next_eval = mem.aware, mem.t_aware, mem.next_eval
    if perceive_now:
        if uniform is None:
            raise ValueError("driver.step: a perception step needs its uniform draws")
        aware, t_aware, next_eval = perceive(
            mem, t, visibility, uniform, av_present, traits, driver
        )
    due = aware & (t >= next_eval - 1e-9)
    situation = (hv_dist, hv_speed, av_dist, av_speed, av_accel_perceived)
    pending, count, decision, next_eval = evaluate(mem, due, next_eval, situation, traits, driver)
    # Inside the conflict area, or once the AV has cleared it, the question is settled.
    decision = np.where((hv_dist <= 0) | av_cleared, GO, decision).astype(np.int8)
    new = DriverMemory(
        noise=noise,
        aware=aware,
        t_aware=t_aware,
        next_eval=next_eval,
        decision=decision,
        pending=pending,
        pending_count=count,
        decided=mem.decided | due,
    )
    return new, acceleration(decision, hv_dist, hv_speed, noise, traits, driver)
