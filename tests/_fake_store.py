"""A small, realistic store for report tests (and a fallback demo fixture).

24 subjects x 9 episodes (3 algorithms x 3 speed limits, 20/45/70 km/h), simple but
self-consistent kinematics (samples, decisions, outcomes computed from the trajectories),
ratings with a known algorithm effect (sc > rss > nosc on the positive items, reversed on the
negative items), Group A/B, EEG band power with an algorithm effect, replays under every
algorithm x HV mode (a few invalid), and a quarantine table. Deterministic for a seed.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import polars as pl

from scpipeline.contract import outcomes, questionnaire, tables, vocabulary
from scpipeline.core import metrics, params
from scpipeline.store import Store

if TYPE_CHECKING:
    from scpipeline.report import build

#: Known effect on the positive items (points on 0-10) relative to nosc.
RATING_EFFECT = {"sc": 1.5, "rss": 0.8, "nosc": 0.0}
DT = 0.1
#: What :func:`case_file` writes before the episode id: an MCAP file's magic.
CASE_FILE_BYTES = b"\x89MCAP0\r\n"


@dataclass(frozen=True)
class FakeReport:
    """A built report of a fake store and the progress calls of its build."""

    result: build.ReportResult
    progress: tuple[tuple[str, int, int], ...]  # (stage, done, total) as called


def case_file(episode_id: str, folder: Path) -> Path:
    """Stands in for the MCAP writer of ``scpipe report --mcap-cases`` (a report's
    ``case_files``): a file named after the episode in ``folder`` (created), holding
    :data:`CASE_FILE_BYTES` and the episode id."""
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"{re.sub(r'[^A-Za-z0-9._-]', '_', episode_id)}.mcap"
    path.write_bytes(CASE_FILE_BYTES + episode_id.encode())
    return path


def build_fake_report(store: Path, out: Path) -> FakeReport:
    """The full report of ``store`` in ``out``, with :func:`case_file` for its cases."""
    from scpipeline.report import build  # the report's imports only where it is built

    calls: list[tuple[str, int, int]] = []
    result = build.build_report(
        store, out, case_files=case_file, progress=lambda *a: calls.append(a)
    )
    return FakeReport(result, tuple(calls))


def _bin(v_kmh: float) -> str:
    """The speed bin the tool gives this initial speed (default parameters)."""
    return str(metrics.speed_bin(np.array([v_kmh]), params.Params())[0])


def _episode(
    rng: np.random.Generator, alg: str, limit: float
) -> tuple[dict[str, Any], dict[str, np.ndarray], list[dict[str, Any]]]:
    """Outcomes, samples (arrays) and decisions of one simulated interaction."""
    v0 = float(np.clip(rng.normal(limit * 0.95, 6.0), 12.0, 69.0)) / 3.6
    av_d0 = 100.0 + rng.normal(0.0, 8.0)
    hv_d0 = 100.0
    decel = {"sc": -1.2, "nosc": -0.3, "rss": -2.2}[alg] + rng.normal(0.0, 0.5)
    t_dec = rng.uniform(0.5, 4.0)
    n = int(30.0 / DT)
    t = np.arange(-10, n) * DT
    av_v, hv_v = np.empty(t.size), np.empty(t.size)
    av_a, hv_a = np.zeros(t.size), np.zeros(t.size)
    av_s, hv_s = np.empty(t.size), np.empty(t.size)
    av_v[0] = hv_v[0] = v0
    av_s[0], hv_s[0] = av_d0 + v0 * 1.0, hv_d0 + v0 * 1.0
    hv_acc = rng.normal(0.12, 0.05)
    cmd = np.zeros(t.size)
    for k in range(1, t.size):
        a = decel if t[k] >= t_dec else (0.0 if t[k] < 0 else 0.3)
        cmd[k] = a
        av_a[k] = a if av_v[k - 1] > 0 else 0.0
        hv_a[k] = hv_acc
        av_v[k] = max(av_v[k - 1] + av_a[k] * DT, 0.0)
        hv_v[k] = max(hv_v[k - 1] + hv_a[k] * DT, 0.0)
        av_s[k] = av_s[k - 1] - av_v[k] * DT
        hv_s[k] = hv_s[k - 1] - hv_v[k] * DT
    end = np.flatnonzero((av_s <= 0) | (hv_s <= 0))
    k_end = int(end[0]) if end.size else t.size - 1
    ended = bool(end.size)
    keep = slice(0, min(t.size, k_end + 40))
    av_first = bool(av_s[k_end] <= 0 and (hv_s[k_end] > 0 or av_s[k_end] <= hv_s[k_end]))
    leader = ("av" if av_first else "hv") if ended else "none"
    lag_L = float(max(hv_s[k_end] if av_first else av_s[k_end], 0.0))
    lag_v = float(hv_v[k_end] if av_first else av_v[k_end])
    full_stop = lag_v < 0.1
    tta = -1.0 if full_stop else lag_L / lag_v
    aeb = bool(rng.random() < {"sc": 0.03, "nosc": 0.1, "rss": 0.05}[alg] * (limit / 45.0))
    danger = aeb or (0.0 <= tta < 0.83)
    f = np.clip(1.0 - np.exp(-np.abs(av_s - hv_s * 0.8) / 15.0), 0.0, 1.0)
    blind = (np.abs(av_s - hv_s * 0.8) < 6.0) & (av_s > 0)
    f = np.where(blind, 0.0, f)
    speed_kmh = v0 * 3.6
    out: dict[str, Any] = {name: None for name in outcomes.METRIC_NAMES}
    out.update(
        initial_speed_kmh=speed_kmh,
        leader=leader,
        tta_s=tta,
        full_stop=full_stop,
        lag_distance_m=lag_L,
        lag_speed_mps=lag_v,
        aeb=aeb,
        danger=danger,
        failed=bool(rng.random() < 0.04),
        pet_s=float(abs(rng.normal(2.0, 1.0))),
        min_ta_s=float(abs(rng.normal(1.0, 0.5))),
        collision=bool(danger and rng.random() < 0.2),
        blind_zone_time_s=float(blind[: k_end + 1].sum() * DT),
        f_min=float(f[10 : k_end + 1].min()),
        f_mean=float(f[10 : k_end + 1].mean()),
        decision_switches=int(rng.integers(0, 4)),
        av_peak_decel_mps2=float(-decel),
        av_peak_jerk_mps3=float(abs(rng.normal(2.0, 0.5))),
        hv_peak_decel_mps2=0.0,
        av_clear_time_s=float(rng.uniform(3, 9)),
        interaction_time_s=float(t[k_end]),
        late_seen_s=float("nan"),
        av_yielded=not av_first,
    )
    for name in outcomes.METRIC_NAMES:
        out[f"{name}_valid"] = True
    out["late_seen_s_valid"] = False
    out["pet_s_valid"] = ended
    samples = {
        "t_s": t[keep],
        "av_x": np.zeros(t.size)[keep],
        "av_y": -av_s[keep],
        "av_speed": av_v[keep],
        "av_accel": av_a[keep],
        "hv_x": -hv_s[keep],
        "hv_y": np.zeros(t.size)[keep],
        "hv_speed": hv_v[keep],
        "hv_accel": hv_a[keep],
        "av_dist": av_s[keep],
        "hv_dist": hv_s[keep],
        "visibility": f[keep],
        "in_blind_zone": blind[keep],
        "hv_throttle": np.full(t.size, 0.35)[keep],
        "hv_brake": np.zeros(t.size)[keep],
        "hv_steering": np.zeros(t.size)[keep],
    }
    decisions = []
    for k in range(10, min(k_end + 1, t.size)):
        decisions.append(
            {
                "t_s": float(t[k]),
                "decision": "yield" if cmd[k] < 0 else "go",
                "accel_cmd": float(cmd[k]),
                "visibility": float(f[k]),
                "rule": alg,
                **{
                    f"u_{p}_{c}": float(rng.normal())
                    for p in ("av", "hv")
                    for c in ("yy", "yn", "ny", "nn")
                },
            }
        )
    return out, samples, decisions


def make_fake_store(
    root: Path,
    *,
    seed: int = 0,
    n_subjects: int = 24,
    subject_ids: Sequence[str] | None = None,
    drop_rss_for: Sequence[str] = (),
    with_eeg: bool = True,
    with_replays: bool = True,
    with_quarantine: bool = True,
) -> Path:
    """Write the fake store at ``root`` (created) and return ``root``.

    ``drop_rss_for``: subjects whose RSS episodes are left out (a missing cell).
    ``subject_ids``: explicit ids (e.g. one containing HTML) instead of S01..S24.
    """
    rng = np.random.default_rng(seed)
    ids = list(subject_ids) if subject_ids is not None else [
        f"S{i + 1:02d}" for i in range(n_subjects)
    ]  # fmt: skip
    store = Store.create(root)
    subjects = []
    for i, sid in enumerate(ids):
        grp = "A" if i % 2 == 0 else "B"
        subjects.append(
            {
                "subject_id": sid,
                "driving_ability": int(rng.integers(1, 6)),
                "aggressive_style": int(rng.integers(1, 6)),
                "anger_proneness": int(rng.integers(1, 6)),
                "careless_driving": int(rng.integers(1, 6)),
                "group": grp,
                # not given by the fake study's subjects.csv (as a file may omit them)
                "age": None,
                "sex": None,
                "years_licensed": None,
                "extra": None,
            }
        )
    store.write_part(
        "subjects.csv",
        {"subjects": _registry("subjects", pl.DataFrame(subjects))},
        {"sha256": "0" * 64},
    )
    subj_eff = {s["subject_id"]: rng.normal(0.0, 1.0) for s in subjects}
    group_of = {s["subject_id"]: s["group"] for s in subjects}
    all_ratings = []
    for si, sid in enumerate(ids):
        session = f"{sid}-sess"
        order = [(a, lim) for lim in vocabulary.SPEED_LIMITS_KMH for a in vocabulary.ALGORITHMS]
        rng.shuffle(order)
        eps, samp, decs, eeg = [], [], [], []
        for idx, (alg, lim) in enumerate(order):
            if sid in drop_rss_for and alg == "rss":
                continue
            eid = f"{session}/{idx:02d}"
            out, s, d = _episode(rng, alg, lim)
            eps.append(
                {
                    "episode_id": eid,
                    "session_id": session,
                    "subject_id": sid,
                    "episode_index": idx,
                    "algorithm": alg,
                    "speed_limit_kmh": lim,
                    "source": f"{session}.mcap",
                    "t_spawn_s": 60.0 * idx,
                    "t_switch_on_s": 60.0 * idx + 5.0,
                    "t_end_s": 60.0 * idx + 5.0 + float(out["interaction_time_s"]),
                    "t_done_s": 60.0 * idx + 20.0,
                    "speed_bin": _bin(float(out["initial_speed_kmh"])),
                    "hv_off_path": False,
                    "av_off_path": False,
                    **out,
                }
            )
            n = len(s["t_s"])
            samp.append(
                pl.DataFrame({"episode_id": [eid] * n, "k": np.arange(n, dtype=np.int64), **s})
            )
            if d:
                decs.append(pl.DataFrame([{"episode_id": eid, **x} for x in d]))
            extra = 1.5 if group_of[sid] == "A" else 1.0
            base = 5.0 + RATING_EFFECT[alg] * extra + subj_eff[sid]
            r: dict[str, Any] = {"subject_id": sid, "episode_id": eid, "extra": None}
            for it in questionnaire.ITEMS:
                mu = (10.0 - base) if it in questionnaire.NEGATIVE_ITEMS else base
                r[it] = float(np.clip(np.round(mu + rng.normal(0.0, 1.2)), 0, 10))
            all_ratings.append(r)
            for ch in vocabulary.EEG_CHANNELS:
                for band in vocabulary.EEG_BANDS:
                    pb = float(rng.lognormal(2.0, 0.3))
                    ratio = np.exp(rng.normal({"sc": 0.1, "rss": 0.1, "nosc": -0.2}[alg], 0.2))
                    for stage, p in (
                        ("Baseline", pb),
                        ("Interaction", pb * ratio),
                        ("After", pb * ratio * 0.98),
                    ):
                        eeg.append(
                            {
                                "subject_id": sid,
                                "episode_id": eid,
                                "algorithm": alg,
                                "channel": ch,
                                "band": band,
                                "stage": stage,
                                "power": p,
                                "n_segments": 20,
                                "n_rejected": 0,
                                "valid": True,
                            }
                        )
        per_log: dict[str, pl.DataFrame] = {
            "episodes": pl.DataFrame(eps, infer_schema_length=None),
            "samples": pl.concat(samp),
            "decisions": pl.concat(decs),
        }
        if with_eeg:
            per_log["eeg_bandpower"] = pl.DataFrame(eeg)
        store.write_part(
            f"{session}.mcap",
            {name: _registry(name, df) for name, df in per_log.items()},
            {"sha256": f"{si:064x}", "kind": "mcap", "episodes": len(eps)},
        )
    store.write_part(
        "ratings.csv",
        {"ratings": _registry("ratings", pl.DataFrame(all_ratings))},
        {"sha256": "1" * 64},
    )
    if with_replays:
        _write_replays(store, rng)
    if with_quarantine:
        q = pl.DataFrame(
            {
                "source": ["broken.bag", "broken.bag", "ratings.csv"],
                "location": ["/av/state#12", "/av/state#13", "line 7"],
                "reason": ["non-monotonic stamp <b>", "non-monotonic stamp", "score 11 > 10"],
            }
        )
        store.write_part(
            "quarantine", {"quarantine": _registry("quarantine", q)}, {"sha256": "2" * 64}
        )
    return root


def _registry(name: str, df: pl.DataFrame) -> pl.DataFrame:
    """``df`` as the registry's table ``name``: its columns in order, cast to its dtypes
    (the store refuses other dtypes; every registry column must be in ``df``)."""
    spec = tables.table(name)
    return df.select([pl.col(c).cast(t) for c, t in spec.columns.items()])


def _write_replays(store: Store, rng: np.random.Generator) -> None:
    ep = store.read("episodes")
    rows = []
    for e in ep.iter_rows(named=True):
        for alg in vocabulary.ALGORITHMS:
            for mode in vocabulary.REPLAY_HV_MODES:
                r = {k: e[k] for k in outcomes.METRIC_NAMES}
                r.update({f"{k}_valid": e[f"{k}_valid"] for k in outcomes.METRIC_NAMES})
                if alg != e["algorithm"] or mode == "reactive":
                    p_d = {"sc": 0.05, "nosc": 0.2, "rss": 0.12}[alg]
                    r["danger"] = bool(rng.random() < p_d)
                    r["full_stop"] = bool(not r["danger"] and rng.random() < 0.1)
                    r["tta_s"] = -1.0 if r["full_stop"] else float(rng.uniform(0.3, 8.0))
                    r["collision"] = bool(r["danger"] and rng.random() < 0.2)
                self_replay = alg == e["algorithm"] and mode == "log"
                fid = float(abs(rng.normal(0.02, 0.02))) if self_replay else float("nan")
                reason = ""
                u = rng.random()
                if u < 0.02:
                    reason = "no switch-on in log"
                elif u < 0.03:
                    reason = "fidelity above 0.5 m"
                    fid = 0.8 if self_replay else fid
                rows.append(
                    {
                        "episode_id": e["episode_id"],
                        "algorithm": alg,
                        "hv_mode": mode,
                        "logged_algorithm": e["algorithm"],
                        "fidelity_m": fid,
                        "invalid_reason": reason,
                        "params_hash": "abcd1234abcd1234",
                        "version": "0.1.0",
                        **r,
                        "speed_bin": e["speed_bin"],
                        "av_replaces": "av",
                        "av_switch_on_dist_m": None,
                        "hv_switch_on_dist_m": None,
                        "extrapolated_s": 0.0,
                        "log_txn": None,
                    }
                )
    store.write_part(
        "replays",
        {"replays": _registry("replays", pl.DataFrame(rows, infer_schema_length=None))},
        {"kind": "replay"},
    )
