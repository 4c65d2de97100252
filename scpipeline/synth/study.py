"""A synthetic study written as real logs (`scpipe simulate`): the demo data.

The study's schedule, subjects and per-episode draws are its plan
(:mod:`scpipeline.synth.plan`); the log messages of a session are built by
:mod:`scpipeline.synth.messages`. This module runs the study and writes its files.

Per interaction (docs/model.md section 7): the truck's approach alone
(:mod:`scpipeline.synth.approach`; ``study.approach``): with ``run_up`` it starts at rest
``study.run_up_m`` before spawn and accelerates by speed keeping bounded by its ``a_run``
(standing first when the run-up is shorter than the free-driving time, compact: 20 s; full:
180-300 s); with ``timed`` it drives from rest for that time with the speed-keeping model of
docs/model.md section 8; either way ending at spawn (HV 120 m from the conflict area;
the AV appears 120 m away with the truck's speed);
the algorithm switches on at 100 m; the interaction ends when a vehicle reaches the conflict
area; the log goes on 6 s; then a 30 s questionnaire pause with no messages. The whole
study's interactions run as ONE batch of the core's rollout with the reactive truck driver
(per-subject traits from :mod:`scpipeline.synth.population`, a per-episode seed), so the
synthetic data are produced by the same core that replays them. Interactions fail
naturally when the truck exceeds the limit by more than 15 km/h.

EEG (Fz, Cz, 250 Hz) follows a strain signal (:mod:`scpipeline.synth.messages`): 0.1 while
driving freely; during an interaction ``0.15 + 0.45 danger + 0.25 exp(-max(TTA, 0)/1.5) +
0.15 min(switches, 3)/3 + 0.2 (AV braking > 2 m/s^2)``, times the subject's sensitivity,
clipped to [0, 1]; it decays back to 0.1 with a 4 s time constant after the end.

Files: ``<session>.mcap`` etc. (see :func:`scpipeline.synth.writers.output_path`),
``ratings.csv``, ``subjects.csv`` and ``truth.parquet`` (the simulator's own per-episode
outcomes, for tests only: the pipeline never reads it). The sessions are written by
``workers`` processes, the same files whatever their number.
"""

from __future__ import annotations

import contextlib
import dataclasses
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from scpipeline.common import paramfile
from scpipeline.common.parallel import process_pool
from scpipeline.contract import logschema as schema
from scpipeline.contract import vocabulary
from scpipeline.core import batch, geometry, metrics, rollout, scenario, types
from scpipeline.core.params import Params
from scpipeline.synth import csvfiles, messages, population, ratings, writers
from scpipeline.synth import plan as study_plan
from scpipeline.synth.writers import Message

__all__ = ["StudyFiles", "session_metadata", "simulate_study"]


@dataclass(frozen=True)
class StudyFiles:
    """What :func:`simulate_study` wrote."""

    out_dir: Path
    recordings: dict[str, list[Path]]
    ratings: Path
    subjects: Path
    truth: Path
    n_episodes: int
    sizes: dict[str, int] = field(default_factory=dict)


def _strain(out: metrics.Outcomes, sensitivity: np.ndarray) -> np.ndarray:
    v = out.values
    tta = np.where(out.valid["tta_s"], v["tta_s"], 5.0)
    base = (
        0.15
        + 0.45 * v["danger"].astype(float)
        + 0.25 * np.exp(-np.maximum(tta, 0.0) / 1.5) * (tta >= 0)
        + 0.15 * np.minimum(v["decision_switches"], 3) / 3
        + 0.2 * (v["av_peak_decel_mps2"] > 2.0)
    )
    return np.clip(base * sensitivity, 0.0, 1.0)


def _experience(ids: pd.DataFrame, out: metrics.Outcomes) -> pd.DataFrame:
    v, ok = out.values, out.valid

    def masked(name: str) -> np.ndarray:
        return np.where(ok[name], v[name].astype(float), np.nan)

    return ids.assign(
        failed=v["failed"].astype(bool),
        danger=v["danger"].astype(bool),
        collision=v["collision"].astype(bool),
        full_stop=v["full_stop"].astype(bool),
        leader=v["leader"].astype(str),
        tta_s=masked("tta_s"),
        pet_s=masked("pet_s"),
        av_peak_decel_mps2=masked("av_peak_decel_mps2"),
        hv_peak_decel_mps2=masked("hv_peak_decel_mps2"),
        decision_switches=v["decision_switches"].astype(int),
        min_visibility=masked("f_min"),
        late_seen_s=masked("late_seen_s"),
        av_yielded=v["av_yielded"].astype(bool),
    )


def session_metadata(params: Params) -> dict[str, str]:
    """The ``scpipe`` metadata record of a simulated session: the study's whole parameter
    tree as TOML (``params_toml``) and the population's name (``population``)."""
    return {"params_toml": paramfile.dumps(params), "population": params.population.name}


