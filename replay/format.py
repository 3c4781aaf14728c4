"""The ride-log format: topics, one JSON Schema per channel, metadata records, encoding.

A ride log is an MCAP file (profile ``"htv"``) whose channels carry JSON messages
(MCAP message encoding ``"json"``) described by JSON Schemas (draft-07, see below; MCAP
schema encoding ``"jsonschema"``), which Foxglove decodes with no plug-in.  docs/log-format.md
describes every field; this module is the one place that defines them.

Exact numbers.  JSON numbers are written from Python floats by ``repr``, which round-trips
every finite double exactly.  NaN and ±inf are not JSON: a non-finite float is written as
``null`` — the field stays, so a generic reader (a Foxglove plot, a table) sees a gap in
that column, not a missing one — and its kind is named in the message's ``nonfinite``
list as ``{"field": "battery.value", "value": "NaN"}`` (values ``"NaN"``, ``"-NaN"``,
``"Infinity"``, ``"-Infinity"``; the sign of a NaN is kept, its payload bits are not —
Python arithmetic only makes the default quiet NaN).  :func:`decode_message` puts them
back, so decoding gives the float that was recorded.  Logs written before left such a
field out instead (the same ``nonfinite`` list); the decoder restores both.  Float fields
are therefore not in a schema's ``required`` list; integers, booleans and strings are.

Schemas accept that ``null``, and Foxglove still reads them: Foxglove's JSON Schema
parser (``parseJsonSchema`` of foxglove/studio's mcap-support) takes a field's type from
its ``"type"`` and throws for a list of types (the channel would not decode), so a float field is ``{"$ref": "#/definitions/number", "type":
"number"}`` in a draft-07 schema, where a validator follows only the ``$ref`` (draft-07
§8.3: the other keywords beside it are ignored) — ``["number", "null"]`` — and Foxglove
reads ``"type": "number"``.

Format version rule: :data:`FORMAT_VERSION` goes up whenever a field changes meaning or
unit, or a field or channel is removed or renamed; adding an optional field or channel
does not change it.  A reader refuses logs of a newer version than its own.
"""

from __future__ import annotations

import enum
import json
import math
import struct
import subprocess
import zlib
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

from mcap.writer import IndexType
from orjson import loads as _loads  # the same values as json (floats correctly rounded), ~6x faster

from htv_ctrl.errors import ConfigError, LogFormatError
from htv_ctrl.version import package_version

#: version of this log format (see the module docstring for when it changes)
FORMAT_VERSION = 2
#: the MCAP header's profile
PROFILE = "htv"
#: the MCAP indexes a ride log carries: all of them — chunk, message, metadata and attachment
#: indexes.  The message indexes (one record per channel after each chunk) are what the
#: reference reader (``@mcap/core``'s McapIndexedReader, Foxglove's) needs to open a log
#: whose chunks are indexed, and let a reader take one channel's messages out of a chunk
#: without walking the others
INDEX_TYPES = IndexType.ALL
SCHEMA_ENCODING = "jsonschema"
MESSAGE_ENCODING = "json"
#: the channel schemas' dialect: draft-07, for its "$ref" that overrides the keywords beside it (module docstring)
_DRAFT = "http://json-schema.org/draft-07/schema#"

TOPIC_SAMPLE = "/htv/sample"
TOPIC_MEASUREMENTS = "/htv/measurements"
TOPIC_ESTIMATE = "/htv/estimate"
TOPIC_REGULATOR = "/htv/regulator"
TOPIC_COMMAND = "/htv/command"
TOPIC_TIMING = "/htv/timing"
TOPIC_SUPERVISOR = "/htv/supervisor"
TOPIC_EVENTS = "/htv/events"
TOPIC_TRUTH = "/htv/truth"
TOPIC_CHECKPOINT = "/htv/checkpoint"

