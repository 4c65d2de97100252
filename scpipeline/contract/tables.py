"""The registry of store tables: the contract between ingest, replay, report and the store.

Every table the store holds is a :class:`Table` here: its name, its columns with their
polars dtypes (in order), and the columns it is partitioned by. The store creates, checks
and lists tables from this registry; ingest and replay build their frames with
:meth:`Table.frame`; the report reads what is listed here. docs/architecture.md shows where
each table is written and read.

The episode-keyed tables are partitioned by :data:`BUCKET`, a column the store derives from
``episode_id`` (:func:`bucket_of`) and keeps to itself: a replay shard reads only the buckets
:func:`shard_buckets` gives it, so its reads do not grow with the rest of the store.

Times are seconds; ``t_*_s`` columns of ``episodes`` are session times (seconds since the
start of the recording); per-step tables use ``t_s`` relative to the episode's switch-on.
``episode_id`` is ``"<session_id>/<episode_index:02d>"``.
"""

from __future__ import annotations

import hashlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Final

import polars as pl

from scpipeline.contract import outcomes, questionnaire

_KIND: Final = {"float": pl.Float64, "bool": pl.Boolean, "int": pl.Int64, "str": pl.String}
#: The column of ``ratings`` and ``subjects`` that keeps a CSV row's other columns: a JSON
#: object of their text (empty cells left out), null when there is none.
EXTRA_COLUMN: Final = "extra"

#: The partition column of the episode-keyed tables (derived by the store, never written by
#: callers) and the number of its values.
BUCKET: Final = "bucket"
N_BUCKETS: Final = 64


def bucket_of(episode_id: str | None) -> int:
    """``sha256(episode_id) mod N_BUCKETS`` (the digest as a big-endian integer, UTF-8 id); a
    null id goes to bucket 0."""
    if episode_id is None:
        return 0
    digest = hashlib.sha256(episode_id.encode("utf-8", "surrogatepass")).digest()
    return int.from_bytes(digest, "big") % N_BUCKETS


def shard_buckets(i: int, n: int) -> tuple[int, ...]:
    """The buckets of shard ``i`` of ``n`` (``0 <= i < n``): those with ``bucket % n == i``."""
    if not (n >= 1 and 0 <= i < n):
        raise ValueError(f"shard {i}/{n} is not valid (need 0 <= I < N)")
    return tuple(b for b in range(N_BUCKETS) if b % n == i)


@dataclass(frozen=True)
class Table:
    """One store table: ``columns`` (name -> polars dtype, in order), its partitioning
    (``partition_by``: columns, or :data:`BUCKET`, which the store derives), the columns that
    identify a row (``key``), and when it may be empty (``absent``)."""

    name: str
    columns: Mapping[str, Any]
    partition_by: tuple[str, ...] = ()
    doc: str = ""
    key: tuple[str, ...] = field(default=())
    #: Why a store may hold no rows of this table and still be complete ("" = it must have
    #: rows for the study to be analysed).
    absent: str = ""

    @property
    def names(self) -> tuple[str, ...]:
        """The column names, in order."""
        return tuple(self.columns)

    def empty(self) -> pl.DataFrame:
        """A frame with no rows and this table's columns."""
        return pl.DataFrame(schema=dict(self.columns))

    def frame(self, rows: Sequence[Mapping[str, Any]]) -> pl.DataFrame:
        """The table's frame of ``rows`` (dicts; a missing key is null), cast to its dtypes."""
        schema = dict(self.columns)
        return pl.DataFrame(
            {c: [r.get(c) for r in rows] for c in schema}, schema=schema, strict=False
        )


def _outcome_columns(interleaved: bool) -> dict[str, Any]:
    """Every metric and its ``_valid`` flag: all values then all flags (``episodes``), or
    each value followed by its flag (``replays``)."""
    values = {name: _KIND[kind] for name, (kind, _) in outcomes.METRICS.items()}
    if not interleaved:
        return {c: values.get(c, pl.Boolean) for c in outcomes.COLUMNS}
    out: dict[str, Any] = {}
    for name, dtype in values.items():
        out[name] = dtype
        out[f"{name}_valid"] = pl.Boolean
    return out


#: Identification and protocol columns of ``episodes`` (metric columns follow).
EPISODE_KEYS: Final = {
    "episode_id": pl.String,
    "session_id": pl.String,
    "subject_id": pl.String,
    "episode_index": pl.Int32,
    "algorithm": pl.String,
    "speed_limit_kmh": pl.Float64,
    "source": pl.String,
    "t_spawn_s": pl.Float64,
    "t_switch_on_s": pl.Float64,
    "t_end_s": pl.Float64,
    "t_done_s": pl.Float64,
    "speed_bin": pl.String,
}

