"""Writing an episode's runs to an MCAP file for Foxglove / Lichtblick (`whatif --mcap`).

One file per episode, written with the Foxglove SDK (``foxglove-sdk``): its well-known
schemas are protobuf messages the viewers render without configuration. The runs are those
of ``whatif``'s table (:mod:`scpipeline.replay.stored`): the logged run (``/logged``) and
each stored replay (``/replay/<algorithm>/<hv_mode>``). Topics:

- ``<run>/scene`` (``foxglove.SceneUpdate``): the AV and truck boxes and the truck's
  blind zone, locked to the vehicles' frames; written at the first step and whenever the
  AV enters or leaves the blind zone (which changes how the zone is filled);
- ``<run>/av/tf`` and ``<run>/hv/tf`` (``foxglove.FrameTransform``): each vehicle's frame
  in its run's own origin ``<run>/origin``, every step; ``<run>/origin/tf`` places that
  origin in ``world``, each run beside the last (:func:`run_spacing`), so the runs are
  drawn side by side, not on top of each other;
- ``<run>/markers`` (``foxglove.SceneUpdate``): a marker at the AV at each event of the run
  (switch-on, each decision switch, AEB, the end of the interaction, a collision);
- ``<run>/series`` (JSON, schema ``scpipeline.WhatIfSeries``): the numbers of every step
  for the Plot and State Transitions panels (:data:`SERIES_SCHEMA`).

``/crossing/scene`` holds the conflict area and the paths, once in each run's origin;
``/events`` (``foxglove.Log``) every event of every run, to jump to from the Log panel (an
invalid run's reason as a warning at its start). Log times are the recording's own: the
episode's session time of spawn (``episodes.t_spawn_s``) plus the time since spawn, one axis
for every run. The metadata record ``scpipeline`` names the episode, its times, where each
run's arrays come from and which runs are invalid; a record ``run:<topic>`` per run holds
its stored outcome (TTA, danger, full stop, collision, ``invalid``, ``invalid_reason``,
``extrapolated_s``, its parameter set). ``data_schema/foxglove/whatif-layout.json`` opens
these files.
"""

from __future__ import annotations

import hashlib
import math
import re
from collections.abc import Iterator
from pathlib import Path
from typing import Any, Final

import foxglove
import numpy as np
from foxglove import channels, messages

from scpipeline import __version__
from scpipeline.core.params import Params
from scpipeline.replay import whatif
from scpipeline.viewer import layout, scene
from scpipeline.viewer.runs import EpisodeScene, Run, episode_scene
from scpipeline.viz import style

__all__ = [
    "SERIES_SCHEMA",
    "mcap_name",
    "run_topic",
    "write_episode_mcap",
    "write_scene_mcap",
    "write_set_mcaps",
]

_NUMBERS: Final = {
    "t_s": "time from switch-on, s",
    "av_speed_kmh": "AV speed, km/h",
    "hv_speed_kmh": "truck speed, km/h",
    "av_dist_m": "AV front bumper to the conflict area, m (negative inside)",
    "hv_dist_m": "truck front bumper to the conflict area, m (negative inside)",
    "av_cmd_mps2": "AV acceleration command, m/s^2 (null where none)",
    "av_accel_mps2": "AV acceleration, m/s^2",
    "visibility": "F(theta), the AV's visibility to the truck driver (0 in the blind zone)",
    "av_x_m": "AV front-bumper centre x, m",
    "av_y_m": "AV front-bumper centre y, m",
    "hv_x_m": "truck front-bumper centre x, m",
    "hv_y_m": "truck front-bumper centre y, m",
}
#: The JSON schema of the ``<run>/series`` messages.
SERIES_SCHEMA: Final[dict[str, Any]] = {
    "title": "scpipeline.WhatIfSeries",
    "type": "object",
    "properties": {
        **{k: {"type": ["number", "null"], "description": d} for k, d in _NUMBERS.items()},
        "in_blind_zone": {"type": "boolean", "description": "AV in the truck's blind zone"},
        "decision": {"type": "string", "description": "AV decision: none, go, yield or aeb"},
    },
    "required": [*_NUMBERS, "in_blind_zone", "decision"],
}
_SAFE = re.compile(r"[^A-Za-z0-9._-]+")


def run_topic(run: Run) -> str:
    """The topic prefix of a run: ``/logged`` or ``/replay/<algorithm>/<hv_mode>``."""
    return f"/{run.name}"


def mcap_name(episode_id: str) -> str:
    """A file name for an episode that stays in its folder whatever the id holds: the id
    with every run of other characters than ``A-Za-z0-9._-`` as ``_`` (no leading dot,
    at most 80 characters), then 8 hex digits of its SHA-256 (ids that sanitise alike
    still get their own files)."""
    stem = _SAFE.sub("_", episode_id).lstrip(".")[:80] or "episode"
    digest = hashlib.sha256(episode_id.encode("utf-8")).hexdigest()[:8]
    return f"{stem}.{digest}.mcap"


