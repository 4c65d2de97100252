"""Writing an episode's runs to an MCAP file for Foxglove / Lichtblick (`whatif --mcap`).

One file per episode, written with the Foxglove SDK (``foxglove-sdk``): its well-known
schemas are protobuf messages the viewers render without configuration. Topics, for the
logged run (``/logged``) and each replay (``/replay/<algorithm>/<hv_mode>``):

- ``<run>/scene`` (``foxglove.SceneUpdate``): the AV and truck boxes and the truck's
  blind zone, locked to the vehicles' frames; written at the first step and whenever the
  AV enters or leaves the blind zone (which changes how the zone is filled);
- ``<run>/av/tf`` and ``<run>/hv/tf`` (``foxglove.FrameTransform``): each vehicle's frame
  in ``world``, every step;
- ``<run>/series`` (JSON, schema ``scpipeline.WhatIfSeries``): the numbers of every step
  for the Plot and State Transitions panels (:data:`SERIES_SCHEMA`).

``/crossing/scene`` holds the conflict area and the paths. Log times are nanoseconds from
spawn (the episode's first logged sample), one axis for every run; the file's metadata
record ``scpipeline`` names the episode, the spawn and switch-on times and where each
run's arrays come from. ``data_schema/foxglove/whatif-layout.json`` opens these files.
"""

from __future__ import annotations

import hashlib
import math
import re
from collections.abc import Iterator
from pathlib import Path
from typing import Any, Final

import foxglove
from foxglove import channels

from scpipeline import __version__
from scpipeline.common import paramfile
from scpipeline.core.params import Params
from scpipeline.replay import whatif
from scpipeline.viewer import scene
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
    return f"logged ({name})" if run.hv_mode == "" else f"{name} {run.hv_mode}"


def _messages(ep: EpisodeScene) -> Iterator[tuple[int, int, str, Any]]:
    """``(log time ns, order, topic, message)`` of every message of the file."""
    dims = {
        "av": (float(ep.crossing.av_length[0]), float(ep.crossing.av_width[0])),
        "hv": (float(ep.crossing.hv_length[0]), float(ep.crossing.hv_width[0])),
    }
    yield 0, 0, "/crossing/scene", scene.crossing_entities(ep.crossing, 0)
    for i, run in enumerate(ep.runs):
        top, color = run_topic(run), scene.run_color(run.algorithm, run.hv_mode)
        frame = run.name
        for k in range(run.t.size):
            t = _ns(float(run.t[k]))
            if k == 0 or run.hidden[k] != run.hidden[k - 1]:
                update = scene.run_entities(
                    frame, _label(run), color, dims, ep.cab, bool(run.hidden[k]), t
                )
                yield t, 1 + 4 * i, f"{top}/scene", update
            for j, (who, p) in enumerate((("av", run.av), ("hv", run.hv))):
                tf = scene.frame_transform(f"{frame}/{who}", p.x[k], p.y[k], p.cos[k], p.sin[k], t)
                yield t, 2 + 4 * i + j, f"{top}/{who}/tf", tf
            yield t, 4 + 4 * i, f"{top}/series", _series(run, k)


def write_scene_mcap(ep: EpisodeScene, path: Path, params: Params) -> Path:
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
            else:
                chans[topic] = channels.SceneUpdateChannel(topic, context=ctx)
        return chans[topic]

    events = sorted(_messages(ep), key=lambda e: (e[0], e[1]))
    with foxglove.open_mcap(path, allow_overwrite=True, context=ctx) as writer:
        writer.write_metadata(
            "scpipeline",
            {
                "episode_id": ep.episode_id,
                "logged_algorithm": str(ep.logged.get("algorithm", "")),
                "t_spawn_s": repr(ep.t_spawn_s),
                "t_switch_on_s": repr(ep.t_switch_on_s),
                "time_axis": "log time = ns since spawn (the first logged sample)",
                "runs": ",".join(f"{run_topic(r)}={r.source}" for r in ep.runs),
                "params_hash": paramfile.params_hash(params),
                "version": __version__,
            },
        )
        for t, _, topic, message in events:
            channel(topic, message).log(message, log_time=t)
    return path


def write_episode_mcap(store_dir: Path | str, episode_id: str, path: Path, params: Params) -> Path:
    """One episode's logged run and every replay of it in the store, as the MCAP file
    ``path`` (an existing folder: a file named by :func:`mcap_name` in it)."""
    if path.is_dir():
        path = path / mcap_name(episode_id)
    return write_scene_mcap(episode_scene(store_dir, episode_id, params), path, params)


def write_set_mcaps(store_dir: Path | str, where: str, folder: Path, params: Params) -> list[Path]:
    """One MCAP file per episode matching ``where`` (see
    :func:`scpipeline.replay.whatif.set_whatif`), in ``folder``, named by
    :func:`mcap_name`; no file is written outside ``folder``."""
    chosen = whatif.set_whatif(store_dir, where)["episodes"]
    folder.mkdir(parents=True, exist_ok=True)
    root = folder.resolve()
    out = []
    for row in chosen:
        eid = str(row["episode_id"])
        path = root / mcap_name(eid)
        if path.resolve().parent != root:
            raise whatif.WhatIfError(f"episode id {eid!r} gives no file name inside {folder}")
        out.append(write_scene_mcap(episode_scene(store_dir, eid, params), path, params))
    return out
