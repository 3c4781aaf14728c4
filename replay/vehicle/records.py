"""The records of the recorder's ring: the fixed layouts the control thread packs
(:class:`replay.vehicle.recorder.Recorder`) and the writer process unpacks
(:mod:`replay.log.writer`), one struct per record kind, plain floats and ints.

Every record starts with the header (kind, size [bytes], the recorder's drop count, t_ns);
a cycle record holds every replay input and output of one pipeline cycle; events and
supervisor states carry their texts after the fixed part, each cut to its limit."""

from __future__ import annotations

import collections
import struct

from replay import format as lf


def layout(*fields: tuple[str, str]):
    """A struct for named fields and the namedtuple that names its unpacked values."""
    names = [name for name, _ in fields]
    return struct.Struct("<" + "".join(code for _, code in fields)), collections.namedtuple("_Record", names)


HEADER_FIELDS = (("kind", "B"), ("size", "H"), ("drops", "Q"), ("t_ns", "q"))
HEADER, Header = layout(*HEADER_FIELDS)
CYCLE, CycleRecord = layout(
    *HEADER_FIELDS, ("cycle", "Q"),
    ("arrival_ns", "q"), ("written_ns", "q"), ("period_ns", "q"), ("overrun", "?"),
    ("sample_t_ns", "q"), ("seq", "q"), ("gyro", "q"), ("tilt", "q"), ("pot", "q"), ("battery", "q"),
    ("status", "q"), ("samples_missed", "q"), ("late_periods", "q"), ("stop_request", "q"),
    ("samples_dropped", "q"),
    ("gyro_value", "d"), ("gyro_flags", "q"), ("tilt_value", "d"), ("tilt_flags", "q"),
    ("pot_value", "d"), ("pot_flags", "q"), ("battery_value", "d"), ("battery_flags", "q"),
    ("theta", "d"), ("omega", "d"), ("gyro_bias", "d"), ("nis", "d"), ("delta", "d"), ("delta_dot", "d"),
    ("accel_compensation", "d"), ("observer_torque", "d"),
    ("pitch_kp_hat", "d"), ("pitch_kd_hat", "d"), ("pitch_k_robust", "d"), ("s_pitch", "d"),
    ("yaw_kp_hat", "d"), ("yaw_kd_hat", "d"), ("yaw_k_robust", "d"), ("s_yaw", "d"),
    ("pitch_t", "d"), ("yaw_t", "d"), ("theta_ref", "d"), ("engaged", "?"), ("steering", "?"),
    ("c_theta", "d"), ("c_delta", "d"), ("c_left", "d"), ("c_right", "d"), ("omega_left", "d"),
    ("omega_right", "d"), ("duty_left_requested", "d"), ("duty_right_requested", "d"),
    ("duty_left", "d"), ("duty_right", "d"), ("brake", "?"), ("flags_left", "q"), ("flags_right", "q"),
    ("command_seq", "q"), ("finite", "?"),
    ("wheel_left", "q"), ("wheel_right", "q"), ("wheel_left_value", "d"), ("wheel_left_flags", "q"),
    ("wheel_right_value", "d"), ("wheel_right_flags", "q"), ("speed", "d"))
EVENT, EventRecord = layout(*HEADER_FIELDS, ("level", "B"), ("line", "Q"), ("message_len", "H"),
                               ("name_len", "H"), ("file_len", "H"))
SUPERVISOR, SupervisorRecord = layout(*HEADER_FIELDS, ("flags", "q"), ("mode_len", "H"), ("reason_len", "H"))
#: a simulated sample's truth: the fields of htv_hw.sim.vehicle.SampleTruth after t_ns (the header's), in order
TRUTH_FIELDS = (("t", "d"), ("pitch", "d"), ("pitch_rate", "d"), ("speed", "d"), ("yaw_error", "d"),
                 ("yaw_rate", "d"), ("fallen", "?"), ("slipping", "?"), ("bridge", "q"), ("duty_left", "d"),
                 ("duty_right", "d"), ("current_left", "d"), ("current_right", "d"))
TRUTH, TruthRecord = layout(*HEADER_FIELDS, *TRUTH_FIELDS)
#: a checkpoint (replay.vehicle.checkpoint): the cycle, the loop's state (``known`` bit 1: previous_seq, bit 2: best_ns
#: are set), then the JSON of the state's layout (paths and struct codes) and the state's leaves packed by it
CHECKPOINT, CheckpointRecord = layout(*HEADER_FIELDS, ("cycle", "Q"), ("previous_seq", "q"), ("best_ns", "q"),
                                         ("last_t_ns", "q"), ("known", "B"), ("layout_len", "H"),
                                         ("values_len", "H"))

KIND_CYCLE, KIND_EVENT, KIND_SUPERVISOR, KIND_CLOSE, KIND_TRUTH, KIND_CHECKPOINT = 1, 2, 3, 4, 5, 6
FIXED_SIZE = {KIND_CYCLE: CYCLE.size, KIND_EVENT: EVENT.size, KIND_SUPERVISOR: SUPERVISOR.size,
               KIND_CLOSE: HEADER.size, KIND_TRUTH: TRUTH.size, KIND_CHECKPOINT: CHECKPOINT.size}
pack_cycle_into = CYCLE.pack_into
CYCLE_SIZE = CYCLE.size
#: the channels of each record kind's messages (what a lost record costs, per channel)
KIND_TOPICS = {KIND_CYCLE: (lf.TOPIC_SAMPLE, lf.TOPIC_MEASUREMENTS, lf.TOPIC_ESTIMATE, lf.TOPIC_REGULATOR,
                              lf.TOPIC_COMMAND, lf.TOPIC_TIMING),
                KIND_EVENT: (lf.TOPIC_EVENTS,), KIND_SUPERVISOR: (lf.TOPIC_SUPERVISOR,), KIND_TRUTH: (lf.TOPIC_TRUTH,),
                KIND_CHECKPOINT: (lf.TOPIC_CHECKPOINT,)}

#: largest UTF-8 sizes of an event's / a supervisor state's strings [bytes]: a record takes at most 29 slots
TEXT_LIMITS = {"message": 3000, "name": 200, "file": 300, "mode": 200, "reason": 3000}
CUT_MARK = "…[cut]".encode()
#: the largest record [bytes]: an event or a supervisor state with every text at its limit
LARGEST_RECORD = max(EVENT.size + TEXT_LIMITS["message"] + TEXT_LIMITS["name"] + TEXT_LIMITS["file"],
                      SUPERVISOR.size + TEXT_LIMITS["mode"] + TEXT_LIMITS["reason"])
SHED_TEXT_BYTES = 400  # what the texts of the event that reports shed diagnostics take at most [bytes]


def text(value: str, kind: str) -> bytes:
    """UTF-8 of ``value``; beyond its limit it is cut, visibly marked ``…[cut]``."""
    data = str(value).encode("utf-8", "replace")
    limit = TEXT_LIMITS[kind]
    if len(data) <= limit:
        return data
    return data[:limit - len(CUT_MARK)].decode("utf-8", "ignore").encode() + CUT_MARK