#: MCAP metadata record names
META_FORMAT = "htv.format"        # format_version, htv (package version), git (describe)
META_CONFIG = "htv.config"        # json (ControllerConfig.to_dict()), toml (its TOML text)
META_DEVICES = "htv.devices"      # json (DeviceSet.to_dict())
META_SCENARIO = "htv.scenario"    # json (the caller's scenario/backend description)
META_RECORDER = "htv.recorder"    # written on close: drops, write_errors, messages, ending
META_EXCITATION = "htv.excitation"  # json (replay.vehicle.excitation.Excitation.to_dict()); only an excited ride's
META_CLOCK = "htv.clock"          # start_utc, log_time_offset_ns (see clock_record); optional: absent in older logs


class LogLevel(enum.IntEnum):
    """Severity of an event: the values of Foxglove's ``foxglove.LogLevel``."""

    UNKNOWN = 0
    DEBUG = 1
    INFO = 2
    WARNING = 3
    ERROR = 4
    FATAL = 5


# -- schema building blocks ------------------------------------------------------------
_NUMBER_REF = "#/definitions/number"
#: the definitions of every channel schema: what a float field's ``$ref`` names
_DEFINITIONS = {"number": {"type": ["number", "null"],
                           "description": "a float; null where it was NaN or ±inf, its value then in nonfinite"}}


def _number(description: str) -> dict:
    """A float field: a number, or null where the value was non-finite (see ``nonfinite``);
    Foxglove reads its ``type``, a draft-07 validator its ``$ref`` (module docstring)."""
    return {"$ref": _NUMBER_REF, "type": "number", "description": description}


def _integer(description: str, minimum: int | None = None) -> dict:
    schema: dict[str, Any] = {"type": "integer", "description": description}
    if minimum is not None:
        schema["minimum"] = minimum
    return schema


def _boolean(description: str) -> dict:
    return {"type": "boolean", "description": description}


def _string(description: str) -> dict:
    return {"type": "string", "description": description}


def _required(properties: dict) -> list[str]:
    """Every property except floats (left out where non-finite in older logs, see ``nonfinite``)."""
    return [name for name, prop in properties.items() if prop.get("type") != "number"]


def _object(description: str, properties: dict) -> dict:
    return {"type": "object", "description": description, "properties": properties,
            "required": _required(properties), "additionalProperties": False}


_NONFINITE_VALUES = {"NaN": math.nan, "-NaN": -math.nan, "Infinity": math.inf, "-Infinity": -math.inf}

_NONFINITE = {
    "type": "array",
    "description": "present only when a float field is NaN or ±inf: that field is null (left out in older logs) "
                   "and its value is listed here (path with dots, e.g. battery.value)",
    "items": {"type": "object",
              "properties": {"field": {"type": "string", "description": "dotted path of the non-finite field"},
                             "value": {"type": "string", "enum": list(_NONFINITE_VALUES),
                                       "description": "the non-finite value"}},
              "required": ["field", "value"], "additionalProperties": False},
}


def _message_schema(title: str, description: str, properties: dict, optional: tuple[str, ...] = ()) -> dict:
    """A top-level channel schema (its ``title`` is the MCAP schema name); the fields
    named ``optional`` were added after format 2 and are not required."""
    return {"$schema": _DRAFT, "title": title, "description": description, "type": "object",
            "definitions": _DEFINITIONS,
            "properties": {**properties, "nonfinite": _NONFINITE},
            "required": [name for name in _required(properties) if name not in optional],
            "additionalProperties": False}


def _reading(quantity: str, unit: str) -> dict:
    return _object(f"{quantity}, converted by its device adapter", {
        "value": _number(f"{quantity} [{unit}]"),
        "flags": _integer("SensorFlag bits [1]: 1 DISCONNECTED, 2 OUT_OF_RANGE, 4 SATURATED, 8 NOT_MEASURED; "
                          "0 = plausible", 0)})


def _regulator(channel: str, x: str, unit_s: str, unit_kp: str, unit_kd: str) -> dict:
    return _object(f"the {channel} regulator", {
        "kp_hat": _number(f"adapted gain K̂P of the {channel} law, after this cycle's Step 5 [{unit_kp}]"),
        "kd_hat": _number(f"adapted gain K̂D of the {channel} law, after this cycle's Step 5 [{unit_kd}]"),
        "k_robust": _number(f"robust gain K of the {channel} law, after this cycle's Step 5 [N·m]"),
        "s": _number(f"switching function s = P12·{x} + P22·{x}̇ of (14)/(28), this cycle "
                     f"[{unit_s}, with P12 in s², P22 in s³]"),
        "t": _number(f"time t of the {channel} law's robust slope min(a + b·t, cap) of (28)/(29), after this "
                     "cycle's Step 5 [s]: it grows by T on each cycle the regulator adapts, and the next cycle's "
                     "robust term uses it, with the gains logged here (optional: absent in older logs)")})


