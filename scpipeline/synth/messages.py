"""The log messages of a simulated session, as ``scpipe simulate`` writes them.

One session is one recording: ``/hv/geometry`` once (stamp 0), then per episode
(:class:`EpisodeLog`, in session order) the truck's free drive (``/hv/state`` and
``/hv/controls`` only, ending at spawn), the interaction from spawn to done (the AV
appears at spawn; ``/episode/event`` marks ``spawn``, ``switch_on``, ``end`` and ``done``;
``/av/decision`` on the decision steps), then a pause with no messages; EEG (Fz, Cz,
250 Hz, 0.2 s chunks) over each episode's free drive and interaction. Stamps are the
session's integration steps times ``dt``, counted from 1 (:func:`spawn_steps`).

EEG follows a strain signal (:func:`strain_trace`): :data:`STRAIN_FREE` while driving
freely, the episode's level during the interaction, decaying back with a
:data:`STRAIN_DECAY_S` time constant after the end.

Every random draw (the steering noise of ``/hv/controls``, then the EEG) comes from the
session's generator, in message order, so the same inputs give the same messages.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from scpipeline.contract import vocabulary
from scpipeline.core import rss, types
from scpipeline.core.geometry import Crossing
from scpipeline.core.params import Params
from scpipeline.synth import eeg as synth_eeg
from scpipeline.synth.writers import Message

__all__ = [
    "EEG_CHUNK_S",
    "EEG_FS",
    "PAUSE_S",
    "STRAIN_DECAY_S",
    "STRAIN_FREE",
    "EpisodeLog",
    "geometry_message",
    "session_messages",
    "spawn_steps",
    "strain_trace",
]

EEG_FS = 250.0
EEG_CHUNK_S = 0.2
#: The questionnaire pause after each episode, s.
PAUSE_S = 30.0
STRAIN_FREE = 0.1
STRAIN_DECAY_S = 4.0


@dataclass(frozen=True)
class EpisodeLog:
    """What one episode of a session logs.

    ``event``: the fields of its ``/episode/event`` messages (``session_id``,
    ``subject_id``, ``episode_index``, ``algorithm``, ``speed_limit_kmh``); ``free_v``,
    ``free_a``: the truck's speed (m/s) and acceleration (m/s^2) at each step of its free
    drive, the last at spawn; the interaction: row ``row`` of ``rollout`` (with the
    decision records) from spawn to done; the EEG: the strain level during the interaction
    and the subject's gain.
    """

    event: Mapping[str, Any]
    free_v: np.ndarray
    free_a: np.ndarray
    rollout: types.Rollout
    row: int
    strain: float
    eeg_gain: float = 1.0

    @property
    def n_free(self) -> int:
        """Steps of the free drive before spawn."""
        return int(self.free_v.size) - 1

    @property
    def k_done(self) -> int:
        """The interaction's last step (from spawn)."""
        return int(self.rollout.k_done[self.row])


def geometry_message(params: Params) -> dict[str, Any]:
    """The ``/hv/geometry`` message (published once, at stamp 0) for a parameter set."""
    sc, cab = params.scenario, params.cab
    return {
        "stamp": 0.0,
        "lane_width": sc.lane_width,
        "hv_length": sc.hv_length,
        "hv_width": sc.hv_width,
        "av_length": sc.av_length,
        "av_width": sc.av_width,
        "cab_w": cab.w,
        "cab_w_e": cab.w_e,
        "cab_l_e": cab.l_e,
        "cab_h_e": cab.h_e,
        "cab_h_sm": cab.h_sm,
        "cab_h_fm": cab.h_fm,
        "cab_length": cab.cab_length,
    }


def spawn_steps(episodes: Sequence[EpisodeLog], dt: float, pause_s: float = PAUSE_S) -> list[int]:
    """The session step of each episode's spawn (its stamp is the step times ``dt``): the
    first free-drive step is 1, each episode follows the pause after the one before."""
    out, first = [], 1
    for ep in episodes:
        out.append(first + ep.n_free)
        first = out[-1] + ep.k_done + 1 + round(pause_s / dt)
    return out


