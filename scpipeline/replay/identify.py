"""Identifying each subject's truck driver from its logged episodes (``scpipe identify``;
docs/model.md section 8.2).

For every subject, the traits of the reactive driver of docs/model.md section 8
(:mod:`scpipeline.replay.drivers`) that make the replayed truck match the logged one, from
that subject's logged episodes alone, in two stages:

1. **From the logged trace** (:func:`trace_fit`): the traits the truck's acceleration shows
   directly. Speed keeping, ``a = clip(k_v (v_des - v), accel_min, min(accel_max, a_run))``,
   gives ``delta`` (``v_des = limit (1 + delta)``) and each block's ``a_run`` from the steps
   where the truck does not brake as a yield needs; yielding,
   ``a = -min(yield_decel_max, max(b_yield, v^2 / (2 (L - stop_margin))))``, gives each
   block's ``b_yield`` from the steps where it does. Each is a robust least-squares fit
   (``scipy.optimize.least_squares``) with the prior as extra residuals; the standard errors
   come from its Jacobian.
2. **By simulation** (:func:`decision_fit`): the decision traits (``tau_detect``, ``rho``,
   ``g_crit``, ``g_0``). Each episode is replayed from spawn with the logged AV
   (``FollowLog``) against the reactive truck, which, as in the closed-loop replays the
   drivers are validated with (:mod:`scpipeline.replay.closedloop`), stays on its log until
   switch-on while the driver perceives and decides, and drives from then on. The objective
   is a simulated negative log-likelihood: the truck's speed error from the log from
   switch-on, plus for each episode ``-log`` of the smoothed share of the replicates that
   reproduce its logged go/yield outcome (who enters the conflict area first), plus the
   weak prior. Each subject's search is
   ``scipy.optimize.differential_evolution`` (vectorised, deferred updating, seeded); the
   subjects run in lock-step, so that every generation of every subject is one batched
   rollout of the core. The driver's noise is common random numbers: every candidate of an
   episode sees the same ``replicates`` streams, seeded from the episode id and the seed
   alone (never the replays' own streams), so the objective is a deterministic function of
   the traits and the validation of the replays is not fitted to their own draws. The
   standard errors come from each trait's profile of the objective on a grid (the
   objective is piecewise constant in these traits, so its curvature says nothing; a trait
   whose profile is flat over its range is one the data do not inform).

Only the store's ``episodes`` and ``samples`` are read (never ``driver_truth``); the result
is the ``driver_traits`` table, one part per subject (``identify:<subject>``), so that
re-identifying a subject replaces its rows in one commit.
"""

from __future__ import annotations

import dataclasses
import hashlib
import itertools
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final

import numpy as np
import polars as pl
from scipy import optimize

from scpipeline import __version__
from scpipeline.common import paramfile
from scpipeline.common.parallel import process_pool
from scpipeline.contract import tables
from scpipeline.contract.vocabulary import STOPPED_SPEED_MPS
from scpipeline.core import driver as drv
from scpipeline.core import geometry, rollout, types
from scpipeline.core.params import Params
from scpipeline.replay import drivers, inputs, paramset
from scpipeline.store import Store

__all__ = [
    "DECISION_TRAITS",
    "METHOD",
    "MIN_EPISODES",
    "IdentifySummary",
    "Settings",
    "decision_fit",
    "identify",
    "subject_seed",
    "trace_fit",
]

#: The fewest usable episodes (valid, logged from spawn) a subject is identified from: one
#: per speed-limit block of the paper's protocol.
MIN_EPISODES: Final = 3
METHOD: Final = "trace least squares + CRN differential evolution"
#: The traits searched by simulation, in the order of the search vector.
DECISION_TRAITS: Final = ("tau_detect_s", "rho_s", "g_crit_s", "g_0_s")
#: Most episodes in one rollout of the search (bounds its memory: ~70 kB per episode).
CHUNK_EPISODES: Final = 6000
#: A standard error above this share of the prior's sd: the data do not inform the trait.
INFORMED_SHARE: Final = 0.7
#: The decision traits' profiles: grid points across the bounds, and the rise of the
#: objective (a negative log-likelihood: 0.5 is one standard error) that bounds the interval.
PROFILE_POINTS: Final = 9
PROFILE_RISE: Final = 0.5