def simulate_study(
    out_dir: Path,
    *,
    n_subjects: int = 24,
    seed: int = 0,
    formats: Sequence[str] = ("mcap",),
    protocol: str = "compact",
    workers: int = 1,
    params: Params | None = None,
    progress: Callable[[str, int, int], None] | None = None,
) -> StudyFiles:
    """Simulate a whole study and write it as real logs into ``out_dir`` (must not exist
    or be empty). Deterministic for a seed and parameters, whatever ``workers``."""
    params = params or Params()
    _check_request(out_dir, n_subjects, formats, protocol)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)

    schedule = study_plan.draw(n_subjects, seed, protocol, params)
    way = study_plan.spawn_approach(schedule, params, record=True)
    assert way.speeds is not None and way.accels is not None
    free = (way.speeds, way.accels)
    runs = _interactions(schedule, free, params)
    ids = study_plan.episode_ids(schedule)
    strain, truth_path = _write_truth(out_dir, schedule, ids, runs)
    ratings_path, subjects_path = _write_questionnaires(out_dir, schedule, ids, runs, seed)
    sessions = _sessions(schedule, runs, free, strain, params, progress)
    recordings = _write_sessions(out_dir, sessions, params, formats, workers, progress)
    sizes = {f: sum(_size(p) for p in ps) for f, ps in recordings.items()}
    n = schedule.n
    return StudyFiles(out_dir, recordings, ratings_path, subjects_path, truth_path, n, sizes)


def _check_request(out_dir: Path, n_subjects: int, formats: Sequence[str], protocol: str) -> None:
    for fmt in formats:
        if fmt not in schema.FORMATS:
            raise ValueError(f"unknown format {fmt!r} (expected one of {schema.FORMATS})")
    study_plan.check_protocol(protocol)
    if n_subjects < 1:
        raise ValueError("--subjects must be at least 1")
    out_dir = Path(out_dir)
    if out_dir.exists() and any(out_dir.iterdir()):
        raise FileExistsError(f"{out_dir} exists and is not empty")


@dataclass(frozen=True)
class _Run:
    """One algorithm's batch: the study's episodes ``sel``, their rollout and outcomes."""

    sel: np.ndarray
    rollout: types.Rollout
    outcomes: metrics.Outcomes


def _interactions(
    schedule: study_plan.Plan, free: tuple[list[np.ndarray], list[np.ndarray]], params: Params
) -> list[_Run]:
    """Every interaction of the study with the reactive truck driver, one batch per
    algorithm (the decider differs), from the end of each episode's free drive."""
    v0_kmh = np.array([v[-1] for v in free[0]]) * 3.6
    crossing, start = scenario.paper_start(v0_kmh, schedule.limit_kmh, params)
    traits = study_plan.driver_traits(schedule)
    # The AV starts at the truck's speed; its v_max is the block's limit.
    start = dataclasses.replace(
        start, hv_a=np.array([a[-1] for a in free[1]]), speed_limit_kmh=schedule.limit_kmh
    )
    runs = []
    for alg in vocabulary.ALGORITHMS:
        sel = np.flatnonzero(schedule.algorithm == alg)
        sub = crossing.take(sel)
        st = batch.take(start, sel)
        r = rollout.rollout(
            sub,
            st,
            av=types.Decide(alg),
            hv=types.ReactiveTruck(traits.take(sel), schedule.seeds[sel]),
            params=params,
            options=types.Options(record_decisions=True),
        )
        runs.append(_Run(sel, r, metrics.compute(r, sub, params, st.speed_limit_kmh)))
    return runs


#: The driver's traits in ``truth.parquet``: column -> field of ``DriverTraits``
#: (the columns of the store's ``driver_truth``).
TRUTH_DRIVER = {
    "v_des_mps": "v_des",
    "tau_detect_s": "tau_detect",
    "rho_s": "rho",
    "g_crit_s": "g_crit",
    "g_0_s": "g_0",
    "a_run_mps2": "a_run",
    "b_yield_mps2": "b_yield",
}


def _write_truth(
    out_dir: Path, schedule: study_plan.Plan, ids: pd.DataFrame, runs: list[_Run]
) -> tuple[np.ndarray, Path]:
    """``truth.parquet`` (the simulator's own outcomes, and its truck driver's traits and
    seed: :data:`TRUTH_DRIVER`) and each episode's EEG strain."""
    n = len(ids)
    truth = ids.copy()
    traits = study_plan.driver_traits(schedule)
    for column, name in TRUTH_DRIVER.items():
        truth[column] = getattr(traits, name)
    truth["seed"] = schedule.seeds
    sensitivity = np.array([schedule.subjects[i].sensitivity for i in schedule.subject_idx])
    strain = np.zeros(n)
    for run in runs:
        sel, out = run.sel, run.outcomes
        for name, vals in out.values.items():
            if name not in truth:
                truth[name] = pd.Series([None] * n, dtype=object)
            truth.loc[sel, name] = pd.Series(list(vals), index=sel, dtype=object)
            truth.loc[sel, f"{name}_valid"] = out.valid[name]
        truth.loc[sel, "speed_bin"] = out.speed_bin
        strain[sel] = _strain(out, sensitivity[sel])
    truth["strain"] = strain
    truth = _typed(truth)
    truth_path = out_dir / "truth.parquet"
    truth.to_parquet(truth_path, index=False)
    return strain, truth_path


