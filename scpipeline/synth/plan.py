"""The plan of a synthetic study: its schedule, its subjects and every per-episode draw.

The paper's study is the template: every subject drives one session of 9 interactions
(3 algorithms x speed limits 20, 45 and 70 km/h). The blocks follow the paper's order
(Lowspd, Midspd, Highspd); within a block the algorithm order is counterbalanced across
subjects (the six permutations of sc, nosc, rss, shifted by subject and block).

Per-episode desired speed: ``v_des = limit * (1 + delta_subject + N(0, 0.03))`` (a small
block-to-block variation around the subject's overspeed tendency), except in the
interactions driven too fast: in a block whose limit is at most
``driver.speeding_limit_max_kmh``, each interaction is, with probability
``driver.speeding_p``, driven at ``limit + U`` km/h, ``U`` uniform in
``driver.speeding_kmh`` (docs/model.md section 8; both draws come from a stream of their own,
made for every interaction whatever ``speeding_p``, so that the other draws keep their
values and a larger ``speeding_p`` only adds speeding interactions); the free-driving time
before spawn (``compact``: 20 s; ``full``: 180-300 s); the reactive driver's seed; the
subject's run-up acceleration and yielding deceleration in the block and the seed of the
run-up's throttle noise. :func:`draw` draws a plan; :func:`spawn_approach` and
:func:`driver_traits` give the truck's approach to spawn and the driver's traits of every
episode, so that ``scpipe simulate`` and the population fit (:mod:`scpipeline.explore.
fit_study`) simulate the same studies.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np
import pandas as pd

from scpipeline.contract import vocabulary
from scpipeline.core import driver as drv
from scpipeline.core.params import Params
from scpipeline.synth import approach, population

__all__ = [
    "PROTOCOLS",
    "Plan",
    "check_protocol",
    "draw",
    "driver_traits",
    "episode_ids",
    "session_id",
    "spawn_approach",
]

PROTOCOLS = ("compact", "full")


@dataclass(frozen=True)
class Plan:
    """The schedule and the per-episode draws of a study (B = subjects x 9), in plan order
    (subject by subject, each in session order)."""

    subjects: list[population.Subject]
    #: Per episode: the subject (index into ``subjects``), the episode's place in its
    #: session, the algorithm and the speed limit (km/h).
    subject_idx: np.ndarray
    episode_index: np.ndarray
    algorithm: np.ndarray
    limit_kmh: np.ndarray
    #: Per episode: the truck driver's desired speed (m/s), the free-driving time before
    #: spawn (s) and the reactive driver's seed.
    v_des: np.ndarray
    free_s: np.ndarray
    seeds: np.ndarray
    #: Per episode: the subject's run-up acceleration and yielding deceleration in the
    #: block (m/s^2), and the seed of the run-up's throttle noise.
    a_run: np.ndarray
    b_yield: np.ndarray
    run_up_seeds: np.ndarray
    #: Per episode: the interaction is driven over the limit (``driver.speeding_p``).
    speeding: np.ndarray

    @property
    def n(self) -> int:
        """The number of episodes."""
        return int(self.v_des.size)

    def session(self, i: int) -> list[int]:
        """The episodes of subject ``i``'s session, in session order."""
        js = [int(j) for j in np.flatnonzero(self.subject_idx == i)]
        js.sort(key=lambda j: int(self.episode_index[j]))
        return js


def check_protocol(protocol: str) -> None:
    """Refuse a protocol that is not one of :data:`PROTOCOLS`."""
    if protocol not in PROTOCOLS:
        raise ValueError(f"unknown protocol {protocol!r} (expected compact or full)")