_SAMPLE = _message_schema("htv.Sample", "the raw HAL sample exactly as received, and the samples the loop "
                          "counted missing before it — the replay input", {
    "t_ns": _integer("microcontroller timestamp [ns]"),
    "seq": _integer("frame sequence number [1] (uint16, wraps)"),
    "gyro": _integer("gyro ADC code [counts]"),
    "tilt": _integer("tilt sensor ADC code [counts]"),
    "pot": _integer("handlebar potentiometer ADC code [counts]"),
    "battery": _integer("battery divider ADC code [counts]; -1 = not measured"),
    "status": _integer("microcontroller Status bits [1]: 1 ARMED, 2 WATCHDOG_TRIPPED, 4 ADC_OVERRUN, "
                       "8 BROWNOUT, 16 BRAKE"),
    "samples_missed": _integer("sample periods that passed without a sample before this cycle [1]: the gap in "
                               "sequence numbers since the previous cycle, as the ride loop passed it to "
                               "Pipeline.output", 0),
    "late_periods": _integer("sample periods this sample reached the host later than the link's fixed latency, "
                             "from its timestamp against the host's arrival clock, as the ride loop passed it to "
                             "Pipeline.output [1] (optional: absent in older logs, read as 0)", 0),
    "stop_request": _integer("the ride loop's stop request passed to Pipeline.output [1]: 0 none, 1 ride time "
                             "over, 2 operator (Ctrl-C / SIGTERM) (optional, read as 0)", 0),
    "samples_dropped": _integer("samples the ride loop received before this one and dropped by the sequence rule: "
                                "duplicates and late ones (htv_hw.sequence) [1] (optional, read as 0)", 0),
    "crc": _integer("CRC-32 of this message's other fields as recorded (sample_checksum) [1]: an edit or damage "
                    "after recording no longer matches it (optional: absent in older logs, then not checked)", 0),
    "wheel_left": _integer("left wheel encoder counter [counts] (uint16, wraps; the motor's angle relative to the "
                           "chassis); -1 = no encoders (optional: absent in older logs, read as -1)", -1),
    "wheel_right": _integer("right wheel encoder counter [counts] (as wheel_left)", -1)},
    optional=("late_periods", "stop_request", "samples_dropped", "crc", "wheel_left", "wheel_right"))

#: the /htv/sample fields :func:`sample_checksum` covers, in order
CHECKSUM_FIELDS = ("t_ns", "seq", "gyro", "tilt", "pot", "battery", "status", "samples_missed", "late_periods",
                   "stop_request", "samples_dropped")
#: the fields added after the checksum was defined: covered, in order, only where the message has them
CHECKSUM_ADDED = ("wheel_left", "wheel_right")
_CHECKSUMMED = struct.Struct("<" + "q" * len(CHECKSUM_FIELDS))
_CHECKSUMMED_ADDED = struct.Struct("<" + "q" * len(CHECKSUM_ADDED))
_ZEROS = (0,) * len(CHECKSUM_FIELDS)


def sample_checksum(message: dict) -> int:
    """The ``crc`` of a /htv/sample message: CRC-32 (zlib) of its :data:`CHECKSUM_FIELDS`
    as little-endian int64, a missing optional field as 0, continued over
    :data:`CHECKSUM_ADDED` where the message has them (so older logs keep their sums)."""
    crc = zlib.crc32(_CHECKSUMMED.pack(*map(message.get, CHECKSUM_FIELDS, _ZEROS)))
    if CHECKSUM_ADDED[0] in message:
        crc = zlib.crc32(_CHECKSUMMED_ADDED.pack(*map(message.get, CHECKSUM_ADDED, (-1,) * len(CHECKSUM_ADDED))),
                         crc)
    return crc

