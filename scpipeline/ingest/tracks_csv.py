"""INTERACTION-style vehicle track CSV into :class:`~scpipeline.ingest.commonroad.Track`.

Columns ``track_id, frame_id, timestamp_ms, agent_type, x, y, vx, vy, psi_rad, length,
width`` (metres, m/s, radians, map frame). The direction of travel is taken from the
positions, not from ``vx, vy`` or ``psi_rad``: the INTERACTION test scenario's track 2 moves
towards -x with ``psi_rad = pi`` but ``vx = +10``. Heading = direction of the displacement
between neighbouring samples (``psi_rad`` where the vehicle does not move); speed = the
magnitude of ``(vx, vy)``; acceleration = its time derivative. Only ``car``, ``bus``,
``truck`` agents are kept. The pairs come from
:func:`scpipeline.ingest.commonroad.derive_pairs`.
"""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np

from scpipeline.ingest.commonroad import VEHICLE_TYPES, Track
from scpipeline.ingest.readers import Problem

__all__ = ["COLUMNS", "is_tracks_csv", "read_tracks_csv"]

COLUMNS = (
    "track_id",
    "frame_id",
    "timestamp_ms",
    "agent_type",
    "x",
    "y",
    "vx",
    "vy",
    "psi_rad",
    "length",
    "width",
)
_NUMERIC = ("timestamp_ms", "x", "y", "vx", "vy", "psi_rad", "length", "width")
#: Displacements shorter than this (m) between samples do not define a heading.
_MOVE_M = 0.05


def is_tracks_csv(path: Path) -> bool:
    """Whether the header has every INTERACTION track column."""
    try:
        with Path(path).open(newline="", encoding="utf-8", errors="replace") as f:
            header = next(csv.reader(f), [])
    except OSError:
        return False
    return set(COLUMNS) <= {h.strip() for h in header}


def read_tracks_csv(path: Path) -> tuple[str, list[Track], list[Problem]]:
    """Scenario id (the file stem), motor-vehicle tracks and problems (never raises for bad
    content)."""
    problems: list[Problem] = []
    rows: dict[str, list[tuple[float, ...]]] = {}
    info: dict[str, tuple[str, float, float]] = {}
    with Path(path).open(newline="", encoding="utf-8", errors="replace") as f:
        reader = csv.DictReader(f)
        header = [h.strip() for h in (reader.fieldnames or [])]
        missing = [c for c in COLUMNS if c not in header]
        if missing:
            return "", [], [Problem("header", f"missing columns {', '.join(missing)}")]
        for line, rec in enumerate(reader, start=2):
            rec = {(k or "").strip(): v for k, v in rec.items()}
            tid = str(rec.get("track_id") or "").strip()
            kind = str(rec.get("agent_type") or "").strip()
            if kind not in VEHICLE_TYPES:
                continue
            try:
                vals = {c: float(rec[c] or "nan") for c in _NUMERIC}
            except (TypeError, ValueError):
                problems.append(Problem(f"row {line}", "a numeric column is not a number"))
                continue
            if not all(math.isfinite(v) for v in vals.values()) or not tid:
                problems.append(Problem(f"row {line}", "empty or non-finite value"))
                continue
            rows.setdefault(tid, []).append(
                (
                    vals["timestamp_ms"] / 1000.0,
                    vals["x"],
                    vals["y"],
                    vals["psi_rad"],
                    math.hypot(vals["vx"], vals["vy"]),
                )
            )
            info.setdefault(tid, (kind, vals["length"], vals["width"]))
    tracks: list[Track] = []
    for tid, rs in rows.items():
        arr = np.array(sorted(rs))
        kind, length, width = info[tid]
        if arr.shape[0] < 2 or np.any(np.diff(arr[:, 0]) <= 0):
            problems.append(Problem(f"track {tid}", "fewer than two samples or repeated times"))
            continue
        if not (length > 0 and width > 0):
            problems.append(Problem(f"track {tid}", "length/width not > 0"))
            continue
        t, x, y, psi, v = (arr[:, j] for j in range(5))
        dx = np.gradient(x)
        dy = np.gradient(y)
        moving = np.hypot(dx, dy) > _MOVE_M
        heading = np.where(moving, np.arctan2(dy, dx), psi)
        a = np.gradient(v, t)
        tracks.append(
            Track(
                tid,
                "car" if kind == "priorityVehicle" else kind,
                length,
                width,
                t,
                x,
                y,
                heading,
                v,
                a,
            )
        )
    return Path(path).stem, tracks, problems
