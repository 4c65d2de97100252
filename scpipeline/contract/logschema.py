"""The log schema: topics, message types and fields (data_schema/README.md is generated from it).

One definition, used by the writers (``scpipeline.synth.writers``), the readers
(``scpipeline.ingest.readers``), the JSON Schemas and ROS ``.msg`` files in ``data_schema/``.

Units and frames: SI (m, s, m/s, m/s^2, rad, microvolts); positions in the intersection
frame of docs/model.md section 1 (origin at the conflict-area corner where the two lanes meet,
x east along the HV's road, y north along the AV's road); ``heading`` counter-clockwise from
+x; ``stamp`` in seconds since the start of the session recording (the container's log time
is the same instant, in integer nanoseconds).

Order and gaps: a recorder may write the messages in any order (MCAP allows it); ingest takes
them by log time, and puts a message written up to 10 s late back in place in a file read
without an index. The messages of one log time are taken in a fixed order: ``/hv/geometry``,
then the ``end``, ``done``, ``spawn`` and ``switch_on`` events, then the others, so that an
event goes with the states of its own instant. Between an episode's ``spawn`` and ``done``
a gap of more than 0.2 s in ``/hv/state`` or ``/av/state``, two messages of one topic with
one stamp and different values, or a non-finite number in an event quarantine the episode.
"""

from __future__ import annotations

from dataclasses import dataclass

from scpipeline.contract import vocabulary

PACKAGE = "scpipe_msgs"


@dataclass(frozen=True)
class Field:
    name: str
    ros_type: str  # ROS primitive type, with [] for a variable-length array
    unit: str
    doc: str


@dataclass(frozen=True)
class MessageType:
    name: str  # e.g. "VehicleState"; ROS 2 type "scpipe_msgs/msg/VehicleState"
    fields: tuple[Field, ...]
    doc: str

    @property
    def ros2_name(self) -> str:
        return f"{PACKAGE}/msg/{self.name}"

    @property
    def ros1_name(self) -> str:
        return f"{PACKAGE}/{self.name}"

    def msg_definition(self) -> str:
        """The ``.msg`` text (the same for ROS 1 and ROS 2: only primitive types are used)."""
        return "".join(f"{f.ros_type} {f.name}\n" for f in self.fields)

    def field_names(self) -> tuple[str, ...]:
        return tuple(f.name for f in self.fields)


_STAMP = Field("stamp", "float64", "s", "time since the session start")

VEHICLE_STATE = MessageType(
    "VehicleState",
    (
        _STAMP,
        Field("x", "float64", "m", "front-bumper centre, intersection frame"),
        Field("y", "float64", "m", "front-bumper centre, intersection frame"),
        Field("heading", "float64", "rad", "counter-clockwise from +x"),
        Field("speed", "float64", "m/s", "longitudinal speed, >= 0"),
        Field("accel", "float64", "m/s^2", "longitudinal acceleration"),
    ),
    "State of one vehicle at 50 Hz.",
)

CONTROLS = MessageType(
    "Controls",
    (
        _STAMP,
        Field("steering", "float64", "rad", "steering-wheel angle, positive left"),
        Field("throttle", "float64", "1", "pedal position in [0, 1]"),
        Field("brake", "float64", "1", "pedal position in [0, 1]"),
    ),
    "The human driver's inputs at 50 Hz.",
)

DECISION = MessageType(
    "Decision",
    (
        _STAMP,
        Field("algorithm", "string", "", "sc, nosc or rss"),
        Field("decision", "string", "", "yield, go or aeb"),
        Field("accel_cmd", "float64", "m/s^2", "commanded acceleration"),
        Field("visibility", "float64", "1", "F(theta) of the AV at the present positions"),
        Field("rule", "string", "", "RSS: the rule that held (or Dangerous); empty for the game"),
        Field(
            "u_av", "float64[]", "1", "U_AV for (AV,HV) = (Y,Y), (Y,N), (N,Y), (N,N); empty for RSS"
        ),
        Field("u_hv", "float64[]", "1", "U_HV in the same order; empty for RSS"),
    ),
    "One AV decision at 10 Hz.",
)

EPISODE_EVENT = MessageType(
    "EpisodeEvent",
    (
        _STAMP,
        Field("session_id", "string", "", "recording session"),
        Field("subject_id", "string", "", "subject driving the HV"),
        Field("episode_index", "int32", "", "0-based index of the interaction in the session"),
        Field("algorithm", "string", "", "sc, nosc or rss"),
        Field("speed_limit_kmh", "float64", "km/h", "speed limit of the block"),
        Field("kind", "string", "", "spawn, switch_on, end or done"),
    ),
    "Protocol markers; ingest cuts recordings into episodes at these.",
)

EEG = MessageType(
    "EEG",
    (
        _STAMP,
        Field("fs", "float64", "Hz", "sampling rate"),
        Field("channels", "string[]", "", "channel names, e.g. Fz, Cz"),
        Field(
            "samples",
            "float64[]",
            "uV",
            "channel-major: all samples of channels[0], then channels[1] ...; "
            "stamp is the time of the first sample",
        ),
    ),
    "A chunk of EEG (0.2 s).",
)

GEOMETRY = MessageType(
    "Geometry",
    (
        _STAMP,
        Field("lane_width", "float64", "m", "lane width c"),
        Field("hv_length", "float64", "m", "HV length"),
        Field("hv_width", "float64", "m", "HV width"),
        Field("av_length", "float64", "m", "AV length"),
        Field("av_width", "float64", "m", "AV width"),
        Field("cab_w", "float64", "m", "cab width w"),
        Field("cab_w_e", "float64", "m", "eye to the cab's left side"),
        Field("cab_l_e", "float64", "m", "eye to the cab front"),
        Field("cab_h_e", "float64", "m", "eye height"),
        Field("cab_h_sm", "float64", "m", "side-window sill height"),
        Field("cab_h_fm", "float64", "m", "windshield lower edge height"),
        Field("cab_length", "float64", "m", "cab length"),
    ),
    "The truck's cab and the vehicles' dimensions, published once.",
)

#: topic -> message type, for the default (scpipe simulate) recorder layout.
TOPICS: dict[str, MessageType] = {
    "/hv/state": VEHICLE_STATE,
    "/hv/controls": CONTROLS,
    "/av/state": VEHICLE_STATE,
    "/av/decision": DECISION,
    "/episode/event": EPISODE_EVENT,
    "/eeg": EEG,
    "/hv/geometry": GEOMETRY,
}

MESSAGE_TYPES: tuple[MessageType, ...] = (
    VEHICLE_STATE,
    CONTROLS,
    DECISION,
    EPISODE_EVENT,
    EEG,
    GEOMETRY,
)

EVENT_KINDS = ("spawn", "switch_on", "end", "done")
#: The values of ``/av/decision``'s ``decision`` field, in the order the JSON Schemas list them.
DECISIONS = tuple(
    vocabulary.DECISION_NAMES[c]
    for c in (vocabulary.DEC_YIELD, vocabulary.DEC_GO, vocabulary.DEC_AEB)
)

#: Container formats that ``scpipe simulate`` writes and ``scpipe ingest`` reads.
FORMATS = ("mcap", "mcap-ros2", "ros1", "ros2")