def session_messages(
    episodes: Sequence[EpisodeLog],
    crossing: Crossing,
    params: Params,
    rng: np.random.Generator,
    *,
    pause_s: float = PAUSE_S,
    eeg: bool = True,
    blink_rate_hz: float | None = None,
) -> list[Message]:
    """Every message of one session (``crossing``: every episode's, one row), in log-time
    order (the EEG chunks merged into the 50 Hz topics, stably: at equal stamps EEG comes
    last); ``eeg``: with the EEG; ``blink_rate_hz``: of the EEG's blinks (None: the
    default of :func:`synth_eeg.synth_eeg`)."""
    out = list(_session(episodes, crossing, params, rng, pause_s, eeg, blink_rate_hz))
    out.sort(key=lambda m: m[1])
    return out


def _session(
    episodes: Sequence[EpisodeLog],
    crossing: Crossing,
    params: Params,
    rng: np.random.Generator,
    pause_s: float,
    eeg: bool,
    blink_rate_hz: float | None,
) -> Iterator[Message]:
    """The messages of a session, each episode's in turn, then the EEG of every episode:
    the writers need nondecreasing log times, so the caller merges them."""
    dt = params.scenario.dt
    yield "/hv/geometry", 0, geometry_message(params)
    windows: list[tuple[int, int, np.ndarray, float]] = []  # (first step, steps, strain, gain)
    for ep, spawn in zip(episodes, spawn_steps(episodes, dt, pause_s), strict=True):
        first = spawn - ep.n_free
        yield from _free_drive(ep, first, params, rng)
        yield from _interaction(ep, spawn, crossing, params, rng)
        trace = strain_trace(ep.n_free, _k_end(ep), ep.k_done, ep.strain, dt)
        windows.append((first, ep.n_free + ep.k_done + 1, trace, ep.eeg_gain))
    if eeg:
        yield from _eeg(windows, dt, rng, blink_rate_hz)


def _k_end(ep: EpisodeLog) -> int:
    return int(ep.rollout.k_end[ep.row])


def _free_drive(
    ep: EpisodeLog, first: int, params: Params, rng: np.random.Generator
) -> Iterator[Message]:
    """The truck driving freely from session step ``first``, placed so that it ends at
    spawn."""
    sc, dt = params.scenario, params.scenario.dt
    v, a = ep.free_v, ep.free_a
    s_rel = np.concatenate([[0.0], np.cumsum(v[1:] * dt)])
    x = -sc.spawn_distance_m - (s_rel[-1] - s_rel)
    for k in range(ep.n_free):
        yield from _hv(first + k, dt, x[k], -sc.lane_width / 2, v[k], a[k], rng, params)


def _interaction(
    ep: EpisodeLog, spawn: int, crossing: Crossing, params: Params, rng: np.random.Generator
) -> Iterator[Message]:
    """The interaction of one episode from session step ``spawn`` to its last step."""
    dt = params.scenario.dt
    r, row, last = ep.rollout, ep.row, ep.k_done
    assert r.dec_u_av is not None and r.dec_u_hv is not None
    assert r.dec_rule is not None and r.dec_f is not None
    steps = slice(0, last + 1)
    hv_x, hv_y, _ = crossing.hv_path.pose(r.hv_s[row, steps][None])
    av_x, av_y, _ = crossing.av_path.pose(r.av_s[row, steps][None])
    marks = ((int(r.k_switch[row]), "switch_on"), (_k_end(ep), "end"))
    for k in range(last + 1):
        step = spawn + k
        if k == 0:
            yield _event(step, dt, ep.event, "spawn")
        for at, kind in marks:
            if k == at:
                yield _event(step, dt, ep.event, kind)
        yield from _hv(
            step, dt, hv_x[0, k], hv_y[0, k], r.hv_v[row, k], r.hv_a[row, k], rng, params
        )
        yield (
            "/av/state",
            _ns(step, dt),
            {
                "stamp": step * dt,
                "x": float(av_x[0, k]),
                "y": float(av_y[0, k]),
                "heading": float(np.pi / 2),
                "speed": float(r.av_v[row, k]),
                "accel": float(r.av_a[row, k]),
            },
        )
        if r.dec_step[row, k]:
            yield _decision(step, dt, str(ep.event["algorithm"]), r, row, k)
        if k == last:
            yield _event(step, dt, ep.event, "done")