_MEASUREMENTS = _message_schema("htv.Measurements", "the sample's counts converted to SI with plausibility flags", {
    "gyro": _reading("gyro pitch rate ωP", "rad/s"),
    "tilt": _reading("tilt sensor pitch angle θP", "rad"),
    "pot": _reading("handlebar yaw error δ", "rad"),
    "battery": _reading("battery pack voltage", "V"),
    "wheel_left": _reading("left wheel spin relative to the chassis from its encoder (optional: absent in older "
                           "logs)", "rad/s"),
    "wheel_right": _reading("right wheel spin relative to the chassis from its encoder (optional)", "rad/s")},
    optional=("wheel_left", "wheel_right"))

_ESTIMATE = _message_schema("htv.Estimate", "the filter's estimates (Step 1)", {
    "theta": _number("pitch estimate θ̂P [rad] (+ forward)"),
    "omega": _number("pitch rate estimate ω̂P used by the pitch law [rad/s]"),
    "gyro_bias": _number("gyro bias estimate [rad/s] (0 with the first-order filters)"),
    "nis": _number("normalised innovation squared of the tilt update [1] (the Kalman χ² test); "
                   "NaN where there is none (first-order filters, tilt flagged)"),
    "delta": _number("yaw error δ used by the yaw law [rad]"),
    "delta_dot": _number("yaw error rate δ̇ used by the yaw law [rad/s]"),
    "accel_compensation": _number("axle acceleration v̇ commanded by (34)/(35), carried to the next cycle: what "
                                  "the tilt sensor's reading is compensated with (filter.accel_compensation) [m/s²]"),
    "observer_torque": _number("pitch torque Cθ carried to the next cycle: the tilt observer's prediction "
                               "input [N·m] (0 while disengaged)"),
    "speed": _number("the supervisor's speed estimate v̂ used by pushback and the stop test [m/s]: the wheel "
                     "encoders' where valid (supervisor.speed_source), else R·(ω_L + ω_R)/2 of the commands "
                     "(optional: absent in older logs)")})

_REGULATOR = _message_schema("htv.Regulators", "regulator internals and inputs of both channels (6)/(17), "
                             "(31)/(33)", {
    "pitch": _regulator("pitch", "x", "rad·s²", "N·m/rad", "N·m·s/rad"),
    "yaw": _regulator("yaw", "δ", "rad·s²", "N·m/rad", "N·m·s/rad"),
    "theta_ref": _number("pitch setpoint θ_ref the pitch law regulated to this cycle (the supervisor's pushback, "
                         "decided the cycle before; 0 after a disengaged cycle): the pitch law's state is "
                         "x = θ̂ − θ_ref [rad] (optional: absent in older logs)"),
    "engaged": _boolean("this cycle's duties were the controller's (the supervisor's engaged modes: they reached "
                        "the motors) and Step 5 adapted (when the cycle was finite); false: disarmed, braking or "
                        "the device's fallback, nothing adapted (optional: absent in older logs)"),
    "steering": _boolean("the yaw law steered this cycle (the supervisor let it and the pot was valid): Cδ is "
                         "its output and the yaw regulator adapts when engaged; false: Cδ held at 0, the yaw gains "
                         "and t kept (optional: absent in older logs)")},
    optional=("engaged", "steering"))