@dataclass(frozen=True)
class Settings:
    """How the identification searches (docs/model.md section 8.2).

    ``replicates``: common-random-number streams per episode; ``popsize``, ``maxiter``,
    ``tol``: the differential evolution's (population ``popsize`` x 4 candidates);
    ``speed_sd_mps``: the speed error that costs as much as one effective observation;
    ``outcome_prior``: the pseudo-count added to the replicates that reproduce an episode's
    go/yield outcome and to those that do not (0.5: Jeffreys'), so that the outcome's
    likelihood is never 0; ``keeping_sd``,
    ``yield_sd``: the acceleration residuals' scales (m/s^2) of the trace fits;
    ``episode_delta_sd``: the prior sd of an episode's ``v_des`` about the subject's
    (relative; the plan's episode-to-episode variation, :mod:`scpipeline.synth.plan`)."""

    replicates: int = 6
    popsize: int = 8
    maxiter: int = 12
    tol: float = 0.01
    speed_sd_mps: float = 0.5
    outcome_prior: float = 0.5
    keeping_sd: float = 0.15
    yield_sd: float = 0.05
    episode_delta_sd: float = 0.03


@dataclass(frozen=True)
class IdentifySummary:
    """What :func:`identify` did: the subjects identified, those skipped (with why), the
    rows written and the parameters' hash."""

    subjects: int
    rows: int
    skipped: dict[str, str]
    params_hash: str
    seconds: dict[str, float] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return {
            "subjects": self.subjects,
            "rows": self.rows,
            "skipped": dict(self.skipped),
            "params_hash": self.params_hash,
        }


@dataclass(frozen=True)
class _Subject:
    """One subject's usable episodes, the block (speed limit) of each, and the traits of
    the trace fit: ``fixed`` (B,) per episode, ``values``/``se`` by trait column (block
    traits by ``(column, limit)``)."""

    subject_id: str
    episodes: inputs.LoggedEpisodes
    limits: np.ndarray
    block: np.ndarray
    values: dict[Any, float] = field(default_factory=dict)
    se: dict[Any, float] = field(default_factory=dict)


def subject_seed(seed: int, *parts: str) -> int:
    """A 63-bit seed from the identification's seed and names (episode id, replicate)."""
    key = "/".join(("identify", str(seed), *parts))
    return int.from_bytes(hashlib.sha256(key.encode()).digest()[:8], "little") >> 1


# --------------------------------------------------------------------------------------------
# Stage 1: from the logged trace
# --------------------------------------------------------------------------------------------


def _steps(sub: _Subject, params: Params) -> dict[str, np.ndarray]:
    """Every step ``k >= 1`` of the subject's logged trucks from spawn, flat: the speed and
    distance to the area at ``k - 1``, the acceleration that led to ``k``, the block, the
    speed limit (m/s), the deceleration a yield would need, and whether the step brakes at
    least that hard (a yielding step)."""
    hv = sub.episodes.spawn_logs[1]
    crossing = geometry.paper_crossing(1, params.scenario)
    v_prev, a = hv.v[:, :-1], hv.a[:, 1:]
    d_prev = float(crossing.hv_entry_s[0]) - hv.s[:, :-1]
    ok = hv.valid[:, 1:] & hv.valid[:, :-1]
    d = params.driver
    with np.errstate(divide="ignore", invalid="ignore"):
        need = v_prev**2 / (2 * np.maximum(d_prev - d.stop_margin_m, d.min_stop_distance_m))
    moving = v_prev > STOPPED_SPEED_MPS
    yielding = ok & moving & (d_prev > 0) & (a < 0) & (a <= -need + 1e-3)
    keeping = ok & ~yielding & (moving | (a > 0))
    block = np.broadcast_to(sub.block[:, None], a.shape)
    limit = np.broadcast_to(types.kmh(sub.episodes.speed_limit_kmh)[:, None], a.shape)
    return {
        "v": v_prev,
        "a": a,
        "need": need,
        "block": block,
        "limit": limit,
        "keeping": keeping,
        "yielding": yielding,
    }


def _lsq(
    fun: Callable[[np.ndarray], np.ndarray],
    x0: np.ndarray,
    lo: np.ndarray,
    hi: np.ndarray,
    loss: str,
    f_scale: float,
) -> tuple[np.ndarray, np.ndarray]:
    """A bounded robust least-squares fit and its parameters' standard errors (from the
    Jacobian: the covariance ``(J'J)^-1``)."""
    res = optimize.least_squares(
        fun, x0, bounds=(lo, hi), loss=loss, f_scale=f_scale, method="trf", x_scale="jac"
    )
    jac = np.asarray(res.jac, dtype=float)
    return np.asarray(res.x, dtype=float), np.linalg.pinv(jac.T @ jac)


