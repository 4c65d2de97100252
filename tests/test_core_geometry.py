"""Geometry in path coordinates (scpipeline.core.geometry), docs/model.md section 1."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from scpipeline.core import geometry
from scpipeline.core.geometry import Paths, crossing_from_paths, paper_crossing
from scpipeline.core.params import ScenarioParams

C = 3.5


def test_paper_crossing_conflict_area_and_distances() -> None:
    cr = paper_crossing(2)
    assert cr.n == 2
    # HV along +x on y = -c/2
    x, y, h = cr.hv_path.pose(cr.hv_entry_s)
    np.testing.assert_allclose(x, 0.0, atol=1e-9)
    np.testing.assert_allclose(y, -C / 2)
    np.testing.assert_allclose(h, 0.0)
    x, _, _ = cr.hv_path.pose(cr.hv_exit_s)
    np.testing.assert_allclose(x, C, atol=1e-9)
    # AV along +y on x = +c/2, entry at y = -c, far edge at y = 0
    x, y, h = cr.av_path.pose(cr.av_entry_s)
    np.testing.assert_allclose(x, C / 2)
    np.testing.assert_allclose(y, -C, atol=1e-9)
    np.testing.assert_allclose(h, math.pi / 2)
    _, y, _ = cr.av_path.pose(cr.av_exit_s)
    np.testing.assert_allclose(y, 0.0, atol=1e-9)
    np.testing.assert_allclose(cr.av_conflict_length, C)
    np.testing.assert_allclose(cr.hv_conflict_length, C)
    # L_HV = -x_front, L_AV = -c - y_front, for fronts before and inside the area
    s = np.array([1900.0, 2001.0])
    x, _, _ = cr.hv_path.pose(s)
    np.testing.assert_allclose(cr.hv_distance(s), -x, atol=1e-9)
    _, y, _ = cr.av_path.pose(s)
    np.testing.assert_allclose(cr.av_distance(s), -C - y, atol=1e-9)
    # (B, T) distances
    st2 = np.array([[1900.0, 1990.0], [2000.0, 2005.0]])
    assert cr.hv_distance(st2).shape == (2, 2)
    # vehicle defaults
    np.testing.assert_allclose(cr.av_length, 4.6)
    np.testing.assert_allclose(cr.hv_length, 12.0)
    np.testing.assert_allclose(cr.av_width, 1.8)
    np.testing.assert_allclose(cr.hv_width, 2.5)


def test_cleared_after_conflict_length_plus_vehicle_length() -> None:
    cr = paper_crossing(1)
    entry = cr.av_entry_s[0]
    assert not cr.av_cleared(np.array([entry + C + 4.6 - 1e-6]))[0]
    assert cr.av_cleared(np.array([entry + C + 4.6]))[0]
    entry = cr.hv_entry_s[0]
    assert not cr.hv_cleared(np.array([entry + C + 12.0 - 1e-6]))[0]
    assert cr.hv_cleared(np.array([entry + C + 12.0]))[0]


def test_paper_crossing_follows_the_lane_width() -> None:
    cr = paper_crossing(1, ScenarioParams(lane_width=4.0))
    x, y, _ = cr.av_path.pose(cr.av_entry_s)
    assert x[0] == pytest.approx(2.0) and y[0] == pytest.approx(-4.0)
    assert cr.hv_conflict_length[0] == pytest.approx(4.0)


# --- polyline paths ---------------------------------------------------------------------------

CORNER = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 5.0], [4.0, 13.0]])  # lengths 10, 5, 10


def test_pose_on_a_polyline_with_corners() -> None:
    p = Paths.from_points(CORNER)
    np.testing.assert_allclose(p.s[0], [0.0, 10.0, 15.0, 25.0])
    x, y, h = p.pose(np.array([[3.0, 10.0, 12.0, 20.0, 27.0, -2.0]]))
    np.testing.assert_allclose(x[0], [3.0, 10.0, 10.0, 7.0, 4.0 - 1.2, -2.0], atol=1e-12)
    np.testing.assert_allclose(y[0], [0.0, 0.0, 2.0, 9.0, 13.0 + 1.6, 0.0], atol=1e-12)
    h_diag = math.atan2(8.0, -6.0)
    np.testing.assert_allclose(h[0], [0.0, math.pi / 2, math.pi / 2, h_diag, h_diag, 0.0])
    # (B,) input and frame() unit vectors
    x1, y1, cx, sx = p.frame(np.array([12.0]))
    assert (x1[0], y1[0], cx[0], sx[0]) == pytest.approx((10.0, 2.0, 0.0, 1.0))


@settings(max_examples=100, deadline=None)
@given(s=st.floats(0.0, 25.0))
def test_project_inverts_pose(s: float) -> None:
    p = Paths.from_points(CORNER)
    x, y, _ = p.pose(np.array([s]))
    s2, lat2 = p.project(x, y)
    assert s2[0] == pytest.approx(s, abs=1e-9)
    assert lat2[0] == pytest.approx(0.0, abs=1e-9)


#: Arc lengths on CORNER more than 1 m from its corners (at 10 and 15 m), where a point
#: off the path by up to 0.4 m projects back onto the same segment.
AWAY_FROM_CORNERS = st.floats(0.0, 9.0) | st.floats(11.0, 14.0) | st.floats(16.0, 25.0)


@settings(max_examples=100, deadline=None)
@given(s=AWAY_FROM_CORNERS, lat=st.floats(-0.4, 0.4))
def test_project_recovers_a_lateral_offset(s: float, lat: float) -> None:
    """An offset to the left (positive) of the path is recovered with the arc length."""
    p = Paths.from_points(CORNER)
    x, y, h = p.pose(np.array([s]))
    px = x - np.sin(h) * lat
    py = y + np.cos(h) * lat
    s3, lat3 = p.project(px, py)
    assert s3[0] == pytest.approx(s, abs=1e-9)
    assert lat3[0] == pytest.approx(lat, abs=1e-9)


def test_repeated_points_are_refused() -> None:
    with pytest.raises(ValueError):
        Paths.from_points(np.array([[0.0, 0.0], [0.0, 0.0], [1.0, 0.0]]))


# --- crossings of arbitrary paths -------------------------------------------------------------


def _paper_paths() -> tuple[np.ndarray, np.ndarray]:
    r = 200.0
    av = np.array([[C / 2, -r], [C / 2, r]])
    hv = np.array([[-r, -C / 2], [r, -C / 2]])
    return av, hv


def test_crossing_from_paths_perpendicular_lane_wide_corridors() -> None:
    # With corridors as wide as the lanes the conflict area is the paper's c x c square.
    av, hv = _paper_paths()
    step = 0.05
    cr = crossing_from_paths(
        av, hv, av_length=4.6, av_width=C, hv_length=12.0, hv_width=C, step=step
    )
    assert cr is not None
    r = 200.0
    assert cr.av_entry_s[0] == pytest.approx(r - C, abs=step + 1e-9)
    assert cr.av_exit_s[0] == pytest.approx(r, abs=step + 1e-9)
    assert cr.hv_entry_s[0] == pytest.approx(r, abs=step + 1e-9)
    assert cr.hv_exit_s[0] == pytest.approx(r + C, abs=step + 1e-9)


def test_crossing_from_paths_perpendicular_vehicle_corridors() -> None:
    # The docstring's definition: the other vehicle's corridor (its width) -> for the AV,
    # front y in [-c/2 - 1.25, -c/2 + 1.25]; for the HV, front x in [c/2 - 0.9, c/2 + 0.9].
    av, hv = _paper_paths()
    step = 0.05
    cr = crossing_from_paths(
        av, hv, av_length=4.6, av_width=1.8, hv_length=12.0, hv_width=2.5, step=step
    )
    assert cr is not None
    r = 200.0
    assert cr.av_entry_s[0] == pytest.approx(r - C / 2 - 1.25, abs=step + 1e-9)
    assert cr.av_exit_s[0] == pytest.approx(r - C / 2 + 1.25, abs=step + 1e-9)
    assert cr.hv_entry_s[0] == pytest.approx(r + C / 2 - 0.9, abs=step + 1e-9)
    assert cr.hv_exit_s[0] == pytest.approx(r + C / 2 + 0.9, abs=step + 1e-9)
    np.testing.assert_allclose(cr.av_width, 1.8)


def test_crossing_from_paths_perpendicular_reproduces_paper_with_vehicle_dims() -> None:
    # With the lanes as corridors (width c) the paper's conflict area comes back exactly,
    # and the vehicles keep their own footprints.
    av, hv = _paper_paths()
    cr = crossing_from_paths(
        av,
        hv,
        av_length=4.6,
        av_width=1.8,
        hv_length=12.0,
        hv_width=2.5,
        av_corridor_width=C,
        hv_corridor_width=C,
    )
    assert cr is not None
    assert cr.av_entry_s[0] == pytest.approx(200.0 - C, abs=0.05)
    assert cr.hv_entry_s[0] == pytest.approx(200.0, abs=0.05)
    assert cr.av_exit_s[0] == pytest.approx(200.0, abs=0.05)
    assert cr.hv_exit_s[0] == pytest.approx(200.0 + C, abs=0.05)
    np.testing.assert_allclose([cr.av_width[0], cr.hv_width[0]], [1.8, 2.5])


def test_crossing_from_paths_60_degrees() -> None:
    ang = math.radians(60.0)
    d = np.array([math.cos(ang), math.sin(ang)])
    r = 100.0
    av = np.array([-r * d, r * d])  # through the origin at 60 deg to the HV
    hv = np.array([[-r, 0.0], [r, 0.0]])
    hw_av, hw_hv = 0.9, 1.25
    step = 0.02
    cr = crossing_from_paths(
        av, hv, av_length=4.6, av_width=2 * hw_av, hv_length=12.0, hv_width=2 * hw_hv, step=step
    )
    assert cr is not None
    # AV front edge (centre at u d, corners +-hw_av n) first/last touches |y| <= hw_hv
    u_in = (-hw_hv - hw_av * math.cos(ang)) / math.sin(ang)
    u_out = (hw_hv + hw_av * math.cos(ang)) / math.sin(ang)
    assert cr.av_entry_s[0] == pytest.approx(r + u_in, abs=step + 1e-9)
    assert cr.av_exit_s[0] == pytest.approx(r + u_out, abs=step + 1e-9)
    # HV front edge (x, +-hw_hv) within hw_av of the AV line: |x sin - y cos| <= hw_av
    x_in = -(hw_av + hw_hv * math.cos(ang)) / math.sin(ang)
    x_out = (hw_av + hw_hv * math.cos(ang)) / math.sin(ang)
    assert cr.hv_entry_s[0] == pytest.approx(r + x_in, abs=step + 1e-9)
    assert cr.hv_exit_s[0] == pytest.approx(r + x_out, abs=step + 1e-9)


def test_crossing_from_paths_curved_path() -> None:
    # AV on a quarter circle of radius R around (0, -R0): from (R, -R0) turning left to
    # (0, R - R0); the HV goes straight along y = 0 through it.
    R, R0 = 20.0, 10.0
    phi = np.linspace(0.0, math.pi / 2, 400)
    arc = np.stack([R * np.cos(phi), R * np.sin(phi) - R0], axis=1)
    lead_in = np.array([[R, -R0 - 30.0]])
    av = np.concatenate([lead_in, arc])
    hv = np.array([[-50.0, 0.0], [50.0, 0.0]])
    hw_av, hw_hv = 0.9, 1.25
    step = 0.02
    cr = crossing_from_paths(
        av, hv, av_length=4.6, av_width=2 * hw_av, hv_length=12.0, hv_width=2 * hw_hv, step=step
    )
    assert cr is not None
    # Oracle: front edge at angle phi spans radii R -+ hw_av; its y range is
    # [(R - hw) sin phi, (R + hw) sin phi] - R0. Entry: (R + hw) sin phi - R0 = -hw_hv;
    # exit: (R - hw) sin phi - R0 = hw_hv. Arc length = 30 + R phi.
    phi_in = math.asin((R0 - hw_hv) / (R + hw_av))
    phi_out = math.asin((R0 + hw_hv) / (R - hw_av))
    tol = step + 0.01  # sampling plus the polyline's chord error
    assert cr.av_entry_s[0] == pytest.approx(30.0 + R * phi_in, abs=tol)
    assert cr.av_exit_s[0] == pytest.approx(30.0 + R * phi_out, abs=tol)

    # HV front edge (x, +-hw_hv) is within hw_av of the circle: | |q - centre| - R | <= hw_av.
    # Entry: the nearest of its points first reaches radius R - hw_av.
    def first_x(xs: np.ndarray) -> float:
        for x in xs:
            pts = [(x, -hw_hv), (x, 0.0), (x, hw_hv)]
            if any(abs(math.hypot(px, py + R0) - R) <= hw_av and px >= 0 for px, py in pts):
                return float(x)
        return math.nan

    xs = np.arange(-50.0, 50.0, 0.001)
    x_in = first_x(xs)
    x_out = first_x(xs[::-1])
    assert cr.hv_entry_s[0] == pytest.approx(50.0 + x_in, abs=tol)
    assert cr.hv_exit_s[0] == pytest.approx(50.0 + x_out, abs=tol)


def test_crossing_from_paths_parallel_paths_do_not_cross() -> None:
    av = np.array([[0.0, 10.0], [100.0, 10.0]])
    hv = np.array([[0.0, 0.0], [100.0, 0.0]])
    assert (
        crossing_from_paths(av, hv, av_length=4.6, av_width=1.8, hv_length=12.0, hv_width=2.5)
        is None
    )


# --- footprints -------------------------------------------------------------------------------


def _ov(a: tuple[float, ...], b: tuple[float, ...]) -> bool:
    """a, b = (x_front, y_front, heading_rad, length, width)."""
    ax, ay, ah, al, aw = (np.array(v) for v in a)
    bx, by, bh, bl, bw = (np.array(v) for v in b)
    return bool(
        geometry.rectangles_overlap(
            ax, ay, np.cos(ah), np.sin(ah), al, aw, bx, by, np.cos(bh), np.sin(bh), bl, bw
        )
    )


def test_rectangles_overlap_simple_cases() -> None:
    # same lane, heading +x: A occupies x in [6, 10], B in [0, 4.6] -> apart; B up to 7 -> hit
    assert not _ov((10.0, 0.0, 0.0, 4.0, 2.0), (4.6, 0.0, 0.0, 4.6, 1.8))
    assert _ov((10.0, 0.0, 0.0, 4.0, 2.0), (7.0, 0.0, 0.0, 4.6, 1.8))
    # side by side: lateral gap 2.0 - 1.0 - 0.9 = 0.1 -> apart; 1.8 -> overlap
    assert not _ov((10.0, 0.0, 0.0, 4.0, 2.0), (10.0, 2.0, 0.0, 4.0, 1.8))
    assert _ov((10.0, 0.0, 0.0, 4.0, 2.0), (10.0, 1.8, 0.0, 4.0, 1.8))
    # perpendicular (paper scenario): HV front x = 2 on y = -1.75, AV front y = -1.5 on
    # x = 1.75 -> overlap; AV front still at y = -3.5 - 0.1 -> apart
    hv = (2.0, -1.75, 0.0, 12.0, 2.5)
    assert _ov(hv, (1.75, -1.5, math.pi / 2, 4.6, 1.8))
    assert not _ov(hv, (1.75, -3.1, math.pi / 2, 4.6, 1.8))
    # rotated 45 deg: a square's corner pokes into the other only when close enough
    sq = (0.5, 0.0, 0.0, 1.0, 1.0)  # occupies [-0.5, 0.5]^2
    diag = math.sqrt(2) / 2  # half-diagonal of a unit square
    # a unit square rotated 45 deg centred at (0.5 + diag + 0.01, 0): corner at x = 0.51 > 0.5
    cx = 0.5 + diag + 0.01
    front = (cx + 0.5 * math.cos(math.pi / 4), 0.5 * math.sin(math.pi / 4))
    assert not _ov(sq, (front[0], front[1], math.pi / 4, 1.0, 1.0))
    cx = 0.5 + diag - 0.01
    front = (cx + 0.5 * math.cos(math.pi / 4), 0.5 * math.sin(math.pi / 4))
    assert _ov(sq, (front[0], front[1], math.pi / 4, 1.0, 1.0))


def test_rectangles_overlap_broadcasts() -> None:
    bx = np.array([[4.6, 7.0, 20.0]])
    got = geometry.rectangles_overlap(
        np.array([[10.0]]),
        np.zeros((1, 1)),
        np.ones((1, 1)),
        np.zeros((1, 1)),
        4.0,
        2.0,
        bx,
        np.zeros((1, 3)),
        np.ones((1, 3)),
        np.zeros((1, 3)),
        4.6,
        1.8,
    )
    assert got.shape == (1, 3)
    np.testing.assert_array_equal(got[0], [False, True, False])


def _general(c: geometry.Crossing) -> geometry.Crossing:
    """The same crossing, not marked uniform (every fast path off)."""
    return dataclasses.replace(c, uniform=False)


def test_uniform_take_equals_the_gathered_rows() -> None:
    c = paper_crossing(7)
    for idx in (np.array([6, 0, 3]), np.array([True, False] * 3 + [True]), np.array([], int)):
        fast, slow = c.take(idx), _general(c).take(idx)
        assert fast.uniform and not slow.uniform and fast.n == slow.n
        for f in dataclasses.fields(geometry.Crossing):
            if f.name in ("av_path", "hv_path"):
                for p, q in ((fast.av_path, slow.av_path), (fast.hv_path, slow.hv_path)):
                    np.testing.assert_array_equal(p.xy, q.xy)
                    np.testing.assert_array_equal(p.s, q.s)
            elif f.name != "uniform":
                np.testing.assert_array_equal(getattr(fast, f.name), getattr(slow, f.name))


def test_axis_starts_only_for_the_papers_layout() -> None:
    c = paper_crossing(3)
    assert c.axis_starts == (C / 2, -geometry.ROAD_HALF_LENGTH, -geometry.ROAD_HALF_LENGTH, -C / 2)
    assert _general(c).axis_starts is None
    # A crossing at another angle, or concatenated crossings, take the general path.
    other = crossing_from_paths(
        np.array([[0.0, -50.0], [30.0, 50.0]]),
        np.array([[-50.0, 0.0], [50.0, 0.0]]),
        av_length=4.6,
        av_width=1.8,
        hv_length=12.0,
        hv_width=2.5,
    )
    assert other is not None and other.axis_starts is None
    assert geometry.concat([c, c]).axis_starts is None