_SAMPLES: Final = {
    "episode_id": pl.String,
    "k": pl.Int32,
    "t_s": pl.Float64,
    "av_x": pl.Float64,
    "av_y": pl.Float64,
    "av_speed": pl.Float64,
    "av_accel": pl.Float64,
    "hv_x": pl.Float64,
    "hv_y": pl.Float64,
    "hv_speed": pl.Float64,
    "hv_accel": pl.Float64,
    "av_dist": pl.Float64,
    "hv_dist": pl.Float64,
    "visibility": pl.Float64,
    "in_blind_zone": pl.Boolean,
    "hv_throttle": pl.Float64,
    "hv_brake": pl.Float64,
    "hv_steering": pl.Float64,
}

#: The kinematic and visibility columns of ``samples`` that ``replay_samples`` repeats.
_KINEMATICS: Final = tuple(_SAMPLES)[
    tuple(_SAMPLES).index("av_x") : tuple(_SAMPLES).index("in_blind_zone") + 1
]

#: The identified truck-driver traits (docs/model.md section 8.2), in ``driver_traits``'s order.
_DRIVER_TRAITS: Final = (
    "delta",
    "tau_detect_s",
    "rho_s",
    "g_crit_s",
    "g_0_s",
    "a_run_mps2",
    "b_yield_mps2",
)