def trace_fit(sub: _Subject, params: Params, settings: Settings) -> _Subject:
    """Stage 1 (module docstring): ``delta``, each episode's ``v_des`` and each block's
    ``a_run`` from the speed-keeping steps, each block's ``b_yield`` from the yielding
    steps. An episode's ``v_des`` is ``limit (1 + delta + e)``, its own ``e`` with the
    prior ``N(0, settings.episode_delta_sd)`` (the model's episode-to-episode variation)."""
    d, st = params.driver, _steps(sub, params)
    n_b = sub.limits.size
    # Residuals of correlated noise: each step is worth dt / (2 noise_tau) observations.
    w = np.sqrt(params.scenario.dt / (2 * d.noise_tau_s))
    traits = {t.column: t for t in drivers.TRAITS}
    (c_d, sd_d), (c_a, sd_a) = traits["delta"].prior(d), traits["a_run_mps2"].prior(d)
    lo_d, hi_d = traits["delta"].bounds(d)
    lo_a, hi_a = traits["a_run_mps2"].bounds(d)
    keep = st["keeping"]
    n_e = sub.episodes.n
    episode = np.broadcast_to(np.arange(n_e)[:, None], keep.shape)[keep]
    v, a, limit, blk = (st[k][keep] for k in ("v", "a", "limit", "block"))
    sd_e = settings.episode_delta_sd

    def keeping(x: np.ndarray) -> np.ndarray:
        eps, a_run = x[1 : 1 + n_e], x[1 + n_e :]
        upper = np.minimum(d.accel_max, a_run[blk]) if d.run_up_bound else d.accel_max
        pred = np.clip(d.k_v * (limit * (1 + x[0] + eps[episode]) - v), d.accel_min, upper)
        prior = np.concatenate([[(x[0] - c_d) / sd_d], eps / sd_e, (a_run - c_a) / sd_a])
        return np.concatenate([(a - pred) * (w / settings.keeping_sd), prior])

    x0 = np.concatenate([[c_d], np.zeros(n_e), np.full(n_b, c_a)])
    x, cov = _lsq(
        keeping,
        x0,
        np.concatenate([[lo_d], np.full(n_e, -3 * sd_e), np.full(n_b, lo_a)]),
        np.concatenate([[hi_d], np.full(n_e, 3 * sd_e), np.full(n_b, hi_a)]),
        "huber",
        2 * w,
    )
    se = np.sqrt(np.maximum(np.diag(cov), 0.0))
    (c_b, sd_b), (lo_b, hi_b) = traits["b_yield_mps2"].prior(d), traits["b_yield_mps2"].bounds(d)
    yld = st["yielding"]
    ay, need, blk_y = st["a"][yld], st["need"][yld], st["block"][yld]

    def yielding(b: np.ndarray) -> np.ndarray:
        pred = -np.minimum(d.yield_decel_max, np.maximum(b[blk_y], need))
        return np.concatenate([(ay - pred) * (w / settings.yield_sd), (b - c_b) / sd_b])

    b, cov_b = _lsq(
        yielding, np.full(n_b, c_b), np.full(n_b, lo_b), np.full(n_b, hi_b), "cauchy", w
    )
    se_b = np.sqrt(np.maximum(np.diag(cov_b), 0.0))
    values: dict[Any, float] = {"delta": float(x[0])}
    errors: dict[Any, float] = {"delta": min(float(se[0]), sd_d)}
    limits = types.kmh(sub.episodes.speed_limit_kmh.astype(float))
    for e, eid in enumerate(sub.episodes.episode_id):
        # var(delta + e) from the fit's covariance.
        var = cov[0, 0] + cov[1 + e, 1 + e] + 2 * cov[0, 1 + e]
        values[("v_des_mps", eid)] = float(limits[e] * (1 + x[0] + x[1 + e]))
        errors[("v_des_mps", eid)] = float(limits[e] * np.sqrt(max(var, 0.0)))
    for i, lim in enumerate(sub.limits):
        values[("a_run_mps2", float(lim))] = float(x[1 + n_e + i])
        errors[("a_run_mps2", float(lim))] = min(float(se[1 + n_e + i]), sd_a)
        values[("b_yield_mps2", float(lim))] = float(b[i])
        errors[("b_yield_mps2", float(lim))] = min(float(se_b[i]), sd_b)
    return dataclasses.replace(sub, values=values, se=errors)