_COMMAND = _message_schema("htv.Command", "the commands of Steps 2–4 and the command written to the HAL", {
    "c_theta": _number("pitch control torque Cθ (6)/(30) [N·m]"),
    "c_delta": _number("yaw control torque Cδ (17)/(32) [N·m]"),
    "c_left": _number("left wheel torque C_L of the decoupling (2) [N·m]"),
    "c_right": _number("right wheel torque C_R of the decoupling (2) [N·m]"),
    "omega_left": _number("left wheel speed command ω_L (34) [rad/s]"),
    "omega_right": _number("right wheel speed command ω_R (35) [rad/s]"),
    "duty_left_requested": _number("left duty the controller asked for, before the supervisor and the "
                                   "H-bridge adapter [1] (signed, 1 = 100 %)"),
    "duty_right_requested": _number("right duty the controller asked for, before the supervisor and the "
                                    "H-bridge adapter [1] (signed, 1 = 100 %)"),
    "duty_left": _number("left duty of the PWM command handed to the HAL: after the supervisor and the "
                         "H-bridge adapter (limit, dead band, slew), an identification ride's excitation "
                         "(htv.excitation) added [1]"),
    "duty_right": _number("right duty of the PWM command handed to the HAL (as duty_left) [1]"),
    "brake": _boolean("the PWM command asks the bridges to brake (both low sides on)"),
    "flags_left": _integer("DriveFlag bits of the left bridge [1]: 1 NON_FINITE, 2 LIMITED, 4 DEAD_BAND, "
                           "8 SLEW_LIMITED", 0),
    "flags_right": _integer("DriveFlag bits of the right bridge [1] (as flags_left)", 0),
    "seq": _integer("the command counter written with the PWM command [1] (uint16, wraps)"),
    "finite": _boolean("Cθ and Cδ were finite (a non-finite cycle writes zero duty and adapts nothing)")})

_TIMING = _message_schema("htv.LoopTiming", "the control loop's timing of this cycle (host monotonic clock)", {
    "cycle": _integer("index of the cycle since the recorder started [1]", 0),
    "arrival_ns": _integer("host time the sample arrived [ns]"),
    "written_ns": _integer("host time the PWM command was written [ns]"),
    "latency_ns": _integer("written_ns - arrival_ns: sample arrival → PWM written [ns]"),
    "period_ns": _integer("arrival_ns minus the previous cycle's arrival_ns [ns]; 0 on the first cycle"),
    "overrun": _boolean("the latency exceeded the deadline (10 % of the sample period)"),
    "recorder_drops": _integer("messages the recorder had dropped (queue full) before this one, "
                               "since the start [1]", 0)})

_SUPERVISOR = _message_schema("htv.SupervisorState", "the safety supervisor's state, logged on every change", {
    "mode": _string("supervisor mode (e.g. arming, running, degraded, shutdown, disarmed)"),
    "reason": _string("why the supervisor is in this mode"),
    "flags": _integer("supervisor flag bits [1] (defined by htv_ctrl.supervisor)")})

_TRUTH = _message_schema("htv.SimTruth", "the simulated vehicle's true state at every simulated sample (also "
                         "those the transport dropped); only a simulated ride's log has it, and replay never "
                         "reads it", {
    "t_ns": _integer("the sample's timestamp [ns] (microcontroller clock; the log time less htv.clock's offset)"),
    "t": _number("the physics' time [s] (it waits while the vehicle stands on its stand)"),
    "pitch": _number("true chassis pitch θP [rad] (+ forward)"),
    "pitch_rate": _number("true chassis pitch rate ωP [rad/s]"),
    "speed": _number("true forward speed of the axle v [m/s]"),
    "yaw_error": _number("true yaw error δ − δ_ref [rad]"),
    "yaw_rate": _number("true yaw rate δ̇ [rad/s]"),
    "fallen": _boolean("the footplate is on the ground (|θP| reached the plant's ground_contact_angle)"),
    "slipping": _boolean("either wheel slips"),
    "bridge": _integer("what the H-bridges did over the sample period that ended here [1]: 0 drive, 1 brake, "
                       "2 coast (disarmed)", 0),
    "duty_left": _number("left duty the bridge applied over that period [1] (0 unless driving)"),
    "duty_right": _number("right duty the bridge applied over that period [1] (0 unless driving)"),
    "current_left": _number("left motor current at the sample [A]"),
    "current_right": _number("right motor current at the sample [A]")})

