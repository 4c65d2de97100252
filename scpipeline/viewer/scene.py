"""The geometry of an episode as Foxglove scene entities (well-known schemas).

Frames: ``world`` is the crossing's frame (docs/model.md section 1, z up); each vehicle of
each run has a frame ``<run>/av`` or ``<run>/hv`` whose origin is its front-bumper centre,
x forward and y to the left: for the truck that is the truck frame ``(u, v)`` of the
blind zone (docs/model.md section 2), so the blind zone is drawn in it as the model
defines it and follows the truck through its ``foxglove.FrameTransform``.

Colours: each run in its algorithm's colour (:data:`scpipeline.viz.style.COLORS`), a
replay against the reactive truck in a lighter tint of it, the logged run in dark grey.
"""

from __future__ import annotations

from typing import Final

import numpy as np
from foxglove import messages

from scpipeline.core import geometry, visibility
from scpipeline.core.params import CabParams
from scpipeline.viz import style

__all__ = [
    "HEIGHTS_M",
    "LOGGED_COLOR",
    "blind_zone_bands",
    "blind_zone_outline",
    "conflict_area",
    "crossing_entities",
    "event_marker",
    "frame_transform",
    "run_color",
    "run_entities",
    "to_world",
]

#: Drawn heights of the AV and the truck, m (the model is planar: display only).
HEIGHTS_M: Final = {"av": 1.5, "hv": 3.0}
LOGGED_COLOR: Final = "#444444"
#: How much white a reactive-truck replay's colour is mixed with.
REACTIVE_TINT: Final = 0.45
_TRUCK_COLOR: Final = "#202020"
_AREA_COLOR: Final = "#e0a030"


def run_color(algorithm: str, hv_mode: str) -> str:
    """The colour of a run (``hv_mode == ""``: the logged run), as ``#rrggbb``."""
    if hv_mode == "":
        return LOGGED_COLOR
    base = style.color(algorithm)
    if hv_mode != "reactive":
        return base
    rgb = np.array([int(base[i : i + 2], 16) for i in (1, 3, 5)], dtype=float)
    mixed = np.rint(rgb + (255.0 - rgb) * REACTIVE_TINT).astype(int)
    return "#" + "".join(f"{int(c):02x}" for c in mixed)


def _color(hex_rgb: str, alpha: float) -> messages.Color:
    r, g, b = (int(hex_rgb[i : i + 2], 16) / 255.0 for i in (1, 3, 5))
    return messages.Color(r=r, g=g, b=b, a=alpha)


def blind_zone_bands(cab: CabParams) -> list[tuple[float, float, float, float]]:
    """The blind zone as the union of three rectangles ``(u0, u1, v0, v1)`` in the truck
    frame, m: the front band and the left and right bands beside the cab (docs/model.md
    section 2; extents from :func:`scpipeline.core.visibility.blind_zone`, Eq. 1)."""
    l_left, l_right, l_front = visibility.blind_zone(cab)
    half = cab.w / 2
    return [
        (0.0, l_front, -(half + l_right), half + l_left),
        (-cab.cab_length, 0.0, half, half + l_left),
        (-cab.cab_length, 0.0, -(half + l_right), -half),
    ]


def blind_zone_outline(cab: CabParams) -> np.ndarray:
    """The outline of :func:`blind_zone_bands` (8, 2): ``(u, v)`` corners, m, counter-
    clockwise, starting at the front left corner."""
    l_left, l_right, l_front = visibility.blind_zone(cab)
    half, back = cab.w / 2, -cab.cab_length
    left, right = half + l_left, -(half + l_right)
    return np.array(
        [
            (l_front, left),
            (back, left),
            (back, half),
            (0.0, half),
            (0.0, -half),
            (back, -half),
            (back, right),
            (l_front, right),
        ]
    )


