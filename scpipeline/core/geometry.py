"""Geometry in path coordinates (docs/model.md section 1).

Each vehicle moves by arc length ``s`` (its front bumper) along a polyline path. A crossing
is described per episode by the two paths and, on each, the arc lengths at which the front
bumper enters the conflict area (``entry_s``) and reaches its far edge (``exit_s``). The
distance to the conflict area is ``L = entry_s - s``; a vehicle *reaches* the area when
``L <= 0`` and *clears* it when ``s >= exit_s + length`` (its rear has passed the far edge).

The paper's scenario (two straight perpendicular roads, :func:`paper_crossing`) is one case;
crossings at other angles and curved paths use :func:`crossing_from_paths`.
All arrays are batched over episodes: shape ``(B,)`` or ``(B, P)`` for ``P`` path points.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

from scpipeline.core import batch
from scpipeline.core.params import ScenarioParams

__all__ = [
    "Crossing",
    "Paths",
    "crossing_from_paths",
    "paper_crossing",
    "rectangles_overlap",
]

#: Half-length of the straight roads of the paper scenario, m (far beyond any protocol).
ROAD_HALF_LENGTH = 2000.0


@dataclass(frozen=True)
class Paths:
    """A batch of polyline paths: ``xy`` (B, P, 2) in m, ``s`` (B, P) cumulative arc length.

    Per-segment unit vectors and headings are precomputed once, so that :meth:`pose` costs
    a few array operations per call (it runs at every step of a rollout).
    """

    xy: np.ndarray
    s: np.ndarray
    _ux: np.ndarray = field(init=False, repr=False)
    _uy: np.ndarray = field(init=False, repr=False)
    _heading: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        d = np.diff(self.xy, axis=1)
        length = np.linalg.norm(d, axis=2)
        object.__setattr__(self, "_ux", d[..., 0] / length)
        object.__setattr__(self, "_uy", d[..., 1] / length)
        object.__setattr__(self, "_heading", np.arctan2(d[..., 1], d[..., 0]))

    @staticmethod
    def from_points(xy: np.ndarray) -> Paths:
        """Build from points (B, P, 2) or (P, 2); consecutive duplicates are not allowed."""
        xy = np.asarray(xy, dtype=float)
        if xy.ndim == 2:
            xy = xy[None]
        seg = np.linalg.norm(np.diff(xy, axis=1), axis=2)
        if np.any(seg <= 0):
            raise ValueError("path has repeated consecutive points (zero-length segment)")
        s = np.concatenate([np.zeros((xy.shape[0], 1)), np.cumsum(seg, axis=1)], axis=1)
        return Paths(xy=xy, s=s)

    @property
    def n(self) -> int:
        return int(self.xy.shape[0])

    def take(self, idx: np.ndarray | slice) -> Paths:
        """The paths ``idx``. Not :func:`batch.take`, which would build them afresh: the
        precomputed per-segment arrays are sliced instead of recomputed in __post_init__
        (the rollout takes a sub-batch at every decision step); the values are the same,
        the computation is per row."""
        sub = object.__new__(Paths)
        for name in ("xy", "s", "_ux", "_uy", "_heading"):
            object.__setattr__(sub, name, getattr(self, name)[idx])
        return sub

    @staticmethod
    def concat(parts: list[Paths]) -> Paths:
        """The paths of every part, in order: shorter ones are padded to the same number of
        points (their last segment extended in equal small steps, which keeps each shape
        exact), hence not :func:`batch.concat`."""
        n_pts = max(p.xy.shape[1] for p in parts)

        def pad(p: Paths) -> Paths:
            k = p.xy.shape[1]
            if k == n_pts:
                return p
            d = p.xy[:, -1] - p.xy[:, -2]
            d = d / np.linalg.norm(d, axis=1, keepdims=True)
            steps = np.arange(1, n_pts - k + 1)[None, :, None]
            extra = p.xy[:, -1:, :] + d[:, None, :] * steps * 1e-3
            return Paths.from_points(np.concatenate([p.xy, extra], axis=1))

        padded = [pad(p) for p in parts]
        return Paths(np.concatenate([p.xy for p in padded]), np.concatenate([p.s for p in padded]))

    def frame(
        self, s: np.ndarray, broadcast: bool = True
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Position and unit direction ``(x, y, cos h, sin h)`` at arc length ``s``.

        ``s`` has shape (B,) or (B, T). Beyond either end the path is extended along its end
        segment. ``broadcast=False``: for straight paths and (B, T) ``s`` the unit direction
        may come back as (B, 1), to be broadcast by the caller's arithmetic (the same values;
        ``np.broadcast_to`` costs more than the arithmetic on small batches).
        """
        s = np.asarray(s, dtype=float)
        if self.s.shape[1] == 2 and s.ndim == 1:  # one straight segment, (B,): per step
            x0, y0, s0, ux0, uy0 = self._first_segment
            ds = s - s0
            return x0 + ds * ux0, y0 + ds * uy0, ux0, uy0
        if self.s.shape[1] == 2:  # one straight segment: no lookup needed
            shape = (-1,) + (1,) * (s.ndim - 1)
            ux = self._ux[:, 0].reshape(shape)
            uy = self._uy[:, 0].reshape(shape)
            ds = s - self.s[:, 0].reshape(shape)
            x = self.xy[:, 0, 0].reshape(shape) + ds * ux
            y = self.xy[:, 0, 1].reshape(shape) + ds * uy
            if not broadcast:
                return x, y, ux, uy
            return x, y, np.broadcast_to(ux, s.shape), np.broadcast_to(uy, s.shape)
        inner = self.s[:, 1:-1]
        if s.ndim == 1:
            idx = np.sum(inner <= s[:, None], axis=1)[:, None]

            def pick(a: np.ndarray) -> np.ndarray:
                return np.take_along_axis(a, idx, axis=1)[:, 0]
        else:
            idx = np.sum(inner[:, None, :] <= s[:, :, None], axis=2)

            def pick(a: np.ndarray) -> np.ndarray:
                return np.take_along_axis(a, idx, axis=1)

        ux, uy = pick(self._ux), pick(self._uy)
        ds = s - pick(self.s[:, :-1])
        x = pick(self.xy[:, :-1, 0]) + ds * ux
        y = pick(self.xy[:, :-1, 1]) + ds * uy
        return x, y, ux, uy

    def frame_at(
        self, s: np.ndarray, rows: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`frame` for scattered points: arc lengths ``s`` (N,) on paths ``rows`` (N,).

        The same arithmetic as :meth:`frame` element by element (so the same bits), for
        metrics that only need a subset of the (B, T) steps.
        """
        if self.s.shape[1] == 2:
            x0, y0, s0, ux0, uy0 = self._first_segment
            ux, uy = ux0[rows], uy0[rows]
            ds = s - s0[rows]
            return x0[rows] + ds * ux, y0[rows] + ds * uy, ux, uy
        seg = np.sum(self.s[rows, 1:-1] <= s[:, None], axis=1)
        ux, uy = self._ux[rows, seg], self._uy[rows, seg]
        ds = s - self.s[rows, seg]
        return self.xy[rows, seg, 0] + ds * ux, self.xy[rows, seg, 1] + ds * uy, ux, uy

    @cached_property
    def _first_segment(self) -> tuple[np.ndarray, ...]:
        """Start point, start arc length and unit vector of the first segment, (B,) each,
        contiguous (1-D gathers are several times faster than gathers from (B, P, 2)), and
        read-only: :meth:`frame` returns the unit vectors themselves."""
        out = tuple(
            np.array(a, copy=True)
            for a in (
                self.xy[:, 0, 0],
                self.xy[:, 0, 1],
                self.s[:, 0],
                self._ux[:, 0],
                self._uy[:, 0],
            )
        )
        for a in out:
            a.flags.writeable = False
        return out

    def pose(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Position and heading (rad, counter-clockwise from +x) at arc length ``s``."""
        x, y, ux, uy = self.frame(s)
        return x, y, np.arctan2(uy, ux)

    def project(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Arc length of the nearest path point and the lateral offset, for (B,) or (B, T).

        The lateral offset is positive to the left of the path.
        """
        x = np.asarray(x, dtype=float)
        y = np.asarray(y, dtype=float)
        squeeze = x.ndim == 1
        if squeeze:
            x, y = x[:, None], y[:, None]
        p0 = self.xy[:, None, :-1, :]  # (B, 1, S, 2)
        d = np.diff(self.xy, axis=1)[:, None]  # (B, 1, S, 2)
        seg_len2 = np.sum(d * d, axis=-1)
        q = np.stack([x, y], axis=-1)[:, :, None, :]  # (B, T, 1, 2)
        t = np.sum((q - p0) * d, axis=-1) / seg_len2
        n_seg = d.shape[2]
        lo = np.zeros(n_seg)
        hi = np.ones(n_seg)
        lo[0] = -np.inf  # extend the first and last segments
        hi[-1] = np.inf
        t = np.clip(t, lo, hi)
        foot = p0 + t[..., None] * d
        dist2 = np.sum((q - foot) ** 2, axis=-1)
        k = np.argmin(dist2, axis=2)  # (B, T)
        tk = np.take_along_axis(t, k[..., None], axis=2)[..., 0]
        rows = np.arange(self.n)[:, None]
        s = self.s[rows, k] + tk * np.sqrt(seg_len2[:, 0][rows, k])
        dk = d[:, 0][rows, k]
        rel = q[:, :, 0, :] - np.take_along_axis(foot, k[..., None, None], axis=2)[:, :, 0, :]
        lateral = (dk[..., 0] * rel[..., 1] - dk[..., 1] * rel[..., 0]) / np.linalg.norm(
            dk, axis=-1
        )
        if squeeze:
            return s[:, 0], lateral[:, 0]
        return s, lateral


@dataclass(frozen=True)
class Crossing:
    """One crossing per episode: the two paths and the conflict area on each.

    ``*_entry_s``: arc length at which the front bumper reaches the conflict area, m (B,).
    ``*_exit_s``: arc length at which the front bumper reaches its far edge, m (B,).
    Vehicle dimensions are per episode (B,) in m. ``hv_l_front``: the front extent of the
    truck driver's blind zone per episode, m (None: ``L_front`` of Eq. 1 for the
    parameters' cab, docs/model.md section 2), so that trucks of different cabs run in
    one batch.
    """

    av_path: Paths
    hv_path: Paths
    av_entry_s: np.ndarray
    av_exit_s: np.ndarray
    hv_entry_s: np.ndarray
    hv_exit_s: np.ndarray
    av_length: np.ndarray
    av_width: np.ndarray
    hv_length: np.ndarray
    hv_width: np.ndarray
    #: Every row is the same crossing (:func:`paper_crossing`): a sub-batch is then a slice
    #: of the first rows (views, no gathers), which the rollout takes at every decision step.
    uniform: bool = field(default=False, metadata=batch.SHARED)
    hv_l_front: np.ndarray | None = None

    @property
    def n(self) -> int:
        return int(self.av_entry_s.shape[0])

    @property
    def av_conflict_length(self) -> np.ndarray:
        return self.av_exit_s - self.av_entry_s

    @property
    def hv_conflict_length(self) -> np.ndarray:
        return self.hv_exit_s - self.hv_entry_s

    def take(self, idx: np.ndarray | slice) -> Crossing:
        """The sub-batch of episodes ``idx``: :func:`batch.take`, except that of a uniform
        crossing it is a slice of the first rows (views instead of gathers, to be read
        only, as every Crossing is), and the paths keep their segments (:meth:`Paths.take`).
        """
        if self.uniform and not isinstance(idx, slice):
            rows = np.asarray(idx)
            first = slice(0, int(np.count_nonzero(rows)) if rows.dtype == bool else rows.size)
            out = batch.take(self, first)
            if self.hv_l_front is None:
                return out
            # The rows' own blind zones: the one per-episode field of a uniform crossing.
            return dataclasses.replace(out, hv_l_front=self.hv_l_front[rows])
        return batch.take(self, idx)

    def with_l_front(self, l_front: np.ndarray | float) -> Crossing:
        """This crossing with the truck's blind zone reaching ``l_front`` (m, per episode or
        one for all) ahead of its front bumper."""
        return dataclasses.replace(
            self, hv_l_front=np.asarray(l_front, dtype=float) * np.ones(self.n)
        )

    @cached_property
    def axis_starts(self) -> tuple[float, float, float, float] | None:
        """``(x_av, y_av, x_hv, y_hv)``, the start points of the paths, when the crossing is
        uniform with the AV on one straight segment along +y and the HV on one along +x,
        both with arc length 0 at their start (:func:`paper_crossing`); else None.

        Then the AV's position is ``(x_av, y_av + s_av)`` and the HV's ``(x_hv + s_hv,
        y_hv)`` with the very arithmetic of :meth:`Paths.frame` (the terms multiplied by an
        exact 0 or 1 drop out), which the visibility's fast path uses."""
        if not self.uniform or self.n == 0:
            return None
        av, hv = self.av_path, self.hv_path
        if av.s.shape[1] != 2 or hv.s.shape[1] != 2:
            return None
        if (av.s[0, 0], hv.s[0, 0]) != (0.0, 0.0):
            return None
        if (av._ux[0, 0], av._uy[0, 0], hv._ux[0, 0], hv._uy[0, 0]) != (0.0, 1.0, 1.0, 0.0):
            return None
        return (
            float(av.xy[0, 0, 0]),
            float(av.xy[0, 0, 1]),
            float(hv.xy[0, 0, 0]),
            float(hv.xy[0, 0, 1]),
        )

    def av_distance(self, s: np.ndarray) -> np.ndarray:
        """L_AV: AV front bumper to the conflict-area entry, m (negative once inside)."""
        return _col(self.av_entry_s, s) - s

    def hv_distance(self, s: np.ndarray) -> np.ndarray:
        """L_HV: HV front bumper to the conflict-area entry, m (negative once inside)."""
        return _col(self.hv_entry_s, s) - s

    def av_cleared(self, s: np.ndarray) -> np.ndarray:
        return s >= _col(self.av_exit_s + self.av_length, s)

    def hv_cleared(self, s: np.ndarray) -> np.ndarray:
        return s >= _col(self.hv_exit_s + self.hv_length, s)


def _col(per_episode: np.ndarray, like: np.ndarray) -> np.ndarray:
    """Broadcast a (B,) array against (B,) or (B, T)."""
    return per_episode if like.ndim == 1 else per_episode[:, None]


def paper_crossing(n: int, scenario: ScenarioParams | None = None) -> Crossing:
    """The paper's crossing (docs/model.md section 1), repeated for ``n`` episodes.

    HV along +x on ``y = -c/2``, AV along +y on ``x = +c/2``; conflict area
    ``x in [0, c], y in [-c, 0]``. Arc length 0 is ``ROAD_HALF_LENGTH`` before the centre.
    """
    sc = scenario or ScenarioParams()
    c = sc.lane_width
    r = ROAD_HALF_LENGTH
    hv_xy = np.array([[-r, -c / 2], [r, -c / 2]])
    av_xy = np.array([[c / 2, -r], [c / 2, r]])
    ones = np.ones(n)
    return Crossing(
        av_path=Paths.from_points(np.broadcast_to(av_xy, (n, 2, 2)).copy()),
        hv_path=Paths.from_points(np.broadcast_to(hv_xy, (n, 2, 2)).copy()),
        av_entry_s=ones * (r - c),
        av_exit_s=ones * r,
        hv_entry_s=ones * r,
        hv_exit_s=ones * (r + c),
        av_length=ones * sc.av_length,
        av_width=ones * sc.av_width,
        hv_length=ones * sc.hv_length,
        hv_width=ones * sc.hv_width,
        uniform=True,
    )


def _swept_interval(
    path: Paths, other: Paths, half_width_self: float, half_width_other: float, step: float
) -> tuple[float, float] | None:
    """Arc-length interval of ``path`` (front bumper) in which its swept corridor of half
    width ``half_width_self`` overlaps the corridor of ``other`` (half width
    ``half_width_other``). ``None`` if the corridors never overlap.
    """
    total = float(path.s[0, -1])
    s = np.arange(0.0, total + step / 2, step)
    x, y, h = path.pose(s[None, :])
    # The front edge's two corners and centre sample the corridor across its width.
    offsets = np.array([-half_width_self, 0.0, half_width_self])
    px = x[0][:, None] - np.sin(h[0])[:, None] * offsets
    py = y[0][:, None] + np.cos(h[0])[:, None] * offsets
    n_pts = px.size
    so, lat = other.project(px.reshape(1, n_pts), py.reshape(1, n_pts))
    inside = (np.abs(lat[0]) <= half_width_other) & (so[0] >= 0) & (so[0] <= other.s[0, -1])
    hit = inside.reshape(px.shape).any(axis=1)
    if not hit.any():
        return None
    idx = np.flatnonzero(hit)
    return float(s[idx[0]]), float(s[idx[-1]])


def crossing_from_paths(
    av_xy: np.ndarray,
    hv_xy: np.ndarray,
    *,
    av_length: float,
    av_width: float,
    hv_length: float,
    hv_width: float,
    av_corridor_width: float | None = None,
    hv_corridor_width: float | None = None,
    step: float = 0.05,
) -> Crossing | None:
    """A crossing of two arbitrary polyline paths (P, 2), at any angle, curved included.

    Each vehicle sweeps a corridor along its path: its lane when ``*_corridor_width`` is
    given (the paper's crossing: both lane widths ``c``), else its own width. The conflict
    area on each path is the arc-length interval in which that corridor's front edge lies
    inside the other corridor: entry = first such front position, exit = last. Returns
    ``None`` when the corridors never overlap. Resolution ``step`` m.
    """
    av = Paths.from_points(av_xy)
    hv = Paths.from_points(hv_xy)
    av_half = (av_width if av_corridor_width is None else av_corridor_width) / 2
    hv_half = (hv_width if hv_corridor_width is None else hv_corridor_width) / 2
    av_iv = _swept_interval(av, hv, av_half, hv_half, step)
    hv_iv = _swept_interval(hv, av, hv_half, av_half, step)
    if av_iv is None or hv_iv is None:
        return None
    one = np.ones(1)
    return Crossing(
        av_path=av,
        hv_path=hv,
        av_entry_s=one * av_iv[0],
        av_exit_s=one * max(av_iv[1], av_iv[0] + step),
        hv_entry_s=one * hv_iv[0],
        hv_exit_s=one * max(hv_iv[1], hv_iv[0] + step),
        av_length=one * av_length,
        av_width=one * av_width,
        hv_length=one * hv_length,
        hv_width=one * hv_width,
    )


def concat(crossings: list[Crossing]) -> Crossing:
    """Stack crossings into one batch: :func:`batch.concat`, with the paths padded to the
    same number of points (:meth:`Paths.concat`); the result is not uniform, as its rows
    differ in general."""
    return dataclasses.replace(batch.concat(crossings), uniform=False)


def rectangles_overlap(
    ax: np.ndarray,
    ay: np.ndarray,
    a_cos: np.ndarray,
    a_sin: np.ndarray,
    a_len: np.ndarray,
    a_wid: np.ndarray,
    bx: np.ndarray,
    by: np.ndarray,
    b_cos: np.ndarray,
    b_sin: np.ndarray,
    b_len: np.ndarray,
    b_wid: np.ndarray,
) -> np.ndarray:
    """Footprint overlap of two vehicles given their FRONT-bumper centres and unit heading
    vectors. Separating-axis test for oriented rectangles; any broadcastable shapes."""
    dx = (bx - b_cos * b_len / 2) - (ax - a_cos * a_len / 2)
    dy = (by - b_sin * b_len / 2) - (ay - a_sin * a_len / 2)
    sep = np.zeros(np.broadcast(ax, bx, dx).shape, dtype=bool)
    for ux, uy in ((a_cos, a_sin), (-a_sin, a_cos), (b_cos, b_sin), (-b_sin, b_cos)):
        ra = a_len / 2 * np.abs(a_cos * ux + a_sin * uy) + a_wid / 2 * np.abs(
            -a_sin * ux + a_cos * uy
        )
        rb = b_len / 2 * np.abs(b_cos * ux + b_sin * uy) + b_wid / 2 * np.abs(
            -b_sin * ux + b_cos * uy
        )
        sep |= np.abs(dx * ux + dy * uy) > ra + rb
    return ~sep