_CHECKPOINT = _message_schema("htv.Checkpoint", "the pipeline's whole state before a cycle's output (what "
                              "Pipeline.output receives) and the ride loop's carried inputs, every "
                              "checkpoint_interval_s of samples and at cycle 0: where a replay of a recovered log "
                              "restarts after a gap (optional channel; a diagnostic the recorder sheds first)", {
    "cycle": _integer("the cycle this state is the input of (its messages' MCAP sequence) [1]", 0),
    "t_ns": _integer("that cycle's sample timestamp [ns, microcontroller clock]"),
    "state": {"type": "object", "description": "replay.vehicle.pipeline.PipelineState as nested objects, one per NamedTuple, "
                                               "keys its field names, leaves floats (exact; null where non-finite, "
                                               "see nonfinite), integers (IntEnums by value) and booleans; the "
                                               "fields are the recording code's"},
    "loop": _object("the ride loop's state carried to this cycle", {
        "previous_seq": {"type": ["integer", "null"],
                         "description": "the previous cycle's sample sequence number [1]; null at cycle 0"},
        "best_ns": {"type": ["integer", "null"],
                    "description": "the lateness measurement's smallest arrival − t_ns offset so far [ns]; "
                                   "null before the first sample"},
        "last_t_ns": _integer("the lateness measurement's last sample timestamp [ns]")})})


def _foxglove_reference(what: str, description: str) -> dict:
    """foxglove.InputReference / foxglove.StateReference of Foxglove's lineage info."""
    return {"title": f"foxglove.{what.title()}Reference", "description": description, "type": "object",
            "properties": {"topic": {"type": "string", "description": f"Topic name of the {what} message"},
                           "message_id": {"type": "string", "description": f"Unique identifier of the {what} message "
                                                                             "(e.g., UUID7, ULID, or custom format)"}},
            "required": ["topic", "message_id"]}