def to_world(
    x: float, y: float, cos: float, sin: float, uv: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Truck-frame points ``uv`` (N, 2) in the world, for a truck whose front-bumper
    centre is ``(x, y)`` with unit heading ``(cos, sin)``: the inverse of
    :func:`scpipeline.core.visibility.truck_frame`."""
    u, v = uv[:, 0], uv[:, 1]
    return x + u * cos - v * sin, y + u * sin + v * cos


def conflict_area(crossing: geometry.Crossing) -> np.ndarray:
    """Corners (4, 2) of the conflict area of row 0 of a crossing whose paths are straight
    through it, m: the AV's conflict interval across the HV's (docs/model.md section 1)."""
    mid_av = (crossing.av_entry_s[:1] + crossing.av_exit_s[:1]) / 2
    mid_hv = (crossing.hv_entry_s[:1] + crossing.hv_exit_s[:1]) / 2
    ax, ay, ac, as_ = (float(a[0]) for a in crossing.av_path.take(slice(0, 1)).frame(mid_av))
    _, _, hc, hs = (float(a[0]) for a in crossing.hv_path.take(slice(0, 1)).frame(mid_hv))
    la = float(crossing.av_conflict_length[0]) / 2
    lh = float(crossing.hv_conflict_length[0]) / 2
    return np.array(
        [
            (ax + sa * la * ac + sh * lh * hc, ay + sa * la * as_ + sh * lh * hs)
            for sa, sh in ((-1, -1), (-1, 1), (1, 1), (1, -1))
        ]
    )


def _timestamp(t_ns: int) -> messages.Timestamp:
    return messages.Timestamp(t_ns // 1_000_000_000, t_ns % 1_000_000_000)


def _point(x: float, y: float, z: float = 0.0) -> messages.Point3:
    return messages.Point3(x=float(x), y=float(y), z=float(z))


def frame_transform(
    child: str, x: float, y: float, cos: float, sin: float, t_ns: int, parent: str = "world"
) -> messages.FrameTransform:
    """The pose of frame ``child`` in ``parent``: translation ``(x, y, 0)`` m and a
    rotation about z by the heading ``atan2(sin, cos)``."""
    half = float(np.arctan2(sin, cos)) / 2
    return messages.FrameTransform(
        timestamp=_timestamp(t_ns),
        parent_frame_id=parent,
        child_frame_id=child,
        translation=messages.Vector3(x=float(x), y=float(y), z=0.0),
        rotation=messages.Quaternion(x=0.0, y=0.0, z=float(np.sin(half)), w=float(np.cos(half))),
    )


def _box(
    length: float, width: float, height: float, color: messages.Color
) -> messages.CubePrimitive:
    """A vehicle's footprint box in its own frame (origin at the front-bumper centre)."""
    return messages.CubePrimitive(
        pose=messages.Pose(
            position=messages.Vector3(x=-length / 2, y=0.0, z=height / 2),
            orientation=messages.Quaternion(x=0.0, y=0.0, z=0.0, w=1.0),
        ),
        size=messages.Vector3(x=length, y=width, z=height),
        color=color,
    )


def _rectangles(
    rects: list[tuple[float, float, float, float]], color: messages.Color, z: float
) -> messages.TriangleListPrimitive:
    points: list[messages.Point3] = []
    for u0, u1, v0, v1 in rects:
        a, b, c, d = _point(u0, v0, z), _point(u1, v0, z), _point(u1, v1, z), _point(u0, v1, z)
        points += [a, b, c, a, c, d]
    return messages.TriangleListPrimitive(points=points, color=color)


def _loop(xy: np.ndarray, color: messages.Color, z: float) -> messages.LinePrimitive:
    return messages.LinePrimitive(
        type=messages.LinePrimitiveLineType.LineLoop,
        thickness=0.08,
        points=[_point(x, y, z) for x, y in xy],
        color=color,
    )


def run_entities(
    run: str,
    label: str,
    color: str,
    dims: dict[str, tuple[float, float]],
    cab: CabParams,
    hidden: bool,
    t_ns: int,
) -> messages.SceneUpdate:
    """The AV (box and label), the truck (box) and the truck's blind zone of one run,
    each locked to its vehicle's frame; the blind zone is filled more strongly while the
    AV is hidden in it. ``dims``: ``{"av": (length, width), "hv": (...)}`` in m."""
    stamp = _timestamp(t_ns)
    (al, aw), (hl, hw) = dims["av"], dims["hv"]
    zone = _color(color, 0.45 if hidden else 0.15)
    av = messages.SceneEntity(
        timestamp=stamp,
        frame_id=f"{run}/av",
        id=f"{run}/av",
        frame_locked=True,
        cubes=[_box(al, aw, HEIGHTS_M["av"], _color(color, 0.9))],
        texts=[
            messages.TextPrimitive(
                pose=messages.Pose(
                    position=messages.Vector3(x=-al / 2, y=0.0, z=HEIGHTS_M["av"] + 1.0),
                    orientation=messages.Quaternion(x=0.0, y=0.0, z=0.0, w=1.0),
                ),
                billboard=True,
                font_size=14.0,
                scale_invariant=True,
                color=_color(color, 1.0),
                text=label,
            )
        ],
    )
    hv = messages.SceneEntity(
        timestamp=stamp,
        frame_id=f"{run}/hv",
        id=f"{run}/hv",
        frame_locked=True,
        cubes=[_box(hl, hw, HEIGHTS_M["hv"], _color(_TRUCK_COLOR, 0.55))],
    )
    blind = messages.SceneEntity(
        timestamp=stamp,
        frame_id=f"{run}/hv",
        id=f"{run}/blind_zone",
        frame_locked=True,
        triangles=[_rectangles(blind_zone_bands(cab), zone, 0.02)],
        lines=[_loop(blind_zone_outline(cab), _color(color, 0.9), 0.03)],
    )
    return messages.SceneUpdate(entities=[av, hv, blind])


def crossing_entities(
    crossing: geometry.Crossing, t_ns: int, frames: tuple[str, ...] = ("world",)
) -> messages.SceneUpdate:
    """The conflict area and the two paths near it (60 m either side), once in each of
    ``frames`` (each run's own crossing: its origin frame; entity ``conflict_area`` in
    ``world``, ``<frame>/conflict_area`` in another)."""
    return messages.SceneUpdate(
        entities=[
            _crossing_entity(
                crossing, t_ns, f, "conflict_area" if f == "world" else f"{f}/conflict_area"
            )
            for f in frames
        ]
    )


def event_marker(
    frame: str, entity_id: str, label: str, x: float, y: float, color: str, t_ns: int
) -> messages.SceneUpdate:
    """A marker of an event of a run at ``(x, y)`` (the AV's front bumper) in ``frame``: a
    sphere and its label, shown from the event's time on."""
    pose = messages.Pose(
        position=messages.Vector3(x=float(x), y=float(y), z=2.5),
        orientation=messages.Quaternion(x=0.0, y=0.0, z=0.0, w=1.0),
    )
    entity = messages.SceneEntity(
        timestamp=_timestamp(t_ns),
        frame_id=frame,
        id=entity_id,
        spheres=[
            messages.SpherePrimitive(
                pose=pose, size=messages.Vector3(x=1.2, y=1.2, z=1.2), color=_color(color, 0.9)
            )
        ],
        texts=[
            messages.TextPrimitive(
                pose=pose,
                billboard=True,
                font_size=12.0,
                scale_invariant=True,
                color=_color(color, 1.0),
                text=label,
            )
        ],
        metadata=[messages.KeyValuePair(key="event", value=label)],
    )
    return messages.SceneUpdate(entities=[entity])


def _crossing_entity(
    crossing: geometry.Crossing, t_ns: int, frame: str, entity_id: str
) -> messages.SceneEntity:
    """The conflict area and the two paths near it in ``frame``."""
    stamp = _timestamp(t_ns)
    area = conflict_area(crossing)
    lines = []
    for path, entry in (
        (crossing.av_path, crossing.av_entry_s),
        (crossing.hv_path, crossing.hv_entry_s),
    ):
        s = float(entry[0]) + np.array([-60.0, 60.0])
        x, y, _, _ = path.take(slice(0, 1)).frame(s[None])
        lines.append(
            messages.LinePrimitive(
                type=messages.LinePrimitiveLineType.LineStrip,
                thickness=0.05,
                points=[_point(a, b) for a, b in zip(x[0], y[0], strict=True)],
                color=_color("#808080", 0.8),
            )
        )
    return messages.SceneEntity(
        timestamp=stamp,
        frame_id=frame,
        id=entity_id,
        triangles=[
            messages.TriangleListPrimitive(
                points=[_point(area[i, 0], area[i, 1], 0.01) for i in (0, 1, 2, 0, 2, 3)],
                color=_color(_AREA_COLOR, 0.35),
            )
        ],
        lines=[_loop(area, _color(_AREA_COLOR, 1.0), 0.015), *lines],
    )
