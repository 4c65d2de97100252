"""The outcome metrics of an episode: the columns ``episodes`` and ``replays`` share.

Each metric has a value and a validity flag ``<name>_valid`` (averages skip invalid rows).
:mod:`scpipeline.core.metrics` computes exactly these, in this order (checked when it is
imported); docs/model.md section 9 defines each one.
"""

from __future__ import annotations

from typing import Final, Literal

Kind = Literal["float", "bool", "int", "str"]

#: Metric name -> (kind of value, unit or meaning).
METRICS: Final[dict[str, tuple[Kind, str]]] = {
    "initial_speed_kmh": ("float", "HV speed at switch-on, km/h"),
    "leader": ("str", "who reached the conflict area first: av or hv (none: no end)"),
    "tta_s": ("float", "time to arrive of the lagging vehicle at the end, s (-1: stopped)"),
    "full_stop": (
        "bool",
        "the lagging vehicle stopped (metrics.full_stop_rule courtesy: and AEB never engaged)",
    ),
    "full_stop_by": ("str", "which vehicle made the full stop: av, hv (none: no full stop)"),
    "lag_distance_m": ("float", "lagging vehicle's distance to the conflict area at the end, m"),
    "lag_speed_mps": ("float", "lagging vehicle's speed at the end, m/s"),
    "aeb": ("bool", "the AV's emergency braking engaged"),
    "danger": ("bool", "AEB engaged or 0 <= TTA < 0.83 s"),
    "failed": ("bool", "the HV exceeded the limit by more than the margin"),
    "pet_s": ("float", "post-encroachment time, s"),
    "min_ta_s": ("float", "minimum time advantage of constant-speed arrival times, s"),
    "collision": ("bool", "the footprints overlapped"),
    "blind_zone_time_s": ("float", "time the AV spent in the truck driver's blind zone, s"),
    "f_min": ("float", "minimum visibility probability F during the interaction"),
    "f_mean": ("float", "mean visibility probability F during the interaction"),
    "f_end": ("float", "visibility probability F of the AV at the end of the interaction"),
    "decision_switches": ("int", "changes between go and yield"),
    "av_peak_decel_mps2": ("float", "the AV's peak deceleration, m/s^2"),
    "av_peak_jerk_mps3": ("float", "the AV's peak jerk, m/s^3"),
    "hv_peak_decel_mps2": ("float", "the truck's peak deceleration, m/s^2"),
    "av_clear_time_s": ("float", "time from switch-on until the AV cleared the conflict area, s"),
    "interaction_time_s": ("float", "time from switch-on to the end, s"),
    "late_seen_s": ("float", "time from the truck driver noticing the AV to the end, s"),
    "av_yielded": ("bool", "the AV let the truck reach the conflict area first"),
}
METRIC_NAMES: Final = tuple(METRICS)
#: Every metric's value column, then every validity flag.
COLUMNS: Final = (*METRIC_NAMES, *(f"{name}_valid" for name in METRIC_NAMES))