#: Foxglove's foxglove.Log exactly as it publishes it (github.com/foxglove/foxglove-sdk,
#: schemas/jsonschema/Log.json at 40ea5eb: no "$schema", no additionalProperties, the newer
#: optional message_id and lineage), so events show in Foxglove's Log panel and a message
#: with Foxglove's newer fields is not rejected.  htv writes timestamp (the microcontroller
#: clock), level, message, name, file and line.
_EVENTS = {
    "title": "foxglove.Log",
    "description": "A log message",
    "$comment": "Generated by https://github.com/foxglove/foxglove-sdk",
    "type": "object",
    "properties": {
        "timestamp": {"type": "object", "title": "time",
                      "properties": {"sec": {"type": "integer", "minimum": 0},
                                     "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999}},
                      "description": "Timestamp of log message"},
        "level": {"title": "foxglove.LogLevel", "description": "Log level",
                  "oneOf": [{"title": level.name, "const": int(level), "description": f"{level.name.title()} log level"}
                            for level in LogLevel]},
        "message": {"type": "string", "description": "Log message"},
        "name": {"type": "string", "description": "Process or node name"},
        "file": {"type": "string", "description": "Filename"},
        "line": {"type": "integer", "minimum": 0, "description": "Line number in the file"},
        "message_id": {"type": "string",
                       "description": "Unique identifier for this message (e.g., UUID7, ULID, or custom format)"},
        "lineage": {
            "title": "foxglove.LineageInfo", "description": "Lineage information for tracking data provenance",
            "type": "object",
            "properties": {
                "inputs": {"type": "array",
                           "items": _foxglove_reference("input", "Reference to an input message used in lineage "
                                                                 "tracking"),
                           "description": "References to input messages that contributed to this message"},
                "processing_node": {"type": "string",
                                    "description": "Name of the processing node that produced this message"},
                "state": _foxglove_reference("state", "Optional reference to the state of the processing node")},
            "required": ["inputs", "processing_node"]},
    },
    "required": ["timestamp", "level", "message", "name", "file", "line"],
}


@dataclass(frozen=True)
class ChannelSpec:
    """One channel of a ride log: its topic, schema name and JSON Schema."""

    topic: str
    schema: dict

    @property
    def schema_name(self) -> str:
        """The MCAP schema name (the schema's ``title``)."""
        return self.schema["title"]

    def schema_bytes(self) -> bytes:
        """The schema as the MCAP Schema record's data."""
        return json.dumps(self.schema, ensure_ascii=False, indent=1).encode("utf-8")


#: every channel, in the order a recorder registers them
CHANNELS: tuple[ChannelSpec, ...] = (
    ChannelSpec(TOPIC_SAMPLE, _SAMPLE),
    ChannelSpec(TOPIC_MEASUREMENTS, _MEASUREMENTS),
    ChannelSpec(TOPIC_ESTIMATE, _ESTIMATE),
    ChannelSpec(TOPIC_REGULATOR, _REGULATOR),
    ChannelSpec(TOPIC_COMMAND, _COMMAND),
    ChannelSpec(TOPIC_TIMING, _TIMING),
    ChannelSpec(TOPIC_SUPERVISOR, _SUPERVISOR),
    ChannelSpec(TOPIC_EVENTS, _EVENTS),
    ChannelSpec(TOPIC_TRUTH, _TRUTH),
    ChannelSpec(TOPIC_CHECKPOINT, _CHECKPOINT),
)
CHANNEL_BY_TOPIC = {spec.topic: spec for spec in CHANNELS}
#: the channels a log may lack: a recorder registers them with their first message
OPTIONAL_TOPICS = (TOPIC_TRUTH, TOPIC_CHECKPOINT)
#: the channels a log must register (a recorder registers all of them at the start)
REQUIRED_TOPICS = tuple(spec.topic for spec in CHANNELS if spec.topic not in OPTIONAL_TOPICS)


# -- messages --------------------------------------------------------------------------
_dumps = json.JSONEncoder(ensure_ascii=False, separators=(",", ":"), allow_nan=True).encode


def _nonfinite_name(x: float) -> str:
    if x != x:
        return "-NaN" if math.copysign(1.0, x) < 0.0 else "NaN"
    return "Infinity" if x > 0.0 else "-Infinity"


def _nulled(obj: dict, prefix: str, kinds: list) -> dict:
    """A copy of ``obj`` with each non-finite float None, its kind appended to ``kinds``."""
    clean = {}
    for key, value in obj.items():
        if isinstance(value, float) and not math.isfinite(value):
            kinds.append({"field": prefix + key, "value": _nonfinite_name(value)})
            clean[key] = None
        elif isinstance(value, dict):
            clean[key] = _nulled(value, f"{prefix}{key}.", kinds)
        else:
            clean[key] = value
    return clean


def encode_message(message: dict) -> bytes:
    """A message dict → the JSON bytes of an MCAP message (floats exact; a non-finite
    float written as null, its value listed in ``nonfinite``)."""
    text = _dumps(message)
    if "NaN" in text or "Infinity" in text:  # only then can a float be non-finite
        kinds: list = []
        clean = _nulled(message, "", kinds)
        if kinds:
            clean["nonfinite"] = kinds
            text = _dumps(clean)
    return text.encode("utf-8")


def decode_message(data: bytes) -> dict:
    """JSON bytes of a message → the dict that was encoded (non-finite floats restored).
    Raises :class:`~htv_ctrl.errors.LogFormatError` for bytes that are not such a message."""
    try:
        message = _loads(data)
    except (ValueError, UnicodeDecodeError) as err:
        raise LogFormatError(f"message is not valid JSON: {err}") from None
    return _checked(message)


def _checked(message) -> dict:
    """A parsed message as the dict that was encoded: an object, its non-finite floats
    (listed in ``nonfinite``; null, or left out in older logs) restored; LogFormatError
    otherwise."""
    if not isinstance(message, dict):
        raise LogFormatError(f"message is a JSON {type(message).__name__}, not an object")
    kinds = message.pop("nonfinite", None)
    if kinds:
        try:
            for entry in kinds:
                *parents, name = entry["field"].split(".")
                target = message
                for parent in parents:
                    target = target[parent]
                target[name] = _NONFINITE_VALUES[entry["value"]]
        except (KeyError, TypeError, AttributeError) as err:
            raise LogFormatError(f"message has a malformed nonfinite entry: {err!r}") from None
    return message


def decode_messages(datas: list[bytes]) -> list[dict]:
    """:func:`decode_message` of each of ``datas``, at once: one JSON parse per message,
    and the check and restoring of :func:`decode_message` only for those that need it
    (non-finite floats to restore, or not an object) — a quarter less time on a long
    log's channels.
    Raises :class:`~htv_ctrl.errors.LogFormatError` as :func:`decode_message` does, for
    the first message at fault."""
    try:
        messages = list(map(_loads, datas))
    except (ValueError, UnicodeDecodeError):
        return [decode_message(data) for data in datas]   # raises for the first bad one
    for k, message in enumerate(messages):
        if type(message) is not dict or "nonfinite" in message:
            messages[k] = _checked(message)
    return messages


# -- metadata --------------------------------------------------------------------------
def software_version() -> dict[str, str]:
    """``{"htv": package version or "unknown", "git": git describe or ""}``; never fails."""
    try:
        done = subprocess.run(["git", "describe", "--always", "--dirty", "--tags"],
                              cwd=Path(__file__).resolve().parent, capture_output=True, text=True, timeout=5)
        git = done.stdout.strip() if done.returncode == 0 else ""
    except (OSError, subprocess.SubprocessError):
        git = ""
    return {"htv": package_version(), "git": git}



def metadata_records(config, devices, scenario: dict, excitation=None) -> dict[str, dict[str, str]]:
    """The MCAP metadata records that make a log self-describing: format version and
    software version, the controller configuration (``config``: a ControllerConfig), the
    device calibration (``devices``: a DeviceSet), the ``scenario`` dict and, for an
    identification ride, the ``excitation`` added to its commands (a
    replay.vehicle.excitation.Excitation, or None).  Raises
    :class:`~htv_ctrl.errors.ConfigError` when ``scenario`` is not JSON-serialisable."""
    if not isinstance(scenario, dict):
        raise ConfigError(f"the ride log's scenario description must be a dict, got {type(scenario).__name__}")
    try:
        scenario_json = json.dumps(scenario, allow_nan=False, sort_keys=True)
    except (TypeError, ValueError) as err:
        raise ConfigError(f"the ride log's scenario description is not plain JSON data: {err}") from None
    version = software_version()
    records = {
        META_FORMAT: {"format_version": str(FORMAT_VERSION), "htv": version["htv"], "git": version["git"]},
        META_CONFIG: {"json": json.dumps(config.to_dict()), "toml": config.to_toml()},
        META_DEVICES: {"json": json.dumps(devices.to_dict())},
        META_SCENARIO: {"json": scenario_json},
    }
    if excitation is not None:
        records[META_EXCITATION] = {"json": json.dumps(excitation.to_dict())}
    return records


def clock_record(start_utc_ns: int, first_t_ns: int) -> dict[str, str]:
    """The :data:`META_CLOCK` record of a log whose recording started at ``start_utc_ns``
    [ns since 1970-01-01 UTC, wall clock] and whose first message has the microcontroller
    timestamp ``first_t_ns`` [ns]: ``start_utc`` (ISO 8601, UTC, µs) and
    ``log_time_offset_ns`` = log time − microcontroller timestamp [ns], the same for every
    message, so the first message's log time is the recording start.  Log times are then on
    the wall clock (a viewer's timeline shows the date of the ride); the payloads keep the
    microcontroller timestamps, and replay reads only those."""
    start = datetime.fromtimestamp(start_utc_ns // 1000 / 1e6, tz=timezone.utc)
    return {"start_utc": start.strftime("%Y-%m-%dT%H:%M:%S.%fZ"), "log_time_offset_ns": str(start_utc_ns - first_t_ns)}


def log_time_offset(metadata: dict[str, dict[str, str]]) -> int:
    """Log time − microcontroller timestamp [ns] of a log with the metadata records
    ``metadata``: its :data:`META_CLOCK` offset, 0 for a log without one (older logs: log
    time is the microcontroller clock).  Raises :class:`~htv_ctrl.errors.LogFormatError`
    for a malformed record."""
    record = metadata.get(META_CLOCK)
    if record is None:
        return 0
    try:
        return int(record["log_time_offset_ns"])
    except (KeyError, ValueError, TypeError):
        raise LogFormatError(f"metadata {META_CLOCK} has no whole log_time_offset_ns") from None


def foxglove_time(t_ns: int) -> dict:
    """A log time [ns] as Foxglove's time object {sec, nsec} (negative times clamp to 0)."""
    sec, nsec = divmod(max(t_ns, 0), 1_000_000_000)
    return {"sec": sec, "nsec": nsec}