REGISTRY: Final = {
    t.name: t
    for t in (
        Table(
            "episodes",
            {
                **EPISODE_KEYS,
                **_outcome_columns(interleaved=False),
                "hv_off_path": pl.Boolean,
                "av_off_path": pl.Boolean,
            },
            partition_by=(BUCKET,),
            doc="one row per logged interaction: protocol times and outcome metrics",
            key=("episode_id",),
        ),
        Table(
            "samples",
            _SAMPLES,
            partition_by=(BUCKET,),
            doc="the logged episode on the core's step grid, one row per step from spawn",
            key=("episode_id", "k"),
        ),
        Table(
            "decisions",
            {
                "episode_id": pl.String,
                "t_s": pl.Float64,
                "decision": pl.String,
                "accel_cmd": pl.Float64,
                "visibility": pl.Float64,
                "rule": pl.String,
                **{f"u_av_{c}": pl.Float64 for c in ("yy", "yn", "ny", "nn")},
                **{f"u_hv_{c}": pl.Float64 for c in ("yy", "yn", "ny", "nn")},
            },
            partition_by=(BUCKET,),
            doc="the logged AV decisions (10 Hz), with the game's utilities where logged",
            key=("episode_id", "t_s"),
        ),
        Table(
            "eeg_bandpower",
            {
                "subject_id": pl.String,
                "episode_id": pl.String,
                "algorithm": pl.String,
                "channel": pl.String,
                "band": pl.String,
                "stage": pl.String,
                "power": pl.Float64,
                "n_segments": pl.Int64,
                "n_rejected": pl.Int64,
                "valid": pl.Boolean,
            },
            partition_by=(BUCKET,),
            doc="EEG band power per episode, channel, band and stage",
            key=("episode_id", "channel", "band", "stage"),
        ),
        Table(
            "ratings",
            {
                "subject_id": pl.String,
                "episode_id": pl.String,
                **{item: pl.Int64 for item in questionnaire.ITEMS},
                EXTRA_COLUMN: pl.String,
            },
            doc="the questionnaire after each interaction (scores 0-10); ``extra``: the "
            "file's other columns (JSON object of text)",
            key=("subject_id", "episode_id"),
        ),
        Table(
            "subjects",
            {
                "subject_id": pl.String,
                "age": pl.Int64,
                "sex": pl.String,
                "years_licensed": pl.Int64,
                **{c: pl.Int64 for c in questionnaire.SELF_ASSESSMENT_COLUMNS},
                "group": pl.String,
                EXTRA_COLUMN: pl.String,
            },
            doc="the subjects' self-assessment and group (A sensitive, B normal), age, sex "
            "and years licensed when given; ``extra``: the file's other columns (JSON object "
            "of text)",
            key=("subject_id",),
        ),
        Table(
            "replays",
            {
                "episode_id": pl.String,
                "algorithm": pl.String,
                "hv_mode": pl.String,
                "logged_algorithm": pl.String,
                "fidelity_m": pl.Float64,
                "invalid_reason": pl.String,
                "params_hash": pl.String,
                "version": pl.String,
                **_outcome_columns(interleaved=True),
                "speed_bin": pl.String,
                "av_replaces": pl.String,
                "av_switch_on_dist_m": pl.Float64,
                "hv_switch_on_dist_m": pl.Float64,
                "extrapolated_s": pl.Float64,
                "log_txn": pl.String,
            },
            partition_by=(BUCKET,),
            doc="one row per logged episode, algorithm and truck mode: the counterfactuals; "
            "``extrapolated_s``: how long the replay ran on the logged truck's constant-speed "
            "extension beyond its last sample (s; 0 for the reactive truck); ``log_txn``: the "
            "write of the episode's log part the replay read (a replay whose log part has "
            "another write now is stale; null: written before replays recorded it)",
            key=("episode_id", "algorithm", "hv_mode", "av_replaces"),
        ),
        Table(
            "replay_samples",
            {
                "episode_id": pl.String,
                "algorithm": pl.String,
                "hv_mode": pl.String,
                "k": pl.Int64,
                "t_s": pl.Float64,
                **{c: _SAMPLES[c] for c in _KINEMATICS},
                "av_cmd": pl.Float64,
                "decision": pl.String,
            },
            partition_by=(BUCKET,),
            doc="the per-step arrays of each replay (scpipe replay --samples), from switch-on",
            absent="written by scpipe replay --samples only",
            key=("episode_id", "algorithm", "hv_mode", "k"),
        ),
        Table(
            "replay_drivers",
            {
                "episode_id": pl.String,
                "algorithm": pl.String,
                "hv_mode": pl.String,
                "hv_speed_rmse_mps": pl.Float64,
            },
            partition_by=(BUCKET,),
            doc="the closed-loop replays of each episode's logged algorithm (hv_mode "
            "reactive, identified, true; written with replays): the RMS difference of the "
            "reactive truck's speed from the logged one from switch-on (m/s)",
            absent="written by scpipe replay with a reactive truck mode",
            key=("episode_id", "algorithm", "hv_mode"),
        ),
        Table(
            "driver_traits",
            {
                "subject_id": pl.String,
                "episode_id": pl.String,
                "speed_limit_kmh": pl.Float64,
                "v_des_mps": pl.Float64,
                "v_des_mps_se": pl.Float64,
                **{c: pl.Float64 for name in _DRIVER_TRAITS for c in (name, f"{name}_se")},
                "identified": pl.String,
                "speed_rmse_mps": pl.Float64,
                "go_agreement": pl.Float64,
                "objective": pl.Float64,
                "episodes": pl.Int64,
                "block_episodes": pl.Int64,
                "method": pl.String,
                "params_hash": pl.String,
                "version": pl.String,
            },
            doc="the reactive truck driver identified from each subject's logged episodes "
            "(scpipe identify; docs/model.md section 8.2), one row per usable episode of an "
            "identified subject: the episode's desired speed v_des, the subject's traits "
            "(delta: its v_des = limit (1 + delta) but for the episode's own deviation) and "
            "the block's a_run and b_yield, each with its standard error (_se); identified: "
            "the traits the data inform (the others stay near the prior's centre); the fit's "
            "RMS truck-speed error and share of go/yield outcomes reproduced over the "
            "subject's episodes",
            absent="written by scpipe identify",
            key=("episode_id",),
        ),
        Table(
            "driver_truth",
            {
                "episode_id": pl.String,
                "subject_id": pl.String,
                "speed_limit_kmh": pl.Float64,
                "v_des_mps": pl.Float64,
                **{name: pl.Float64 for name in _DRIVER_TRAITS if name != "delta"},
                "seed": pl.Int64,
            },
            doc="a synthetic study's own truck-driver traits and random seed of each episode "
            "(the driver columns of the study's truth.parquet: scpipe ingest --truth, scpipe "
            "demo); never read by scpipe identify, only by the report and the replays of "
            "the true traits (hv_mode true)",
            absent="synthetic studies ingested with their truth only",
            key=("episode_id",),
        ),
        Table(
            "sources",
            {"source": pl.String, "format": pl.String, "metadata": pl.String},
            doc="one row per ingested study log: its format and its metadata records as a "
            "JSON object {name: {key: value}} (simulated sessions carry the study's "
            "parameters in the record scpipe: params_toml, population)",
            absent="written by ingest of study logs (a store ingested before has none)",
            key=("source",),
        ),
        Table(
            "quarantine",
            {"source": pl.String, "location": pl.String, "reason": pl.String},
            doc="what ingest refused or could not read, with where and why",
            absent="no quarantined data",
        ),
        Table(
            "paths",
            {
                "episode_id": pl.String,
                "role": pl.String,
                "point": pl.Int32,
                "x": pl.Float64,
                "y": pl.Float64,
            },
            doc="real-data episodes: each vehicle's front-bumper polyline (role av/hv as "
            "logged: AV = the vehicle that yielded, HV = the leader)",
            absent="no real-data episodes",
            key=("episode_id", "role", "point"),
        ),
        Table(
            "crossings",
            {
                "episode_id": pl.String,
                "av_vehicle_id": pl.String,
                "hv_vehicle_id": pl.String,
                "av_type": pl.String,
                "hv_type": pl.String,
                "av_cab": pl.String,
                "hv_cab": pl.String,
                **{
                    c: pl.Float64
                    for c in (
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
                },
            },
            doc="real-data episodes: what replay needs to rebuild the crossing (arc lengths "
            "on the paths polylines, m) and who is who",
            absent="no real-data episodes",
            key=("episode_id",),
        ),
    )
}

#: The names of every table, in the registry's order.
TABLE_NAMES: Final = tuple(REGISTRY)


def table(name: str) -> Table:
    """The registered table ``name`` (KeyError naming the known tables otherwise)."""
    try:
        return REGISTRY[name]
    except KeyError:
        raise KeyError(f"unknown table {name!r} (known: {', '.join(TABLE_NAMES)})") from None


def columns(name: str) -> tuple[str, ...]:
    """The column names of table ``name``."""
    return table(name).names
