"""Test-only oracle: Intel's ad-rss 5.0.0 driven through its Python bindings.

Never imported by scpipeline code. The world is built as described in
/work/shared/design/ad-rss-notes.md: two road areas (approach -> shared conflict square,
segment id 100, typed Intersection in both -> exit), the AV as ego, the truck as the other
object, one constellation per check. Importing this module requires ``ad_rss`` (tests use
``pytest.importorskip`` before importing it).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from typing import Any

with warnings.catch_warnings():
    # boost.python: "to-Python converter for std::vector<...> already registered".
    warnings.simplefilter("ignore", RuntimeWarning)
    import ad_rss as ad

from scpipeline.core.params import RSSParams

ad.rss.core.setLogLevel("off")

_W = ad.rss.world
_S = ad.rss.state
_P = ad.physics

APPROACH_M = 1000.0
EXIT_M = 200.0
CONFLICT_ID = 100

# ad-rss evaluator -> our rule name (DANGEROUS keeps evaluator IntersectionOverlap, so the
# caller decides between NoTimeOverlap and Dangerous with is_safe).
EVALUATOR_TO_RULE = {
    _S.RssStateEvaluator.IntersectionEgoPriorityOtherAbleToStop: "NonPrioAbleToBreak",
    _S.RssStateEvaluator.IntersectionOtherPriorityEgoAbleToStop: "NonPrioAbleToBreak",
    _S.RssStateEvaluator.IntersectionEgoInFront: "SafeLongitudinalDistance",
    _S.RssStateEvaluator.IntersectionOtherInFront: "SafeLongitudinalDistance",
    _S.RssStateEvaluator.IntersectionOverlap: "NoTimeOverlap",
}

CONSTELLATION_TYPE = {
    "av": _W.ConstellationType.IntersectionEgoHasPriority,
    "hv": _W.ConstellationType.IntersectionObjectHasPriority,
    "same": _W.ConstellationType.IntersectionSamePriority,
}


@dataclass(frozen=True)
class OracleResult:
    """What ad-rss says about one step (AV = ego)."""

    ok: bool  # calculateProperResponse returned True
    is_safe: bool
    rule: str  # our rule name; "Dangerous" when not safe
    evaluator: str
    av_must_brake: bool  # longitudinal response BrakeMin (acceleration range max < 0)
    accel_min: float
    accel_max: float
    d_enter_av: float
    d_leave_av: float
    d_enter_hv: float
    d_leave_hv: float


def _dynamics(rho: float, a: float, b: float, big_b: float) -> Any:
    dyn = _W.RssDynamics()
    dyn.response_time = _P.Duration(rho)
    dyn.alpha_lon.accel_max = _P.Acceleration(a)
    dyn.alpha_lon.brake_max = _P.Acceleration(-big_b)
    dyn.alpha_lon.brake_min = _P.Acceleration(-b)
    dyn.alpha_lon.brake_min_correct = _P.Acceleration(-b)
    dyn.alpha_lat.accel_max = _P.Acceleration(0.2)
    dyn.alpha_lat.brake_min = _P.Acceleration(-0.8)
    dyn.lateral_fluctuation_margin = _P.Distance(0.0)
    dyn.min_longitudinal_safety_distance = _P.Distance(0.0)
    u = dyn.unstructured_settings
    u.pedestrian_turning_radius = _P.Distance(2.0)
    u.drive_away_max_angle = _P.Angle(2.4)
    u.vehicle_yaw_rate_change = _P.AngularAcceleration(0.3)
    u.vehicle_min_radius = _P.Distance(3.5)
    u.vehicle_trajectory_calculation_step = _P.Duration(0.2)
    return dyn


def _lane(seg_id: int, length: float, width: float = 3.5) -> Any:
    lane = _W.LaneSegment()
    lane.id = seg_id
    lane.driving_direction = _W.LaneDrivingDirection.Positive
    lane.length.minimum = _P.Distance(length)
    lane.length.maximum = _P.Distance(length)
    lane.width.minimum = _P.Distance(width)
    lane.width.maximum = _P.Distance(width)
    seg = _W.RoadSegment()
    seg.type = (
        _W.RoadSegmentType.Intersection if seg_id == CONFLICT_ID else _W.RoadSegmentType.Normal
    )
    seg.lane_segments.append(lane)
    return seg


def _road(first_id: int, conflict_length: float) -> tuple[Any, list[tuple[int, float, float]]]:
    """Road area and its segments as (id, start, end) along the path."""
    spans = [
        (first_id, 0.0, APPROACH_M),
        (CONFLICT_ID, APPROACH_M, APPROACH_M + conflict_length),
        (first_id + 1, APPROACH_M + conflict_length, APPROACH_M + conflict_length + EXIT_M),
    ]
    area = _W.RoadArea()
    for seg_id, start, end in spans:
        area.append(_lane(seg_id, end - start))
    return area, spans


def _vehicle(
    obj_id: int,
    obj_type: Any,
    dist: float,
    speed: float,
    length: float,
    spans: list[tuple[int, float, float]],
) -> Any:
    obj = _W.Object()
    obj.object_id = obj_id
    obj.object_type = obj_type
    obj.velocity.speed_lon_min = _P.Speed(speed)
    obj.velocity.speed_lon_max = _P.Speed(speed)
    obj.velocity.speed_lat_min = _P.Speed(0.0)
    obj.velocity.speed_lat_max = _P.Speed(0.0)
    st = obj.state
    st.yaw = _P.Angle(0.0)
    st.yaw_rate = _P.AngularVelocity(0.0)
    st.steering_angle = _P.Angle(0.0)
    st.dimension.length = _P.Distance(length)
    st.dimension.width = _P.Distance(2.0)
    st.center_point.x = _P.Distance(0.0)
    st.center_point.y = _P.Distance(0.0)
    st.speed_range.minimum = _P.Speed(speed)
    st.speed_range.maximum = _P.Speed(speed)
    front = APPROACH_M - dist
    back = front - length
    for seg_id, start, end in spans:
        lo, hi = max(back, start), min(front, end)
        if hi <= lo:
            continue
        region = _W.OccupiedRegion()
        region.segment_id = seg_id
        seg_len = end - start
        region.lon_range.minimum = _P.ParametricValue((lo - start) / seg_len)
        region.lon_range.maximum = _P.ParametricValue((hi - start) / seg_len)
        region.lat_range.minimum = _P.ParametricValue(0.2)
        region.lat_range.maximum = _P.ParametricValue(0.8)
        obj.occupied_regions.append(region)
    return obj


class AdRssChecker:
    """One ad-rss ``RssCheck`` instance (keeps the per-constellation history).

    ``time_index`` increases by one per :meth:`check` call, as ad-rss requires.
    """

    def __init__(self, params: RSSParams | None = None) -> None:
        self.params = params or RSSParams()
        self._check = ad.rss.core.RssCheck()
        self._time_index = 0

    def check(
        self,
        av_dist: float,
        av_speed: float,
        hv_dist: float,
        hv_speed: float,
        priority: str = "av",
        *,
        av_length: float = 4.6,
        hv_length: float = 12.0,
        av_conflict_length: float = 3.5,
        hv_conflict_length: float = 3.5,
    ) -> OracleResult:
        p = self.params
        self._time_index += 1
        av_dyn = _dynamics(p.rho_av, p.a_av, p.b_av, p.B_av)
        hv_dyn = _dynamics(p.rho_hv, p.a_hv, p.b_hv, p.B_hv)
        av_road, av_spans = _road(1, av_conflict_length)
        hv_road, hv_spans = _road(11, hv_conflict_length)

        con = _W.Constellation()
        con.constellation_type = CONSTELLATION_TYPE[priority]
        con.ego_vehicle = _vehicle(
            1, _W.ObjectType.EgoVehicle, av_dist, av_speed, av_length, av_spans
        )
        con.object = _vehicle(2, _W.ObjectType.OtherVehicle, hv_dist, hv_speed, hv_length, hv_spans)
        con.ego_vehicle_rss_dynamics = av_dyn
        con.object_rss_dynamics = hv_dyn
        con.ego_vehicle_road = av_road
        con.intersecting_road = hv_road

        wm = _W.WorldModel()
        wm.time_index = self._time_index
        wm.default_ego_vehicle_rss_dynamics = av_dyn
        wm.constellations.append(con)

        sit_snap = ad.rss.core.RssSituationSnapshot()
        state_snap = _S.RssStateSnapshot()
        response = _S.ProperResponse()
        ok = bool(self._check.calculateProperResponse(wm, sit_snap, state_snap, response))
        if not ok or len(state_snap.individual_responses) == 0:
            nan = float("nan")
            return OracleResult(False, False, "?", "?", False, nan, nan, nan, nan, nan, nan)
        lon = state_snap.individual_responses[0].longitudinal_state
        is_safe = bool(lon.is_safe)
        evaluator = lon.rss_state_information.evaluator
        rule = EVALUATOR_TO_RULE.get(evaluator, "?") if is_safe else "Dangerous"
        rng = response.acceleration_restrictions.longitudinal_range
        acc_max = float(rng.maximum.mAcceleration)
        no_response = getattr(_S.LongitudinalResponse, "None")  # "None" is a Python keyword
        must_brake = response.longitudinal_response != no_response or acc_max < 0
        rel = sit_snap.constellations[0]
        return OracleResult(
            ok=True,
            is_safe=is_safe,
            rule=rule,
            evaluator=str(evaluator),
            av_must_brake=bool(must_brake),
            accel_min=float(rng.minimum.mAcceleration),
            accel_max=acc_max,
            d_enter_av=float(
                rel.ego_state.structured_object_state.distance_to_enter_intersection.mDistance
            ),
            d_leave_av=float(
                rel.ego_state.structured_object_state.distance_to_leave_intersection.mDistance
            ),
            d_enter_hv=float(
                rel.other_state.structured_object_state.distance_to_enter_intersection.mDistance
            ),
            d_leave_hv=float(
                rel.other_state.structured_object_state.distance_to_leave_intersection.mDistance
            ),
        )


def time_to_cover(v: float, rho: float, a_rho: float, a_after: float, d: float) -> float:
    """ad-rss' calculateTimeToCoverDistance (accelerations signed); ``inf`` for its 1e6 s."""
    out = _P.Duration(0.0)
    ok = ad.rss.core.calculateTimeToCoverDistance(
        _P.Speed(v),
        _P.Speed(100.0),
        _P.Duration(rho),
        _P.Acceleration(a_rho),
        _P.Acceleration(a_after),
        _P.Distance(d),
        out,
    )
    if not ok:
        raise ValueError("calculateTimeToCoverDistance failed")
    t = float(out.mDuration)
    return float("inf") if t >= float(_P.Duration.getMax().mDuration) else t