def _fixed_traits(sub: _Subject, decision: np.ndarray | None = None) -> drv.DriverTraits:
    """The per-episode traits (B,) of the subject: the trace fit's, and the decision traits
    ``decision`` (4,) (default: the values found so far)."""
    ep = sub.episodes
    if decision is None:
        decision = np.array([sub.values[c] for c in DECISION_TRAITS])
    ones = np.ones(ep.n)
    limits = ep.speed_limit_kmh.astype(float)
    return drv.DriverTraits(
        v_des=np.array([sub.values[("v_des_mps", e)] for e in ep.episode_id]),
        tau_detect=ones * decision[0],
        rho=ones * decision[1],
        g_crit=ones * decision[2],
        g_0=ones * decision[3],
        a_run=np.array([sub.values[("a_run_mps2", float(x))] for x in limits]),
        b_yield=np.array([sub.values[("b_yield_mps2", float(x))] for x in limits]),
    )


# --------------------------------------------------------------------------------------------
# Stage 2: the decision traits, by simulation
# --------------------------------------------------------------------------------------------


def _entry_times(log: types.Trajectory, entry: np.ndarray, dt: float) -> np.ndarray:
    """When the logged front bumper first reached the conflict-area entry (s; inf: never)."""
    reached = log.valid & (entry[:, None] - log.s <= 0)
    first = np.argmax(reached, axis=1).astype(float)
    return np.where(reached.any(axis=1), first * dt, np.inf)