def _ns(t: float) -> int:
    return round(t * 1e9)


def _number(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def _series(run: Run, k: int) -> dict[str, Any]:
    values = {
        "t_s": run.t_switch[k],
        "av_speed_kmh": run.av_speed[k] * 3.6,
        "hv_speed_kmh": run.hv_speed[k] * 3.6,
        "av_dist_m": run.av_dist[k],
        "hv_dist_m": run.hv_dist[k],
        "av_cmd_mps2": run.av_cmd[k],
        "av_accel_mps2": run.av_accel[k],
        "visibility": run.visibility[k],
        "av_x_m": run.av.x[k],
        "av_y_m": run.av.y[k],
        "hv_x_m": run.hv.x[k],
        "hv_y_m": run.hv.y[k],
    }
    out: dict[str, Any] = {key: _number(float(v)) for key, v in values.items()}
    out["in_blind_zone"] = bool(run.hidden[k])
    out["decision"] = str(run.decision[k])
    return out


def _label(run: Run) -> str:
    name = style.label(run.algorithm)
    text = f"logged ({name})" if run.hv_mode == "" else f"{name} {run.hv_mode}"
    return f"{text} (INVALID)" if run.invalid_reason else text


def run_spacing(ep: EpisodeScene) -> float:
    """How far apart (m, along x) the runs' origins are: twice the farthest any vehicle of
    any run gets from the crossing, and a margin, so that no two runs' drawings overlap."""
    far = 60.0  # the paths are drawn 60 m either side of the conflict area
    for run in ep.runs:
        for p in (run.av, run.hv):
            if p.x.size:
                far = max(far, float(np.nanmax(np.abs(p.x))), float(np.nanmax(np.abs(p.y))))
    return float(np.ceil((2 * far + 20.0) / 10.0) * 10.0)


_LEVELS: Final = {"aeb": "Warning", "collision": "Error", "invalid": "Warning"}


def _messages(ep: EpisodeScene) -> Iterator[tuple[int, int, str, Any]]:
    """``(log time ns, order, topic, message)`` of every message of the file."""
    dims = {
        "av": (float(ep.crossing.av_length[0]), float(ep.crossing.av_width[0])),
        "hv": (float(ep.crossing.hv_length[0]), float(ep.crossing.hv_width[0])),
    }
    base = ep.log_spawn_s
    spacing = run_spacing(ep)
    t_first = _ns(base + float(min(float(r.t[0]) for r in ep.runs if r.t.size)))
    origins = tuple(f"{run.name}/origin" for run in ep.runs)
    yield t_first, 0, "/crossing/scene", scene.crossing_entities(ep.crossing, t_first, origins)
    for i, run in enumerate(ep.runs):
        top, color = run_topic(run), scene.run_color(run.algorithm, run.hv_mode)
        frame = run.name
        order = 1 + 6 * i
        origin = scene.frame_transform(origins[i], i * spacing, 0.0, 1.0, 0.0, t_first)
        yield t_first, order, f"{top}/origin/tf", origin
        for k in range(run.t.size):
            t = _ns(base + float(run.t[k]))
            if k == 0 or run.hidden[k] != run.hidden[k - 1]:
                update = scene.run_entities(
                    frame, _label(run), color, dims, ep.cab, bool(run.hidden[k]), t
                )
                yield t, order + 1, f"{top}/scene", update
            for j, (who, p) in enumerate((("av", run.av), ("hv", run.hv))):
                tf = scene.frame_transform(
                    f"{frame}/{who}", p.x[k], p.y[k], p.cos[k], p.sin[k], t, origins[i]
                )
                yield t, order + 2 + j, f"{top}/{who}/tf", tf
            yield t, order + 4, f"{top}/series", _series(run, k)
        for n, ev in enumerate(run.events):
            t = _ns(base + ev.t)
            x, y = float(run.av.x[ev.k]), float(run.av.y[ev.k])
            marker = scene.event_marker(origins[i], f"{frame}/event/{n}", ev.text, x, y, color, t)
            yield t, order + 5, f"{top}/markers", marker
            yield t, order + 5, layout.EVENTS_TOPIC, _log(run, ev.kind, ev.text, t)


def _log(run: Run, kind: str, text: str, t_ns: int) -> messages.Log:
    """An event of ``run`` as a ``foxglove.Log`` (name: the run's topic)."""
    level = getattr(messages.LogLevel, _LEVELS.get(kind, "Info"))
    return messages.Log(
        timestamp=messages.Timestamp(t_ns // 1_000_000_000, t_ns % 1_000_000_000),
        level=level,
        message=f"{_label(run)}: {text}",
        name=run_topic(run),
        file="",
        line=0,
    )


def _number_text(v: Any) -> str:
    """A stored value as metadata text: ``repr`` of a float (NaN as ``nan``), ``true`` /
    ``false``, "" for none, else its text."""
    if v is None:
        return ""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return repr(v)
    return str(v)


#: The stored values of a run its metadata record ``run:<topic>`` holds.
RUN_FIELDS: Final = (
    "tta_s",
    "danger",
    "full_stop",
    "collision",
    "aeb",
    "leader",
    "pet_s",
    "initial_speed_kmh",
    "extrapolated_s",
    "params_hash",
)


def _run_record(run: Run, offset_m: float) -> dict[str, str]:
    """The metadata record of one run: where its arrays come from, its stored outcome,
    whether it is a valid counterfactual, and where its origin is."""
    out = {name: _number_text(run.outcome.get(name)) for name in RUN_FIELDS}
    out |= {
        "source": run.source,
        "invalid": "true" if run.invalid_reason else "false",
        "invalid_reason": run.invalid_reason,
        "origin_x_m": repr(offset_m),
    }
    return out


def write_scene_mcap(ep: EpisodeScene, path: Path) -> Path:
    """Write the runs of ``ep`` to the MCAP file ``path`` (replaced if it exists)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    ctx = foxglove.Context()
    chans: dict[str, Any] = {}

    def channel(topic: str, message: Any) -> Any:
        if topic not in chans:
            if isinstance(message, dict):
                chans[topic] = foxglove.Channel(topic, schema=SERIES_SCHEMA, context=ctx)
            elif topic.endswith("/tf"):
                chans[topic] = channels.FrameTransformChannel(topic, context=ctx)
            elif isinstance(message, messages.Log):
                chans[topic] = channels.LogChannel(topic, context=ctx)
            else:
                chans[topic] = channels.SceneUpdateChannel(topic, context=ctx)
        return chans[topic]

    events = sorted(_messages(ep), key=lambda e: (e[0], e[1]))
    spacing = run_spacing(ep)
    invalid = [run_topic(r) for r in ep.runs if r.invalid_reason]
    with foxglove.open_mcap(path, allow_overwrite=True, context=ctx) as writer:
        writer.write_metadata(
            "scpipeline",
            {
                "episode_id": ep.episode_id,
                "logged_algorithm": str(ep.logged.get("algorithm", "")),
                "t_spawn_s": repr(ep.t_spawn_s),
                "t_switch_on_s": repr(ep.t_switch_on_s),
                "log_spawn_s": repr(ep.log_spawn_s),
                "time_axis": "log time = the recording's own: its session time of spawn "
                "(episodes.t_spawn_s) + the time since spawn, ns",
                "runs": ",".join(f"{run_topic(r)}={r.source}" for r in ep.runs),
                "invalid": ",".join(invalid),
                "run_spacing_m": repr(spacing),
                "params": ep.params_said,
                "version": __version__,
            },
        )
        for i, run in enumerate(ep.runs):
            writer.write_metadata(f"run:{run_topic(run)}", _run_record(run, i * spacing))
        for t, _, topic, message in events:
            channel(topic, message).log(message, log_time=t)
    return path


def write_episode_mcap(
    store_dir: Path | str, episode_id: str, path: Path, params: Params | None = None
) -> Path:
    """One episode's logged run and every current stored replay of it, as the MCAP file
    ``path`` (an existing folder: a file named by :func:`mcap_name` in it); ``params``: a
    set to recognise the replays' own by its hash (see :func:`episode_scene`)."""
    if path.is_dir():
        path = path / mcap_name(episode_id)
    return write_scene_mcap(episode_scene(store_dir, episode_id, params), path)


def write_set_mcaps(
    store_dir: Path | str, where: str, folder: Path, params: Params | None = None
) -> list[Path]:
    """One MCAP file per episode matching ``where`` (see
    :func:`scpipeline.replay.whatif.set_whatif`), in ``folder``, named by
    :func:`mcap_name`; no file is written outside ``folder``."""
    chosen = whatif.select_episodes(store_dir, where).select("episode_id").to_dicts()
    folder.mkdir(parents=True, exist_ok=True)
    root = folder.resolve()
    out = []
    for row in chosen:
        eid = str(row["episode_id"])
        path = root / mcap_name(eid)
        if path.resolve().parent != root:
            raise whatif.WhatIfError(f"episode id {eid!r} gives no file name inside {folder}")
        out.append(write_scene_mcap(episode_scene(store_dir, eid, params), path))
    return out