def draw(n_subjects: int, seed: int, protocol: str, params: Params) -> Plan:
    """The plan of a study of ``n_subjects`` drawn from ``seed`` (``protocol``: one of
    :data:`PROTOCOLS`), the driver ranges and population of ``params``."""
    check_protocol(protocol)
    root = np.random.SeedSequence(seed)
    # Streams 0-2 as before; 3 and 4 (block traits, run-up noise) and 5 (speeding) were
    # added later and leave the first ones, and so every earlier draw, unchanged.
    pop_seq, plan_seq, ep_seq, block_seq, run_up_seq, speed_seq = root.spawn(6)
    ranges = population.DriverRanges.from_params(params.driver)
    subjects = population.draw_population(
        np.random.default_rng(pop_seq),
        n_subjects,
        ranges,
    )
    n_blocks = len(vocabulary.SPEED_LIMITS_KMH)
    a_run, b_yield = population.draw_block_traits(
        np.random.default_rng(block_seq), n_subjects, n_blocks, ranges
    )
    rng = np.random.default_rng(plan_seq)
    perms = list(itertools.permutations(vocabulary.ALGORITHMS))
    subj, idx, alg, lim, blk = [], [], [], [], []
    for i in range(n_subjects):
        k = 0
        for b, limit in enumerate(vocabulary.SPEED_LIMITS_KMH):
            for a in perms[(i + 2 * b) % len(perms)]:
                subj.append(i)
                idx.append(k)
                alg.append(a)
                lim.append(limit)
                blk.append(b)
                k += 1
    n = len(subj)
    subj_a = np.array(subj)
    delta = np.array([subjects[i].overspeed_tendency for i in subj]) + rng.normal(0, 0.03, n)
    limit_a = np.array(lim)
    free = np.full(n, 20.0) if protocol == "compact" else np.round(rng.uniform(180, 300, n), 0)
    seeds = np.array([int(s.generate_state(1)[0]) for s in ep_seq.spawn(n)], dtype=np.int64)
    run_up_seeds = run_up_seq.generate_state(n, np.uint64).view(np.int64)
    block = np.array(blk)
    speeding, v_fast = _speeding(np.random.default_rng(speed_seq), limit_a, params)
    return Plan(
        subjects=subjects,
        subject_idx=subj_a,
        episode_index=np.array(idx),
        algorithm=np.array(alg),
        limit_kmh=limit_a,
        v_des=np.where(speeding, v_fast, limit_a / 3.6 * (1 + delta)),
        free_s=free,
        seeds=seeds,
        a_run=a_run[subj_a, block],
        b_yield=b_yield[subj_a, block],
        run_up_seeds=run_up_seeds,
        speeding=speeding,
    )


def _speeding(
    rng: np.random.Generator, limit_kmh: np.ndarray, params: Params
) -> tuple[np.ndarray, np.ndarray]:
    """Which interactions are driven over the limit and their desired speed (m/s), (B,):
    both draws are made for every interaction (module docstring)."""
    d = params.driver
    n = limit_kmh.size
    u = rng.random(n)
    excess = rng.uniform(d.speeding_kmh[0], d.speeding_kmh[1], n)
    speeding = (limit_kmh <= d.speeding_limit_max_kmh) & (u < d.speeding_p)
    return speeding, (limit_kmh + excess) / 3.6


def spawn_approach(plan: Plan, params: Params, *, record: bool = False) -> approach.Approach:
    """Every episode's approach to its spawn point (``params.study.approach``;
    :mod:`scpipeline.synth.approach`). With ``record`` the traces for the logs; a run-up
    shorter than the episode's free-driving time is preceded by the truck standing."""
    if params.study.approach == "timed":
        return approach.timed(plan.v_des, plan.free_s, plan.seeds, params, record=record)
    out = approach.run_up(plan.v_des, plan.a_run, plan.run_up_seeds, params, record=record)
    if not record:
        return out
    assert out.speeds is not None and out.accels is not None
    idle = np.maximum(np.round(plan.free_s / params.scenario.dt).astype(int), 0)
    speeds, accels = [], []
    for v, a, m in zip(out.speeds, out.accels, idle, strict=True):
        pad = max(int(m) - (v.size - 1), 0)
        speeds.append(np.concatenate([np.zeros(pad), v]))
        accels.append(np.concatenate([np.zeros(pad), a]))
    return approach.Approach(out.v, out.a, speeds, accels)


def driver_traits(plan: Plan) -> drv.DriverTraits:
    """The reactive truck driver's traits of every episode (B,): the subject's, with the
    block's ``a_run`` and ``b_yield``."""
    s = plan.subjects
    return drv.DriverTraits(
        v_des=plan.v_des,
        tau_detect=np.array([s[i].tau_detect_s for i in plan.subject_idx]),
        rho=np.array([s[i].rho_s for i in plan.subject_idx]),
        g_crit=np.array([s[i].g_crit_s for i in plan.subject_idx]),
        g_0=np.array([s[i].g_0_s for i in plan.subject_idx]),
        a_run=plan.a_run,
        b_yield=plan.b_yield,
    )


def session_id(subject: population.Subject) -> str:
    """The recording (session) of a subject: ``session-<subject id>``."""
    return f"session-{subject.subject_id}"


def episode_ids(plan: Plan) -> pd.DataFrame:
    """The identification columns of every episode of the study, in plan order."""
    sessions = [session_id(plan.subjects[i]) for i in plan.subject_idx]
    index = plan.episode_index
    return pd.DataFrame(
        {
            "episode_id": [f"{s}/{int(k):02d}" for s, k in zip(sessions, index, strict=True)],
            "session_id": sessions,
            "subject_id": [plan.subjects[i].subject_id for i in plan.subject_idx],
            "episode_index": plan.episode_index,
            "algorithm": plan.algorithm,
            "speed_limit_kmh": plan.limit_kmh,
        }
    )