class _Evaluator:
    """The objective of candidate decision traits of several subjects, all evaluated in
    batched rollouts of the core (module docstring, stage 2)."""

    def __init__(self, subs: Sequence[_Subject], params: Params, settings: Settings, seed: int):
        self.params, self.settings = params, settings
        base = inputs.LoggedEpisodes.concat(*(s.episodes for s in subs))
        self.base = base
        sizes = np.array([s.episodes.n for s in subs])
        self.first = np.cumsum(sizes) - sizes
        self.sizes = sizes
        self.av_log, self.hv_log = base.spawn_logs
        self.fixed = drv.DriverTraits(
            *(
                np.concatenate(x)
                for x in zip(
                    *(dataclasses.astuple(_fixed_traits(s, np.zeros(4))) for s in subs), strict=True
                )
            )
        )
        r = settings.replicates
        self.seeds = np.array(
            [[subject_seed(seed, e, str(j)) for j in range(r)] for e in base.episode_id],
            dtype=np.int64,
        ).reshape(base.n, r)
        dt = params.scenario.dt
        crossing = geometry.paper_crossing(1, params.scenario)
        t_hv = _entry_times(self.hv_log, np.full(base.n, crossing.hv_entry_s[0]), dt)
        t_av = _entry_times(self.av_log, np.full(base.n, crossing.av_entry_s[0]), dt)
        self.go_log = t_hv < t_av
        # Correlated speed errors: an episode is worth its duration / (2 noise_tau) errors.
        self.lead = np.asarray(base.lead, dtype=np.int64)
        # The speed error counts from switch-on: before it the truck is on its log.
        self.after = np.arange(self.hv_log.valid.shape[1])[None, :] >= self.lead[:, None]
        duration = (self.hv_log.valid & self.after).sum(axis=1) * dt
        self.n_eff = np.maximum(duration / (2 * params.driver.noise_tau_s), 1.0)
        d = params.driver
        traits = {t.column: t for t in drivers.TRAITS}
        self.centre = np.array([traits[c].prior(d)[0] for c in DECISION_TRAITS])
        self.sd = np.array([traits[c].prior(d)[1] for c in DECISION_TRAITS])

    def rows(self, requests: dict[int, np.ndarray]) -> tuple[np.ndarray, np.ndarray, list[int]]:
        """The rollout rows of ``requests`` (subject -> candidates (S, 4)): for each row its
        base episode and its candidate (index into the stacked candidates), and the number
        of candidates of each request, in subject order."""
        eps, cands, counts = [], [], []
        at = 0
        for i in sorted(requests):
            n_c = requests[i].shape[0]
            e = self.first[i] + np.arange(self.sizes[i])
            eps.append(np.tile(e, n_c))
            cands.append(at + np.repeat(np.arange(n_c), e.size))
            counts.append(n_c)
            at += n_c
        return np.concatenate(eps), np.concatenate(cands), counts

    def run(self, ep: np.ndarray, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Rollouts of base episodes ``ep`` with decision traits ``x`` (len(ep), 4), every
        replicate: the mean squared speed error from the log and whether the truck went
        first, each (len(ep), replicates)."""
        r_n = self.settings.replicates
        rows = np.repeat(ep, r_n)
        rep = np.tile(np.arange(r_n), ep.size)
        xs = np.repeat(x, r_n, axis=0)
        mse = np.empty(rows.size)
        go = np.empty(rows.size, dtype=bool)
        for a in range(0, rows.size, CHUNK_EPISODES):
            sl = slice(a, a + CHUNK_EPISODES)
            mse[sl], go[sl] = self._chunk(rows[sl], rep[sl], xs[sl])
        return mse.reshape(ep.size, r_n), go.reshape(ep.size, r_n)

    def _chunk(
        self, rows: np.ndarray, rep: np.ndarray, x: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        p = self.params
        av, hv = self.av_log.take(rows), self.hv_log.take(rows)
        f = self.fixed.take(rows)
        traits = dataclasses.replace(
            f, tau_detect=x[:, 0], rho=x[:, 1], g_crit=x[:, 2], g_0=x[:, 3]
        )
        n = rows.size
        start = types.Start(
            av_s=av.s[:, 0],
            av_v=av.v[:, 0],
            av_a=av.a[:, 0],
            hv_s=hv.s[:, 0],
            hv_v=hv.v[:, 0],
            hv_a=hv.a[:, 0],
            speed_limit_kmh=self.base.speed_limit_kmh[rows],
            switched_on=np.zeros(n, dtype=bool),
        )
        r = rollout.rollout(
            geometry.paper_crossing(n, p.scenario),
            start,
            av=types.FollowLog(av),
            hv=types.ReactiveTruck(
                traits,
                self.seeds[rows, rep],
                follow=hv,
                follow_steps=self.lead[rows],
            ),
            params=p,
            options=types.Options(
                record=False,
                hv_reference=dataclasses.replace(hv, valid=hv.valid & self.after[rows]),
            ),
        )
        assert r.facts is not None and r.hv_speed_sse is not None and r.hv_speed_steps is not None
        mse = r.hv_speed_sse / np.maximum(r.hv_speed_steps, 1)
        t_hv = np.nan_to_num(r.facts.t_enter_hv, nan=np.inf)
        t_av = np.nan_to_num(r.facts.t_enter_av, nan=np.inf)
        return mse, t_hv < t_av

    def costs(self, ep: np.ndarray, mse: np.ndarray, go: np.ndarray) -> np.ndarray:
        """Each row's cost (module docstring): the speed error in effective observations,
        averaged over the replicates, plus the logged outcome's negative log-likelihood,
        ``-log`` of the smoothed share of the replicates that reproduce it. A candidate
        that reproduces the outcome in most streams so beats one that does in a few, and a
        share of 0 costs ``log(replicates / outcome_prior + 2)``, not infinity."""
        s = self.settings
        speed = 0.5 * self.n_eff[ep][:, None] * mse / s.speed_sd_mps**2
        same = (go == self.go_log[ep][:, None]).sum(axis=1)
        share = (same + s.outcome_prior) / (go.shape[1] + 2 * s.outcome_prior)
        return speed.mean(axis=1) - np.log(share)

    def energies(self, requests: dict[int, np.ndarray]) -> dict[int, np.ndarray]:
        """The objective of every candidate of every request (subject -> (S, 4))."""
        ep, cand, counts = self.rows(requests)
        stacked = np.concatenate([requests[i] for i in sorted(requests)])
        mse, go = self.run(ep, stacked[cand])
        per_row = self.costs(ep, mse, go)
        total = np.bincount(cand, weights=per_row, minlength=stacked.shape[0])
        total += 0.5 * (((stacked - self.centre) / self.sd) ** 2).sum(axis=1)
        out, at = {}, 0
        for i, n_c in zip(sorted(requests), counts, strict=True):
            out[i] = total[at : at + n_c]
            at += n_c
        return out


class _LockStep:
    """The subjects' searches in lock-step: each search (a thread) asks for the energies of
    its candidates and waits; once every live search has asked, the last to ask evaluates
    them all in one batch. Every search sees the values it would see alone (each episode's
    rollout depends on that episode only), so the result does not depend on the grouping."""

    def __init__(
        self,
        n: int,
        evaluate: Callable[[dict[int, np.ndarray]], dict[int, np.ndarray]],
        on_round: Callable[[], None] | None,
    ) -> None:
        self._cv = threading.Condition()
        self._live = n
        self._asked: dict[int, np.ndarray] = {}
        self._answers: dict[int, np.ndarray] = {}
        self._error: BaseException | None = None
        self._evaluate, self._on_round = evaluate, on_round

    def ask(self, i: int, x: np.ndarray) -> np.ndarray:
        with self._cv:
            self._asked[i] = x
            self._maybe_run()
            while i not in self._answers and self._error is None:
                self._cv.wait()
            if self._error is not None:
                raise RuntimeError("identify: an evaluation failed") from self._error
            return self._answers.pop(i)

    def leave(self) -> None:
        with self._cv:
            self._live -= 1
            self._maybe_run()

    def _maybe_run(self) -> None:
        if not self._asked or len(self._asked) < self._live:
            return
        asked, self._asked = self._asked, {}
        try:
            self._answers.update(self._evaluate(asked))
        except BaseException as exc:  # every waiting search must learn of it
            self._error = exc
        if self._on_round is not None:
            self._on_round()
        self._cv.notify_all()


def _search(
    ev: _Evaluator, subs: Sequence[_Subject], seed: int, on_round: Callable[[], None] | None
) -> list[np.ndarray]:
    """Each subject's differential evolution over :data:`DECISION_TRAITS`, in lock-step;
    the best candidate of each."""
    s = ev.settings
    d = ev.params.driver
    traits = {t.column: t for t in drivers.TRAITS}
    bounds = [traits[c].bounds(d) for c in DECISION_TRAITS]
    step = _LockStep(len(subs), ev.energies, on_round)
    best: list[np.ndarray | None] = [None] * len(subs)
    errors: list[BaseException] = []

    def run(i: int) -> None:
        try:
            res = optimize.differential_evolution(
                lambda x: step.ask(i, np.asarray(x, dtype=float).T),
                bounds,
                popsize=s.popsize,
                maxiter=s.maxiter,
                tol=s.tol,
                seed=np.random.default_rng(subject_seed(seed, subs[i].subject_id)),
                polish=False,
                x0=ev.centre,
                vectorized=True,
                updating="deferred",
            )
            best[i] = np.asarray(res.x, dtype=float)
        except BaseException as exc:
            errors.append(exc)
        finally:
            step.leave()

    threads = [threading.Thread(target=run, args=(i,), daemon=True) for i in range(len(subs))]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    if errors:
        raise errors[0]
    return [b for b in best if b is not None]


def _uncertainty(
    ev: _Evaluator, subs: Sequence[_Subject], best: Sequence[np.ndarray]
) -> list[dict[str, float]]:
    """Per subject: each decision trait's standard error from its profile on a grid
    (:data:`PROFILE_POINTS` across its bounds, the other traits at the optimum): half the
    span of the grid points whose objective is within :data:`PROFILE_RISE` of the best,
    at least half a grid step (a trait the data do not inform spans its whole range: the
    prior's sd). The objective is piecewise constant in the decision traits (an outcome
    flips or not), so its curvature at the optimum says nothing; its profile does. Also
    the fit's RMS speed error and share of go/yield outcomes reproduced at the optimum."""
    d = ev.params.driver
    traits = {t.column: t for t in drivers.TRAITS}
    grids = [np.linspace(*traits[c].bounds(d), PROFILE_POINTS) for c in DECISION_TRAITS]
    requests = {}
    for i, x in enumerate(best):
        pts = [x]
        for j, grid in enumerate(grids):
            for g in grid:
                y = x.copy()
                y[j] = g
                pts.append(y)
        requests[i] = np.array(pts)
    energies = ev.energies(requests)
    ep, cand, _ = ev.rows({i: requests[i][:1] for i in requests})
    mse, go = ev.run(ep, np.concatenate([requests[i][:1] for i in sorted(requests)])[cand])
    out = []
    for i, x in enumerate(best):
        e = energies[i][1:].reshape(len(DECISION_TRAITS), PROFILE_POINTS)
        row = {}
        for j, (c, grid) in enumerate(zip(DECISION_TRAITS, grids, strict=True)):
            near = np.append(grid[e[j] <= energies[i][0] + PROFILE_RISE], x[j])
            half_step = (grid[1] - grid[0]) / 2
            row[f"{c}_se"] = float(max((near.max() - near.min()) / 2, half_step))
        mine = cand == i
        row["speed_rmse_mps"] = float(np.sqrt(mse[mine].mean()))
        row["go_agreement"] = float((go[mine] == ev.go_log[ep[mine]][:, None]).mean())
        row["objective"] = float(energies[i][0])
        out.append(row)
    return out


def decision_fit(
    subs: Sequence[_Subject],
    params: Params,
    settings: Settings,
    seed: int,
    on_round: Callable[[], None] | None = None,
) -> list[_Subject]:
    """Stage 2 (module docstring) for the subjects ``subs`` (their trace fit done): the
    subjects with their decision traits, standard errors and the fit's error."""
    if not subs:
        return []
    ev = _Evaluator(subs, params, settings, seed)
    best = _search(ev, subs, seed, on_round)
    extra = _uncertainty(ev, subs, best)
    out = []
    for sub, x, more in zip(subs, best, extra, strict=True):
        values = dict(sub.values)
        se = dict(sub.se)
        for c, v in zip(DECISION_TRAITS, x, strict=True):
            values[c] = float(v)
            se[c] = more[f"{c}_se"]
        for key in ("speed_rmse_mps", "go_agreement", "objective"):
            values[key] = more[key]
        out.append(dataclasses.replace(sub, values=values, se=se))
    return out


def _decision_group(args: tuple[list[_Subject], Params, Settings, int]) -> list[_Subject]:
    """:func:`decision_fit` of one group of subjects (in a worker process)."""
    subs, params, settings, seed = args
    return decision_fit(subs, params, settings, seed)


# --------------------------------------------------------------------------------------------
# The command
# --------------------------------------------------------------------------------------------


def _subjects(
    episodes: inputs.LoggedEpisodes, only: Sequence[str] | None
) -> tuple[list[_Subject], dict[str, str]]:
    """The subjects with at least :data:`MIN_EPISODES` usable episodes (a study episode,
    valid, logged from spawn), and why each other one is skipped."""
    sid = np.asarray(episodes.subject_id, dtype=object)
    usable = (
        (sid != "")
        & (np.asarray(episodes.invalid_reason, dtype=object) == "")
        & (episodes.lead > 0)
        & np.array([c is None for c in (episodes.crossings or [None] * episodes.n)])
    )
    names = sorted({str(s) for s in sid if s != ""})
    if only is not None:
        unknown = sorted(set(only) - set(names))
        if unknown:
            raise ValueError(f"no logged episodes of subject(s) {', '.join(unknown)} in the store")
        names = [s for s in names if s in set(only)]
    subs, skipped = [], {}
    for name in names:
        idx = np.flatnonzero(usable & (sid == name))
        if idx.size < MIN_EPISODES:
            skipped[name] = (
                f"subject {name}: {idx.size} usable episode(s), at least {MIN_EPISODES} needed; "
                "not identified"
            )
            continue
        ep = episodes.subset(idx)
        limits = np.unique(ep.speed_limit_kmh.astype(float))
        block = np.searchsorted(limits, ep.speed_limit_kmh.astype(float))
        subs.append(_Subject(name, ep, limits, block))
    return subs, skipped


def _rows(sub: _Subject, params: Params, phash: str) -> pl.DataFrame:
    """The ``driver_traits`` rows of an identified subject, one per usable episode: the
    subject's traits, the episode's ``v_des`` and its block's ``a_run`` and ``b_yield``."""
    informed = []
    for tr in drivers.TRAITS:
        sd = tr.prior(params.driver)[1]
        keys = [tr.column] if tr.level == "subject" else [(tr.column, float(x)) for x in sub.limits]
        if min(sub.se[k] for k in keys) < INFORMED_SHARE * sd:
            informed.append(tr.column)
    rows = []
    ep = sub.episodes
    for e, eid in enumerate(ep.episode_id):
        lim = float(ep.speed_limit_kmh[e])
        row: dict[str, Any] = {
            "subject_id": sub.subject_id,
            "episode_id": eid,
            "speed_limit_kmh": lim,
            "v_des_mps": sub.values[("v_des_mps", eid)],
            "v_des_mps_se": sub.se[("v_des_mps", eid)],
        }
        for tr in drivers.TRAITS:
            key: Any = tr.column if tr.level == "subject" else (tr.column, lim)
            row[tr.column] = sub.values[key]
            row[f"{tr.column}_se"] = sub.se[key]
        row.update(
            identified=",".join(informed),
            speed_rmse_mps=sub.values["speed_rmse_mps"],
            go_agreement=sub.values["go_agreement"],
            objective=sub.values["objective"],
            episodes=ep.n,
            block_episodes=int(np.count_nonzero(ep.speed_limit_kmh == lim)),
            method=METHOD,
            params_hash=phash,
            version=__version__,
        )
        rows.append(row)
    return tables.table("driver_traits").frame(rows)


def _fit_all(
    subs: list[_Subject],
    params: Params,
    settings: Settings,
    seed: int,
    workers: int,
    progress: Callable[[str, int, int], None] | None,
) -> list[_Subject]:
    """Stage 2 of every subject: ``workers`` groups of subjects, the first run here (its
    rounds are the progress shown), the others in worker processes."""
    n_groups = max(1, min(workers, len(subs)))
    edges = np.linspace(0, len(subs), n_groups + 1).round().astype(int)
    groups = [subs[a:b] for a, b in itertools.pairwise(edges)]
    total = settings.maxiter + 2
    done = 0

    def on_round() -> None:
        nonlocal done
        done += 1
        if progress:
            progress("identify", min(done, total), total)

    if n_groups == 1:
        out = decision_fit(groups[0], params, settings, seed, on_round)
    else:
        with process_pool(n_groups - 1) as pool:
            others = pool.map(_decision_group, [(g, params, settings, seed) for g in groups[1:]])
            first = decision_fit(groups[0], params, settings, seed, on_round)
            out = first + [s for g in others for s in g]
    if progress:
        progress("identify", total, total)
    return out


def identify(
    store_dir: Path | str,
    *,
    params: Params | None = None,
    workers: int = 1,
    seed: int = 0,
    subjects: Sequence[str] | None = None,
    settings: Settings | None = None,
    progress: Callable[[str, int, int], None] | None = None,
    say: Callable[[str], None] | None = None,
) -> IdentifySummary:
    """Identify the truck driver of every subject of the store (or of ``subjects``) and
    store it in ``driver_traits`` (module docstring). Deterministic for a seed, whatever
    ``workers``. A subject with fewer than :data:`MIN_EPISODES` usable episodes is told
    (``say``) and gets no row (an earlier one is removed); ``ValueError`` if no subject
    can be identified. ``params``: the parameter set (default: the store's recorded set,
    :func:`scpipeline.replay.paramset.choose`, as ``scpipe replay`` uses: the population's
    ranges are the search's bounds and priors)."""
    import time

    settings = settings or Settings()
    store = Store(store_dir)
    snap = store.snapshot()
    params = params or paramset.choose(snap).params
    t0 = time.perf_counter()
    episodes = inputs.load_episodes(snap, params)
    subs, skipped = _subjects(episodes, subjects)
    for name, msg in skipped.items():
        if say:
            say(msg)
        # A subject that can no longer be identified keeps no earlier row.
        store.remove_part(f"identify:{name}", missing_ok=True)
    if not subs:
        raise ValueError(
            f"store {store_dir}: no subject has {MIN_EPISODES} usable logged episodes "
            "(study episodes, valid, logged from spawn) to identify a driver from"
        )
    seconds = {"load": time.perf_counter() - t0}
    t0 = time.perf_counter()
    subs = [trace_fit(s, params, settings) for s in subs]
    seconds["trace"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    subs = _fit_all(subs, params, settings, seed, workers, progress)
    seconds["search"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    phash = paramfile.params_hash(params)
    entry = {"kind": "identify", "params_hash": phash, "version": __version__, "seed": seed}
    n_rows = 0
    for sub in subs:
        frame = _rows(sub, params, phash)
        store.write_part(f"identify:{sub.subject_id}", {"driver_traits": frame}, entry)
        n_rows += frame.height
    seconds["write"] = time.perf_counter() - t0
    return IdentifySummary(len(subs), n_rows, skipped, phash, seconds)
