"""Blind zone (Eq. 1) and visibility probability F(theta) (Eqs. 2-4), docs/model.md
sections 2-3."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from scpipeline.core import visibility as vis
from scpipeline.core.params import CabParams, VisibilityParams, from_dict

CAB = CabParams()
VIS = VisibilityParams()


# --- an independent scalar oracle of Eqs. 2-4 (docs/model.md section 3) ----------------------


def f_oracle(theta: float, p: VisibilityParams = VIS) -> float:
    total = 0.0
    for omega, mu in zip(p.omega, p.mu_deg, strict=True):
        d = abs(theta - mu)
        d = min(d, 360.0 - d) if d <= 360.0 else d
        if d <= p.a_c_deg / 2:
            f = p.xi
        elif d <= p.a_max_deg / 2:
            f = p.xi * p.p_min ** (((2 * d - p.a_c_deg) / (p.a_max_deg - p.a_c_deg)) ** 2)
        else:
            f = 0.0
        total += omega * f
    return total


@pytest.mark.parametrize(
    ("theta", "expected"),
    [
        (45.0, 0.83 + 0.17 * 0.3**0.25),
        (0.0, 0.17 + 0.83 * 0.3**0.25),
        (85.0, 0.83 * 0.3 ** (1 / 9)),
        (75.0, 0.83),
        (110.0, 0.0),
        (-30.0, 0.17),
    ],
)
def test_check_values_formula(theta: float, expected: float) -> None:
    assert float(vis.probability(theta)) == pytest.approx(expected, abs=1e-12)


@pytest.mark.parametrize(
    ("theta", "printed"),
    [(45.0, 0.95581), (0.0, 0.78427), (85.0, 0.72607), (75.0, 0.83), (110.0, 0.0), (-30.0, 0.17)],
)
def test_check_values_printed(theta: float, printed: float) -> None:
    assert float(vis.probability(np.array([theta]))[0]) == pytest.approx(printed, abs=1e-5)


def test_probability_keeps_the_input_shape() -> None:
    th = np.linspace(-179, 180, 12).reshape(3, 4)
    assert vis.probability(th).shape == (3, 4)
    assert np.shape(vis.probability(10.0)) == ()


def test_edges_of_the_sub_fields() -> None:
    # P = 1 at the central sub-field's edge and p_min at the peripheral edge (right direction).
    right = from_dict({"visibility": {"omega_center": 0.0, "omega_right": 1.0}}).visibility
    assert float(vis.probability(45.0 + 30.0, right)) == pytest.approx(1.0)
    assert float(vis.probability(45.0 + 30.0 + 1e-9, right)) == pytest.approx(1.0, abs=1e-6)
    assert float(vis.probability(45.0 + 60.0, right)) == pytest.approx(0.3)
    assert float(vis.probability(45.0 + 60.0 + 1e-6, right)) == 0.0
    assert float(vis.probability(45.0 - 60.0, right)) == pytest.approx(0.3)


@settings(max_examples=200, deadline=None)
@given(st.floats(min_value=-180.0, max_value=180.0, allow_nan=False))
def test_f_in_unit_interval_and_matches_oracle(theta: float) -> None:
    f = float(vis.probability(np.array([theta]))[0])
    assert 0.0 <= f <= 1.0
    assert f == pytest.approx(f_oracle(theta), abs=1e-12)


def _wrapped(theta: float) -> float:
    """``theta`` (deg) as the equal bearing in (-180, 180] (IEEE remainder: exact)."""
    r = math.remainder(theta, 360.0)
    return 180.0 if r == -180.0 else r


@settings(max_examples=500, deadline=None)
@given(st.floats(allow_nan=False, allow_infinity=False))
def test_any_finite_bearing_gives_f_of_the_wrapped_bearing(theta: float) -> None:
    f = float(vis.probability(theta))
    assert 0.0 <= f <= 1.0
    assert f == pytest.approx(f_oracle(_wrapped(theta)), abs=1e-12)
    assert float(vis.probability(np.array([theta]))[0]) == f


@pytest.mark.parametrize(
    ("theta", "same_as"),
    [(405.0, 45.0), (360.0, 0.0), (-360.0, 0.0), (-315.0, 45.0), (720.0 + 85.0, 85.0),
     (-180.0, 180.0), (1e6 * 360.0 - 30.0, -30.0)],
)  # fmt: skip
def test_bearings_a_turn_or_more_away(theta: float, same_as: float) -> None:
    assert float(vis.probability(theta)) == float(vis.probability(same_as))


@settings(max_examples=100, deadline=None)
@given(
    theta=st.floats(min_value=-180.0, max_value=180.0),
    w=st.lists(st.floats(min_value=0.0, max_value=1.0), min_size=3, max_size=3).filter(
        lambda w: sum(w) > 0.05
    ),
    a_c=st.floats(min_value=5.0, max_value=150.0),
    extra=st.floats(min_value=5.0, max_value=150.0),
    xi=st.floats(min_value=0.05, max_value=1.0),
    p_min=st.floats(min_value=0.01, max_value=1.0),
)
def test_f_matches_oracle_for_other_valid_parameters(
    theta: float, w: list[float], a_c: float, extra: float, xi: float, p_min: float
) -> None:
    s = sum(w)
    om = [x / s for x in w]
    om[2] = 1.0 - om[0] - om[1]
    p = from_dict(
        {
            "visibility": {
                "omega_left": om[0],
                "omega_center": om[1],
                "omega_right": max(om[2], 0.0),
                "a_c_deg": a_c,
                "a_max_deg": a_c + extra,
                "xi": xi,
                "p_min": p_min,
            }
        }
    ).visibility
    f = float(vis.probability(theta, p))
    assert -1e-12 <= f <= 1.0 + 1e-12
    assert f == pytest.approx(f_oracle(theta, p), abs=1e-9)


# --- Eq. 1 and the blind-zone region ---------------------------------------------------------


def test_blind_zone_extents() -> None:
    l_left, l_right, l_front = vis.blind_zone()
    assert l_left == pytest.approx(1.875, abs=1e-9)
    assert l_right == pytest.approx(4.375, abs=1e-9)
    assert l_front == pytest.approx(5.778, abs=5e-4)
    assert l_front == pytest.approx(2.0 * 1.3 / 0.45, abs=1e-12)


def test_blind_zone_extents_follow_the_cab() -> None:
    cab = from_dict({"cab": {"h_e": 2.75, "w_e": 1.0, "l_e": 1.5}}).cab
    l_left, l_right, l_front = vis.blind_zone(cab)
    assert l_left == pytest.approx(1.75 * 1.0 / 1.0)
    assert l_right == pytest.approx(1.75 * 1.5 / 1.0)
    assert l_front == pytest.approx(2.0 * 1.5 / 0.75)


L_LEFT, L_RIGHT, L_FRONT = 1.875, 4.375, 2.0 * 1.3 / 0.45
HALF = 1.25


@pytest.mark.parametrize(
    ("u", "v", "inside"),
    [
        # front band
        (0.0, 0.0, True),
        (3.0, 0.0, True),
        (L_FRONT - 1e-6, 0.0, True),
        (L_FRONT + 1e-3, 0.0, False),
        (2.0, -(HALF + L_RIGHT) + 1e-6, True),
        (2.0, -(HALF + L_RIGHT) - 1e-3, False),
        (2.0, HALF + L_LEFT - 1e-6, True),
        (2.0, HALF + L_LEFT + 1e-3, False),
        # side bands beside the cab
        (-1.0, HALF + 0.5, True),
        (-1.0, -(HALF + 2.0), True),
        (-1.0, HALF + L_LEFT + 0.1, False),
        (-1.0, -(HALF + L_RIGHT) - 0.1, False),
        (-2.3 + 1e-6, -(HALF + 1.0), True),
        (-2.3 - 1e-3, -(HALF + 1.0), False),  # behind the cab
        (-5.0, -(HALF + 1.0), False),
        # the cab itself is not the blind zone
        (-1.0, 0.0, False),
        (-1.0, HALF - 0.01, False),
        # far ahead, far to the side
        (30.0, -10.0, False),
        (2.0, -20.0, False),
    ],
)
def test_blind_zone_region(u: float, v: float, inside: bool) -> None:
    got = vis.in_blind_zone(np.array([u]), np.array([v]))
    assert bool(got[0]) is inside


@settings(max_examples=150, deadline=None)
@given(
    # The zone's bounding box with a 2 m margin: inside and outside both occur often.
    st.floats(-2.3 - 2.0, L_FRONT + 2.0),
    st.floats(-(HALF + L_RIGHT) - 2.0, HALF + L_LEFT + 2.0),
)
def test_blind_zone_region_matches_description(u: float, v: float) -> None:
    front = 0 <= u <= L_FRONT and -(HALF + L_RIGHT) <= v <= HALF + L_LEFT
    side = -2.3 <= u < 0 and (HALF <= v <= HALF + L_LEFT or -(HALF + L_RIGHT) <= v <= -HALF)
    # skip points within 1e-9 of a boundary (rounding of the extents)
    near = min(
        abs(u),
        abs(u - L_FRONT),
        abs(u + 2.3),
        abs(abs(v) - HALF),
        abs(v - HALF - L_LEFT),
        abs(v + HALF + L_RIGHT),
    )
    assume(near >= 1e-9)
    assert bool(vis.in_blind_zone(np.array([u]), np.array([v]))[0]) is (front or side)


# --- bearing ---------------------------------------------------------------------------------

EYE_U, EYE_V = -1.3, 1.25 - 0.75


def test_bearing_sign_convention() -> None:
    u = np.array([10.0, 10.0, 10.0, EYE_U, EYE_U])
    v = np.array([EYE_V, EYE_V - 11.3, EYE_V + 11.3, EYE_V - 5.0, EYE_V + 5.0])
    th = vis.bearing_deg(u, v)
    assert th[0] == pytest.approx(0.0)
    assert th[1] == pytest.approx(45.0)  # right of the truck: positive
    assert th[2] == pytest.approx(-45.0)  # left: negative
    assert th[3] == pytest.approx(90.0)
    assert th[4] == pytest.approx(-90.0)


@settings(max_examples=100, deadline=None)
@given(st.floats(-50, 50), st.floats(-50, 50))
def test_bearing_matches_geometry(u: float, v: float) -> None:
    du, dv = u - EYE_U, v - EYE_V
    assume(math.hypot(du, dv) >= 1e-6)  # (no bearing at the eye itself)
    th = float(vis.bearing_deg(np.array([u]), np.array([v]))[0])
    assert -180.0 <= th <= 180.0
    # the direction of the bearing (clockwise from ahead) reproduces the point
    r = math.hypot(du, dv)
    assert r * math.cos(math.radians(th)) == pytest.approx(du, abs=1e-6)
    assert -r * math.sin(math.radians(th)) == pytest.approx(dv, abs=1e-6)


def test_bearing_straight_behind_is_plus_180() -> None:
    th = vis.bearing_deg(np.array([-10.0]), np.array([EYE_V]))
    assert float(th[0]) == 180.0


def test_truck_frame_rotation() -> None:
    # A truck heading +y at (1, 2): a point 3 m ahead and 1 m to its right.
    u, v = vis.truck_frame(
        np.array([1.0]),
        np.array([2.0]),
        np.array([0.0]),
        np.array([1.0]),
        np.array([2.0]),
        np.array([5.0]),
    )
    assert u[0] == pytest.approx(3.0) and v[0] == pytest.approx(-1.0)


# --- observe ---------------------------------------------------------------------------------


def _observe_at(u: float, v: float, heading: float = math.pi / 2, cab: CabParams = CAB) -> tuple:
    """HV at the origin heading +x; AV front-bumper centre at truck-frame (u, v)."""
    one = np.ones(1)
    return vis.observe(
        np.array([u]),
        np.array([v]),
        one * math.cos(heading),
        one * math.sin(heading),
        one * 4.6,
        one * 1.8,
        np.zeros(1),
        np.zeros(1),
        one,
        np.zeros(1),
        cab,
        VIS,
    )


@settings(max_examples=100, deadline=None)
@given(
    u=st.floats(0.0, L_FRONT - 1e-6),
    v=st.floats(-(HALF + L_RIGHT) + 1e-6, HALF + L_LEFT - 1e-6),
    heading=st.floats(-math.pi, math.pi),
)
def test_observe_f_is_zero_in_the_front_band(u: float, v: float, heading: float) -> None:
    f, _, hidden = _observe_at(u, v, heading)
    assert bool(hidden[0]) and f[0] == 0.0


@settings(max_examples=60, deadline=None)
@given(u=st.floats(-2.3 + 1e-6, -1e-6), v=st.floats(-(HALF + L_RIGHT) + 1e-6, -HALF - 1e-6))
def test_observe_f_is_zero_in_the_right_side_band(u: float, v: float) -> None:
    f, _, hidden = _observe_at(u, v)
    assert bool(hidden[0]) and f[0] == 0.0


@settings(max_examples=100, deadline=None)
@given(u=st.floats(-40, 60), v=st.floats(-60, 60))
def test_observe_outside_the_blind_zone_is_f_of_the_bearing(u: float, v: float) -> None:
    f, theta, hidden = _observe_at(u, v)
    assume(not bool(hidden[0]))  # (F = 0 in the zone: the two tests above)
    du, dv = u - EYE_U, v - EYE_V
    assume(math.hypot(du, dv) >= 1e-6)
    th = math.degrees(math.atan2(-dv, du))
    assert float(theta[0]) == pytest.approx(th, abs=1e-9) or abs(abs(th) - 180) < 1e-9
    assert float(f[0]) == pytest.approx(f_oracle(th), abs=1e-9)


def test_observe_check_value_in_the_paper_scenario() -> None:
    # AV ahead-right of the truck at bearing exactly 45 deg, far outside the blind zone.
    u, v = 20.0, EYE_V - (20.0 - EYE_U)
    f, theta, hidden = _observe_at(u, v)
    assert not hidden[0]
    assert float(theta[0]) == pytest.approx(45.0)
    assert float(f[0]) == pytest.approx(0.95581, abs=1e-5)


def test_reference_point_settings() -> None:
    # AV heading +x (away from the truck) with its front bumper at u = 7 > L_front: the
    # front_center reference is visible, the footprint centre (u = 4.7) is in the front band.
    f_fc, _, hid_fc = _observe_at(7.0, 0.0, 0.0)
    assert not hid_fc[0] and f_fc[0] > 0
    cen = from_dict({"cab": {"reference_point": "center"}}).cab
    f_c, _, hid_c = _observe_at(7.0, 0.0, 0.0, cen)
    assert hid_c[0] and f_c[0] == 0.0
    corner = from_dict({"cab": {"reference_point": "nearest_corner"}}).cab
    # nearest corner of the AV heading +x with front at u=7, v in [-0.9, 0.9]: the rear
    # corner at (2.4, 0.9) is nearest to the eye (-1.3, 0.5) and is in the front band.
    f_n, _, hid_n = _observe_at(7.0, 0.0, 0.0, corner)
    assert hid_n[0] and f_n[0] == 0.0
    u, v = vis.av_reference_point(
        np.array([7.0]),
        np.array([0.0]),
        np.ones(1),
        np.zeros(1),
        np.ones(1) * 4.6,
        np.ones(1) * 1.8,
        np.zeros(1),
        np.zeros(1),
        np.ones(1),
        np.zeros(1),
        corner,
    )
    assert u[0] == pytest.approx(2.4) and v[0] == pytest.approx(0.9)


@settings(max_examples=60, deadline=None)
@given(
    av=st.lists(st.floats(1900.0, 2100.0), min_size=4, max_size=4),
    hv=st.lists(st.floats(1900.0, 2100.0), min_size=4, max_size=4),
)
def test_paper_layout_fast_path_gives_the_general_bits(av: list[float], hv: list[float]) -> None:
    """visibility_now on the paper's crossing (translation-only truck frame) equals the
    general path (frames and rotation) bit for bit, for (B,) and (B, K) positions."""
    import dataclasses

    from scpipeline.core import geometry
    from scpipeline.core.params import Params
    from scpipeline.core.rollout import visibility_now

    p = Params()
    fast = geometry.paper_crossing(2, p.scenario)
    slow = dataclasses.replace(fast, uniform=False)
    assert fast.axis_starts is not None and slow.axis_starts is None
    for a, h in (
        (np.array(av[:2]), np.array(hv[:2])),
        (np.array(av).reshape(2, 2), np.array(hv).reshape(2, 2)),
    ):
        got, want = visibility_now(fast, a, h, p), visibility_now(slow, a, h, p)
        for x, y in zip(got, want, strict=True):
            np.testing.assert_array_equal(x, y)