def strain_trace(n_free: int, k_end: int, k_valid: int, level: float, dt: float) -> np.ndarray:
    """Strain per integration step of one episode block (free drive + interaction)."""
    s = np.full(n_free + k_valid + 1, STRAIN_FREE)
    s[n_free : n_free + k_end + 1] = level
    after = np.arange(k_valid - k_end) * dt
    s[n_free + k_end + 1 :] = STRAIN_FREE + (level - STRAIN_FREE) * np.exp(-after / STRAIN_DECAY_S)
    return s


def _ns(step: int, dt: float) -> int:
    return round(step * dt * 1e9)


def _event(step: int, dt: float, base: Mapping[str, Any], kind: str) -> Message:
    return "/episode/event", _ns(step, dt), {"stamp": step * dt, **base, "kind": kind}


def _hv(
    step: int,
    dt: float,
    x: float,
    y: float,
    v: float,
    a: float,
    rng: np.random.Generator,
    params: Params,
) -> Iterator[Message]:
    """The truck's state and controls at one step (the steering a small noise)."""
    t = step * dt
    ns = _ns(step, dt)
    yield (
        "/hv/state",
        ns,
        {
            "stamp": t,
            "x": float(x),
            "y": float(y),
            "heading": 0.0,
            "speed": float(v),
            "accel": float(a),
        },
    )
    d = params.driver
    yield (
        "/hv/controls",
        ns,
        {
            "stamp": t,
            "steering": float(rng.normal(0.0, 0.01)),
            # min/max of Python floats: np.clip's values, without its cost per call (a
            # session's dearest line, called at every step)
            "throttle": min(max(float(a) / float(d.accel_max), 0.0), 1.0) if a > 0 else 0.0,
            "brake": min(max(-float(a) / float(d.hard_decel), 0.0), 1.0) if a < 0 else 0.0,
        },
    )


def _decision(step: int, dt: float, alg: str, r: types.Rollout, row: int, k: int) -> Message:
    """The ``/av/decision`` of decision step ``k`` of row ``row`` of ``r``."""
    assert r.dec_u_av is not None and r.dec_u_hv is not None
    assert r.dec_rule is not None and r.dec_f is not None
    u_av = r.dec_u_av[row, k]
    u_hv = r.dec_u_hv[row, k]
    rule = int(r.dec_rule[row, k])
    return (
        "/av/decision",
        _ns(step, dt),
        {
            "stamp": step * dt,
            "algorithm": alg,
            "decision": vocabulary.DECISION_NAMES.get(int(r.decision[row, k]), "go"),
            "accel_cmd": float(r.av_cmd[row, k]),
            "visibility": float(r.dec_f[row, k]),
            "rule": str(rss.RULE_NAMES[rule]) if rule >= 0 else "",
            "u_av": [] if np.isnan(u_av).all() else [float(x) for x in u_av],
            "u_hv": [] if np.isnan(u_hv).all() else [float(x) for x in u_hv],
        },
    )


def _eeg(
    windows: list[tuple[int, int, np.ndarray, float]],
    dt: float,
    rng: np.random.Generator,
    blink_rate_hz: float | None,
) -> Iterator[Message]:
    """EEG chunks of :data:`EEG_CHUNK_S` over each episode block ``(first step, steps,
    strain per step, subject gain)``."""
    per_chunk = round(EEG_CHUNK_S * EEG_FS)
    for first, n_steps, strain, gain in windows:
        dur = n_steps * dt
        n = int(dur * EEG_FS) // per_chunk * per_chunk
        t_step = np.arange(n) / EEG_FS
        strain_s = np.interp(t_step, np.arange(strain.size) * dt, strain)
        if blink_rate_hz is None:
            x = synth_eeg.synth_eeg(rng, EEG_FS, n / EEG_FS, strain_s, subject_gain=gain)
        else:
            x = synth_eeg.synth_eeg(
                rng, EEG_FS, n / EEG_FS, strain_s, subject_gain=gain, blink_rate_hz=blink_rate_hz
            )
        for c0 in range(0, n, per_chunk):
            t = first * dt + c0 / EEG_FS
            yield (
                "/eeg",
                round(t * 1e9),
                {
                    "stamp": t,
                    "fs": EEG_FS,
                    "channels": list(vocabulary.EEG_CHANNELS),
                    "samples": [float(v) for v in x[:, c0 : c0 + per_chunk].ravel()],
                },
            )
