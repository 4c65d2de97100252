"""Columns of the store's tables (PIPELINE.md, "Store"): the contract between ingest,
replay and report.

Times are seconds; ``t_*_s`` columns of ``episodes`` are session times (seconds since the
start of the recording); per-step tables use ``t_s`` relative to the episode's switch-on.
``episode_id`` is ``"<session_id>/<episode_index:02d>"``.
"""

from __future__ import annotations

from scpipeline.core.metrics import METRIC_NAMES

ITEMS = ("safe", "comfortable", "worried", "satisfied", "relaxed", "confused", "calm", "happy")
NEGATIVE_ITEMS = ("worried", "confused")

#: Identification and protocol columns of ``episodes`` (metric columns follow).
EPISODE_KEYS = (
    "episode_id",
    "session_id",
    "subject_id",
    "episode_index",
    "algorithm",
    "speed_limit_kmh",
    "source",
    "t_spawn_s",
    "t_switch_on_s",
    "t_end_s",
    "t_done_s",
    "speed_bin",
)

#: Outcome columns shared by ``episodes`` and ``replays``: every metric and its flag.
OUTCOME_COLUMNS = tuple(METRIC_NAMES) + tuple(f"{m}_valid" for m in METRIC_NAMES)

SAMPLE_COLUMNS = (
    "episode_id",
    "k",
    "t_s",
    "av_x",
    "av_y",
    "av_speed",
    "av_accel",
    "hv_x",
    "hv_y",
    "hv_speed",
    "hv_accel",
    "av_dist",
    "hv_dist",
    "visibility",
    "in_blind_zone",
    "hv_throttle",
    "hv_brake",
    "hv_steering",
)

#: ``replay_samples`` (``scpipe replay --samples``): the per-step arrays of each replay,
#: one row per valid step: the kinematic and visibility columns of ``samples``, with
#: ``t_s`` from the replay's switch-on, then ``av_cmd`` (the applied command, m/s^2) and
#: ``decision`` (one of none, go, yield, aeb).
_KINEMATICS = SAMPLE_COLUMNS[
    SAMPLE_COLUMNS.index("av_x") : SAMPLE_COLUMNS.index("in_blind_zone") + 1
]
REPLAY_SAMPLE_COLUMNS = (
    "episode_id",
    "algorithm",
    "hv_mode",
    "k",
    "t_s",
    *_KINEMATICS,
    "av_cmd",
    "decision",
)

DECISION_COLUMNS = (
    "episode_id",
    "t_s",
    "decision",
    "accel_cmd",
    "visibility",
    "rule",
    "u_av_yy",
    "u_av_yn",
    "u_av_ny",
    "u_av_nn",
    "u_hv_yy",
    "u_hv_yn",
    "u_hv_ny",
    "u_hv_nn",
)

EEG_COLUMNS = (
    "subject_id",
    "episode_id",
    "algorithm",
    "channel",
    "band",
    "stage",
    "power",
    "n_segments",
    "n_rejected",
    "valid",
)

RATING_COLUMNS = ("subject_id", "episode_id", *ITEMS)

SUBJECT_COLUMNS = (
    "subject_id",
    "driving_ability",
    "aggressive_style",
    "anger_proneness",
    "careless_driving",
    "group",
)

REPLAY_KEYS = (
    "episode_id",
    "algorithm",
    "hv_mode",
    "logged_algorithm",
    "fidelity_m",
    "invalid_reason",
    "params_hash",
    "version",
)

QUARANTINE_COLUMNS = ("source", "location", "reason")

#: ``paths`` (real-data episodes): each vehicle's front-bumper polyline, role ``av``/``hv`` as
#: in the stored (logged) episode (AV = the vehicle that yielded, HV = the leader).
PATH_COLUMNS = ("episode_id", "role", "point", "x", "y")

#: ``crossings`` (real-data episodes): what replay needs to rebuild the episode's Crossing
#: (arc lengths on the ``paths`` polylines, m) plus who is who.
CROSSING_COLUMNS = (
    "episode_id",
    "av_vehicle_id",
    "hv_vehicle_id",
    "av_type",
    "hv_type",
    "av_cab",
    "hv_cab",
    "av_entry_s",
    "av_exit_s",
    "hv_entry_s",
    "hv_exit_s",
    "av_length",
    "av_width",
    "hv_length",
    "hv_width",
    "av_t_last_s",
    "hv_t_last_s",
    "crossing_angle_deg",
)

#: Extra columns of ``replays`` for real-data episodes (``av_replaces`` is ``"av"`` for the
#: study's own episodes: the AV replaces the logged AV).
REPLAY_REALDATA_COLUMNS = ("av_replaces", "av_switch_on_dist_m", "hv_switch_on_dist_m")