def _write_questionnaires(
    out_dir: Path, schedule: study_plan.Plan, ids: pd.DataFrame, runs: list[_Run], seed: int
) -> tuple[Path, Path]:
    """``ratings.csv`` (from each interaction's experience) and ``subjects.csv``."""
    parts = [_experience(ids.iloc[r.sel].reset_index(drop=True), r.outcomes) for r in runs]
    experience = pd.concat(parts).sort_values("episode_id").reset_index(drop=True)
    rng_q = np.random.default_rng(np.random.SeedSequence([seed, 7]))
    subjects = {x.subject_id: x for x in schedule.subjects}
    rated = ratings.rate_interactions(experience, subjects, rng_q)
    ratings_path = out_dir / "ratings.csv"
    csvfiles.write_ratings_csv(rated, ratings_path)
    subj_df = population.subjects_frame(schedule.subjects, np.random.default_rng([seed, 8]))
    subjects_path = out_dir / "subjects.csv"
    csvfiles.write_subjects_csv(subj_df, subjects_path)
    return ratings_path, subjects_path


def _sessions(
    schedule: study_plan.Plan,
    runs: list[_Run],
    free: tuple[list[np.ndarray], list[np.ndarray]],
    strain: np.ndarray,
    params: Params,
    progress: Callable[[str, int, int], None] | None,
) -> list[tuple[str, list[Message]]]:
    """Every subject's session: its id and its messages (:mod:`scpipeline.synth.messages`),
    from the episodes' free drives, rollouts and strain levels."""
    where: dict[int, tuple[types.Rollout, int]] = {}
    for run in runs:
        for row, j in enumerate(run.sel):
            where[int(j)] = (run.rollout, row)
    one = geometry.paper_crossing(1, params.scenario)  # every episode's crossing
    out = []
    for i, subj in enumerate(schedule.subjects):
        js = schedule.session(i)
        session_id = study_plan.session_id(subj)
        episodes = []
        for j in js:
            r, row = where[j]
            seed_j = int(schedule.seeds[j])
            event = {
                "session_id": session_id,
                "subject_id": subj.subject_id,
                "episode_index": int(schedule.episode_index[j]),
                "algorithm": str(schedule.algorithm[j]),
                "speed_limit_kmh": float(schedule.limit_kmh[j]),
            }
            gain = float(np.exp(np.random.default_rng([seed_j, 3]).normal(0, 0.15)))
            episodes.append(
                messages.EpisodeLog(event, free[0][j], free[1][j], r, row, strain[j], gain)
            )
        rng = np.random.default_rng([int(schedule.seeds[js[0]]), 2])
        out.append((session_id, messages.session_messages(episodes, one, params, rng)))
        if progress:
            progress("simulate", i + 1, len(schedule.subjects))
    return out


def _write_session(
    args: tuple[Path, str, tuple[str, ...], list[Message], dict[str, str]],
) -> dict[str, Path]:
    """One session's recording in every format."""
    out_dir, session_id, formats, msgs, meta = args
    written: dict[str, Path] = {}
    for fmt in formats:
        path = writers.output_path(out_dir / session_id, fmt)
        written[fmt] = writers.write_recording(path, fmt, msgs, profile_metadata=meta)
    return written


def _write_sessions(
    out_dir: Path,
    sessions: list[tuple[str, list[Message]]],
    params: Params,
    formats: Sequence[str],
    workers: int,
    progress: Callable[[str, int, int], None] | None,
) -> dict[str, list[Path]]:
    """One recording per session in every format, written by ``workers`` processes."""
    meta = session_metadata(params)
    jobs = [(out_dir, sid, tuple(formats), msgs, meta) for sid, msgs in sessions]
    recordings: dict[str, list[Path]] = {f: [] for f in formats}
    with contextlib.ExitStack() as stack:
        pool = stack.enter_context(process_pool(workers)) if workers > 1 else None
        written = pool.map(_write_session, jobs) if pool is not None else map(_write_session, jobs)
        for done, files in enumerate(written, start=1):
            for f, path in files.items():
                recordings[f].append(path)
            if progress:
                progress("write", done, len(jobs))
    return recordings


def _typed(df: pd.DataFrame) -> pd.DataFrame:
    """Object columns of metric values to proper dtypes (bool / float / str)."""
    for col in df.columns:
        if df[col].dtype == object:
            vals = df[col].dropna()
            if len(vals) and all(isinstance(v, bool | np.bool_) for v in vals):
                df[col] = df[col].astype(bool)
            elif len(vals) and all(isinstance(v, int | float | np.number) for v in vals):
                df[col] = df[col].astype(float)
            else:
                df[col] = df[col].astype(str)
    return df


def _size(p: Path) -> int:
    if p.is_dir():
        return sum(f.stat().st_size for f in p.rglob("*") if f.is_file())
    return p.stat().st_size
