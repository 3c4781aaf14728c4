"""The replay engine: rerun a ride log through the exact pipeline and check it bit for bit.

A ride log holds every input the pipeline had (the raw samples and the ``samples_missed``,
``late_periods`` and ``stop_request`` the ride loop passed with each, :mod:`replay.vehicle.ride`)
and the configuration it was built from (ControllerConfig and DeviceSet in the log's
metadata).  :func:`load_ride` reads those inputs and the logged outputs — the
``/htv/command``, ``/htv/estimate``, ``/htv/regulator`` and ``/htv/measurements``
messages of every cycle, the supervisor's mode changes (``/htv/supervisor``) and its
events (``/htv/events``, those not raised by the ride loop or the recorder) — in one pass
over the file.  :func:`replay` builds :class:`~replay.vehicle.pipeline.Pipeline` from the logged
(or a given) configuration and runs every sample through it in order, exactly as
:meth:`replay.vehicle.ride.RideLoop.run` does; :func:`compare` sets the recomputed values against
the logged ones with ``==`` (NaN equal to NaN) and checks the logged inputs' integrity
(:mod:`replay.offline.integrity`); :func:`check` does all three.

A truncated log replays up to its last complete cycle (``LoggedRide.truncated_at`` says
where the file stops); a recovered log with gaps (``htv log recover``) replays its readable
stretch from cycle 0 (:class:`Stretch`; ``LoggedRide.stretches`` lists all of them and
``LoggedRide.gaps`` the gaps); a later stretch restarts at its first checkpoint
(``/htv/checkpoint``, :mod:`replay.vehicle.checkpoint`; ``LoggedRide.restarts``) and cannot be
restarted exactly without one (:data:`NO_CHECKPOINT`); when the log's start is lost, the
first stretch that restarts at its checkpoint is the ride (``first_cycle`` its
checkpoint's cycle), and a log without one is refused; a log whose per-cycle messages are
not cycles 0, 1, 2, … (the recorder dropped some, or a message is duplicated or out of
order) cannot be rerun
exactly and raises :class:`~htv_ctrl.errors.LogFormatError` naming what was found.
"""

from __future__ import annotations

import gc
import json
import math
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from operator import itemgetter

import numpy as np

from htv_ctrl.errors import ConfigError, LogFormatError
from htv_hw.hal import Sample
from htv_hw.sequence import classify
from replay.vehicle import checkpoint as cp
from replay import format as lf
from replay.offline.integrity import Finding, findings
from replay.log.reader import ChannelMessages, RideLog, Truncation
from replay.vehicle.excitation import ride_pipeline
from replay.offline.progress import progress
from replay.vehicle.recorder import DIAGNOSTIC_SOURCES
from replay.log.recover import Gap, recovery_gaps
from replay.vehicle.ride import Lateness

#: the /htv/command fields compared on every cycle (their names in reports), in message order
COMMAND_FIELDS: tuple[str, ...] = (
    "c_theta", "c_delta", "c_left", "c_right", "omega_left", "omega_right",
    "duty_left_requested", "duty_right_requested", "duty_left", "duty_right", "brake",
    "flags_left", "flags_right", "seq", "finite")
_ESTIMATE_KEYS = ("theta", "omega", "gyro_bias", "nis", "delta", "delta_dot", "accel_compensation", "observer_torque")
#: the /htv/estimate fields added after format 2
_ESTIMATE_ADDED = ("speed",)
_REGULATOR_KEYS = ("kp_hat", "kd_hat", "k_robust", "s")
#: the /htv/regulator fields added after format 2: each channel's, then the message's own
_REGULATOR_CHANNEL_ADDED = ("t",)
_REGULATOR_ADDED = ("theta_ref", "engaged", "steering")
_SENSORS = ("gyro", "tilt", "pot", "battery")
#: the /htv/measurements readings added after format 2
_SENSORS_ADDED = ("wheel_left", "wheel_right")
#: every per-cycle value compared, in the order a first mismatch is looked for within a
#: cycle: the command, then the filter's estimates (/htv/estimate), the regulators'
#: gains and time after Step 5, switching functions and inputs (θ_ref, engaged,
#: steering; /htv/regulator), and the device adapters' readings of the sample, each
#: sensor's value and flags (/htv/measurements)
FIELDS: tuple[str, ...] = (COMMAND_FIELDS + tuple(f"estimate.{key}" for key in _ESTIMATE_KEYS + _ESTIMATE_ADDED)
                           + tuple(f"regulator.{channel}.{key}" for channel in ("pitch", "yaw")
                                   for key in _REGULATOR_KEYS + _REGULATOR_CHANNEL_ADDED)
                           + tuple(f"regulator.{key}" for key in _REGULATOR_ADDED)
                           + tuple(f"measurements.{sensor}.{key}" for sensor in _SENSORS + _SENSORS_ADDED
                                   for key in ("value", "flags")))
#: the fields of :data:`FIELDS` a log may lack (added after format 2): absent from
#: :attr:`LoggedRide.values` then, and not compared
OPTIONAL_FIELDS: tuple[str, ...] = (tuple(f"estimate.{key}" for key in _ESTIMATE_ADDED)
                                    + tuple(f"regulator.{channel}.{key}" for channel in ("pitch", "yaw")
                                            for key in _REGULATOR_CHANNEL_ADDED)
                                    + tuple(f"regulator.{key}" for key in _REGULATOR_ADDED)
                                    + tuple(f"measurements.{sensor}.{key}" for sensor in _SENSORS_ADDED
                                            for key in ("value", "flags")))
#: event sources that are not the supervisor (the ride loop's overrun / stream-lost
#: events and the recorder's own), left out of the comparison — the events the recorder
#: treats as diagnostics, shed first when its ring is full
NON_SUPERVISOR_SOURCES = DIAGNOSTIC_SOURCES
_TOPICS = (lf.TOPIC_SAMPLE, lf.TOPIC_MEASUREMENTS, lf.TOPIC_ESTIMATE, lf.TOPIC_REGULATOR, lf.TOPIC_COMMAND,
           lf.TOPIC_TIMING, lf.TOPIC_SUPERVISOR, lf.TOPIC_EVENTS)

Event = tuple[int, str, str]  # (level 0–5, name, message)

#: why a stretch of a recovered log after a gap is not replayed when it holds no checkpoint
#: (/htv/checkpoint; older logs have none): what the pipeline carries from cycle to cycle
#: that the log does not hold there
NO_RESTART_STATE = ("the log does not hold all the state the pipeline carries from cycle to cycle (among it the "
                    "Kalman filter's covariance, the supervisor's cycle counters, filtered battery voltage and "
                    "pushback integral), so no replay can restart there exactly")
#: why a later stretch without a checkpoint is not replayed
NO_CHECKPOINT = (f"no checkpoint ({lf.TOPIC_CHECKPOINT}, the pipeline's whole state) in it, and without one "
                 + NO_RESTART_STATE)


@dataclass(frozen=True)
class Stretch:
    """A readable stretch of a recovered log (``htv log recover``): the consecutive
    cycles ``first_cycle`` … ``first_cycle + cycles − 1`` whose every message was saved,
    from sample time ``start_ns`` to ``end_ns`` (the first and last cycle's
    ``Sample.t_ns``) [ns].  The stretch from cycle 0 replays from the pipeline's initial
    state; a later one from its first ``checkpoint`` (a cycle; None when it holds none),
    the state the ride logged there (:attr:`LoggedRide.restarts`).  ``why_not``: why it
    cannot be restarted (no checkpoint, :data:`NO_CHECKPOINT`, or one whose fields
    are not this code's), None when it can (``restartable``)."""

    first_cycle: int
    cycles: int
    start_ns: int
    end_ns: int
    checkpoint: int | None = None
    why_not: str | None = None

    @property
    def restartable(self) -> bool:
        return self.why_not is None

    def to_dict(self, replayed: bool) -> dict:
        """JSON form; ``replayed``: replayed with the ride itself (:attr:`LoggedRide.stretch`)."""
        return {"first_cycle": self.first_cycle, "cycles": self.cycles, "start_ns": self.start_ns,
                "end_ns": self.end_ns, "checkpoint": self.checkpoint, "replayed": replayed,
                "why_not": self.why_not}


@dataclass
class LoggedRide:
    """What a ride log holds for a rerun, cycle by cycle (index = cycle since the
    recorder started): the raw ``samples`` and the ride loop's other pipeline inputs
    ``samples_missed``, ``late_periods`` and ``stop_requests`` as logged (the last two 0 in
    logs older than them, ``late_logged`` False there); ``intact`` (each sample message
    matches its checksum, or has none); ``arrival_ns`` (the host clock at each sample's
    arrival, /htv/timing, from which the loop computed ``late_periods``); the logged
    values of :data:`FIELDS` (``values[field][cycle]``; those of :data:`OPTIONAL_FIELDS` only
    where the log has them — ``regulator.theta_ref`` [rad], ``regulator.engaged`` and
    ``regulator.steering`` (bools), ``regulator.pitch.t`` and ``regulator.yaw.t`` [s] —
    absent from logs recorded before them); ``supervisor`` {cycle: (mode, reason,
    flags)} for each /htv/supervisor message; ``events`` {cycle: [(level, name,
    message)]} of the supervisor's events; the logged ``config`` (ControllerConfig) and
    ``devices`` (DeviceSet); ``path``; ``truncated_at`` (:class:`Truncation` or None);
    ``excitation`` (:class:`~replay.vehicle.excitation.Excitation` of an identification ride, else None);
    for a recovered log with gaps (:func:`replay.log.recover.recovery_gaps`), its ``gaps``
    and all its readable ``stretches`` (:class:`Stretch`), of which this ride holds the
    first, from cycle 0 — or, when the log's start is lost, the first that restarts at
    its checkpoint (:attr:`stretch`) — (both empty for a log without gaps), and
    ``restarts`` {a later stretch's first cycle: the LoggedRide of that stretch from its
    checkpoint on}.  ``first_cycle``: the cycle the lists start at (0, or the checkpoint
    cycle of a ride or restart from a checkpoint);
    ``start``: a restart's (PipelineState, :class:`~replay.vehicle.checkpoint.LoopState`) from
    its checkpoint (None: the initial state); ``checkpoints`` {index: /htv/checkpoint
    message} of the cycles this ride holds, compared with the replayed state."""

    path: str
    config: object
    devices: object
    samples: list[Sample] = field(default_factory=list)
    samples_missed: list[int] = field(default_factory=list)
    late_periods: list[int] = field(default_factory=list)
    late_logged: bool = True
    stop_requests: list[int] = field(default_factory=list)
    intact: list[bool] = field(default_factory=list)
    arrival_ns: list[int] = field(default_factory=list)
    values: dict[str, tuple] = field(default_factory=dict)
    supervisor: dict[int, tuple[str, str, int]] = field(default_factory=dict)
    events: dict[int, list[Event]] = field(default_factory=dict)
    truncated_at: Truncation | None = None
    excitation: object = None
    gaps: tuple[Gap, ...] = ()
    stretches: tuple[Stretch, ...] = ()
    restarts: dict[int, "LoggedRide"] = field(default_factory=dict)
    first_cycle: int = 0
    start: tuple | None = None
    checkpoints: dict[int, dict] = field(default_factory=dict)

    @property
    def cycles(self) -> int:
        """Complete cycles in the log [1]."""
        return len(self.samples)

    @property
    def stretch(self) -> Stretch | None:
        """The stretch of ``stretches`` this ride replays (None for a log without gaps)."""
        return next((s for s in self.stretches if s.first_cycle <= self.first_cycle < s.first_cycle + s.cycles), None)

    @property
    def origin_ns(self) -> int:
        """The sample time of cycle 0 [ns]: the first sample's, or for a ride from a later
        checkpoint (its start lost), that less ``first_cycle`` nominal periods — the
        time the excitation runs on, looked up by cycle count (:mod:`replay.vehicle.excitation`)."""
        return self.samples[0].t_ns - round(self.first_cycle * 1e9 / self.config.rate_hz)


@dataclass
class ReplayResult:
    """The recomputed values of every cycle: ``t_ns`` [ns, microcontroller clock];
    ``values[field][cycle]`` for :data:`FIELDS` (torques [N·m], wheel speeds [rad/s],
    duties [1], brake, bridge flags, command seq; estimates [rad, rad/s]; gains and
    time [s] after Step 5, switching functions, θ_ref [rad], engaged, steering);
    ``modes[cycle]`` (supervisor mode name); ``reasons[cycle]`` and ``fault_flags[cycle]`` (what the ride loop logs on
    a mode change: the last event's message or "", the latched fault bits);
    ``events[cycle]`` (the supervisor's events, (level, name, message)); and
    ``expected_missed[cycle]``, the samples missed the sequence numbers give [1], and
    ``expected_late[cycle]``, the periods late the timestamps and logged arrival times
    give (:class:`replay.vehicle.ride.Lateness`) [1]; ``states`` {cycle: (PipelineState,
    :class:`~replay.vehicle.checkpoint.LoopState`)} the replay started those cycles from, at the
    cycles of the ride's checkpoints."""

    t_ns: list[int]
    values: dict[str, tuple]
    modes: list[str]
    reasons: list[str]
    fault_flags: list[int]
    events: dict[int, list[Event]]
    expected_missed: list[int]
    expected_late: list[int] = field(default_factory=list)
    states: dict[int, tuple] = field(default_factory=dict)

    @property
    def cycles(self) -> int:
        """Cycles replayed [1]."""
        return len(self.t_ns)


@dataclass(frozen=True)
class Mismatch:
    """One differing value: ``cycle`` index, ``t_ns`` [ns], ``field`` (one of
    :data:`FIELDS`, ``mode``, ``supervisor.reason``, ``supervisor.flags``, ``events`` or
    ``sample.samples_missed``, ``sample.late_periods``), the ``logged`` and the ``recomputed`` value."""

    cycle: int
    t_ns: int
    field: str
    logged: object
    recomputed: object

    def to_dict(self) -> dict:
        """JSON-ready form (non-finite floats as strings, events as lists)."""
        return {"cycle": self.cycle, "t_ns": self.t_ns, "field": self.field,
                "logged": _jsonable(self.logged), "recomputed": _jsonable(self.recomputed)}


@dataclass(frozen=True)
class CheckReport:
    """The outcome of :func:`compare`: ``cycles`` compared, ``mismatches`` (differing
    values, counted per field and cycle), ``mismatched_fields`` {field: count},
    ``first_by_field`` {field: its first :class:`Mismatch`},
    ``max_abs_diff`` (the largest |logged − recomputed| over numeric fields; inf where
    one side is NaN and the other not), ``first_mismatch`` (:class:`Mismatch` or None),
    ``truncated_at`` (where an unreadable log stopped, or None), ``findings``, what is
    wrong with the logged inputs themselves (:mod:`replay.offline.integrity`), and
    ``first_cycle``, the cycle compared first (a stretch restarted at its checkpoint; cycle
    numbers in mismatches and findings count from the log's start)."""

    path: str
    cycles: int
    mismatches: int
    mismatched_fields: dict[str, int]
    first_by_field: dict[str, Mismatch]
    max_abs_diff: float
    first_mismatch: Mismatch | None
    truncated_at: Truncation | None
    findings: tuple[Finding, ...] = ()
    first_cycle: int = 0

    @property
    def exact(self) -> bool:
        """Every compared value was equal and the inputs passed every integrity check."""
        return self.mismatches == 0 and not self.findings

    def to_dict(self) -> dict:
        """The JSON form ``htv replay --check --json`` prints."""
        t = self.truncated_at
        return {"path": self.path, "first_cycle": self.first_cycle, "cycles": self.cycles,
                "mismatches": self.mismatches,
                "mismatched_fields": dict(self.mismatched_fields),
                "first_by_field": {name: m.to_dict() for name, m in self.first_by_field.items()},
                "max_abs_diff": _jsonable(self.max_abs_diff),
                "first_mismatch": self.first_mismatch.to_dict() if self.first_mismatch else None,
                "exact": self.exact, "findings": [f.to_dict() for f in self.findings],
                "truncated_at": None if t is None else {"offset": t.offset, "log_time_ns": t.log_time_ns,
                                                        "reason": t.reason, "text": str(t)}}


def _jsonable(value):
    """``value`` as JSON data: a non-finite float as its name ("nan", "inf", "-inf")."""
    if isinstance(value, float) and not math.isfinite(value):
        return str(value)
    if isinstance(value, (tuple, list)):
        return [_jsonable(v) for v in value]
    return value


# -- reading ------------------------------------------------------------------------------
#: the /htv/sample fields read: the Sample's of format 2, then samples_missed
_SAMPLE_KEYS = ("t_ns", "seq", "gyro", "tilt", "pot", "battery", "status", "samples_missed")
_sample_part = itemgetter(*_SAMPLE_KEYS)


def _sample_row(m: dict) -> tuple:
    """The sample's fields of format 2, the encoder counters added since (-1 where
    absent), samples_missed, the ride loop's other pipeline inputs added after format 2
    (late_periods: None where absent, stop_request: 0), and whether the message matches
    its checksum (True where it has none)."""
    get = m.get
    crc = get("crc")
    return (*_sample_part(m), get("wheel_left", -1), get("wheel_right", -1), get("late_periods"),
            get("stop_request", 0), crc is None or crc == lf.sample_checksum(m))
_regulator_part = itemgetter(*_REGULATOR_KEYS)


def _regulator_row(m: dict) -> tuple:
    """The fields of :data:`FIELDS` of a /htv/regulator message, in order; None for each
    one added after format 2 the message lacks."""
    p, y = m["pitch"], m["yaw"]
    return (*_regulator_part(p), *map(p.get, _REGULATOR_CHANNEL_ADDED), *_regulator_part(y),
            *map(y.get, _REGULATOR_CHANNEL_ADDED), *map(m.get, _REGULATOR_ADDED))


_ABSENT_READING = {"value": None, "flags": None}


def _measurements_row(m: dict) -> tuple:
    g, t, p, b = m["gyro"], m["tilt"], m["pot"], m["battery"]  # the order of _SENSORS
    wl, wr = m.get("wheel_left", _ABSENT_READING), m.get("wheel_right", _ABSENT_READING)  # _SENSORS_ADDED
    return (g["value"], g["flags"], t["value"], t["flags"], p["value"], p["flags"], b["value"], b["flags"],
            wl["value"], wl["flags"], wr["value"], wr["flags"])


_estimate_part = itemgetter(*_ESTIMATE_KEYS)


def _estimate_row(m: dict) -> tuple:
    """The fields of :data:`FIELDS` of a /htv/estimate message; None for each one added
    after format 2 the message lacks."""
    return (*_estimate_part(m), *map(m.get, _ESTIMATE_ADDED))


def _event_row(m: dict) -> Event | None:
    """A supervisor event as (level, name, message); None for one of :data:`NON_SUPERVISOR_SOURCES`."""
    if m["name"] in NON_SUPERVISOR_SOURCES:
        return None
    return m["level"], m["name"], m["message"]


#: the per-cycle channels read besides the sample, in the order the recorder writes them: what each message gives
_ROW_OF = {lf.TOPIC_MEASUREMENTS: _measurements_row, lf.TOPIC_ESTIMATE: _estimate_row,
           lf.TOPIC_REGULATOR: _regulator_row, lf.TOPIC_COMMAND: itemgetter(*COMMAND_FIELDS),
           lf.TOPIC_TIMING: itemgetter("arrival_ns")}
#: what a message of each channel read gives
_READ_AS = {lf.TOPIC_SAMPLE: _sample_row, **_ROW_OF,
            lf.TOPIC_SUPERVISOR: itemgetter("mode", "reason", "flags"), lf.TOPIC_EVENTS: _event_row}
#: the ranks of the problems one message can have, in the order they are looked for
_UNDECODABLE, _OUT_OF_ORDER, _FIELD_MISSING = range(3)


def _excitation(log: RideLog):
    """The log's ``htv.excitation`` record as an :class:`~replay.vehicle.excitation.Excitation`, or None."""
    record = log.metadata.get(lf.META_EXCITATION)
    if record is None:
        return None
    from replay.vehicle.excitation import Excitation

    try:
        return Excitation.from_dict(json.loads(record["json"]))
    except (KeyError, ValueError, ConfigError) as err:
        raise LogFormatError(f"ride log {log.path}: its {lf.META_EXCITATION} metadata record is invalid: "
                             f"{err}") from None


def _rows(path: str, topic: str, channel: ChannelMessages) -> tuple[list, tuple | None]:
    """What each message of ``channel`` gives (:data:`_READ_AS`), decoded in one go; and
    the problem (position, rank, text) of the first message that is not a message or
    lacks a field, the rows stopping before it (None when there is none)."""
    read, decode = _READ_AS[topic], lf.decode_message
    try:
        return list(map(read, lf.decode_messages(channel.data))), None
    except (LogFormatError, KeyError):  # find the first message at fault
        pass
    rows: list = []
    for data, log_time, position in zip(channel.data, channel.log_times, channel.positions):
        where = f"ride log {path}: the {topic} message at log time {log_time} ns"
        try:
            message = decode(data)
        except LogFormatError as err:
            return rows, (position, _UNDECODABLE, f"{where}: {err}")
        try:
            rows.append(read(message))
        except KeyError as err:
            return rows, (position, _FIELD_MISSING, f"{where} has no field {err.args[0]!r}")
    raise AssertionError("a message failed to read once and not again")


def _order_problems(path: str, channels: dict[str, ChannelMessages], sample_positions: np.ndarray,
                    first_cycle: int = 0) -> list[tuple]:
    """The first message out of cycle order (position, rank, text) of each per-cycle
    channel: each channel's messages must be cycles ``first_cycle`` (0 but for a stretch
    of a recovered log restarted at a checkpoint), ``first_cycle + 1``, …
    (:func:`_cycle_problem`) and each other per-cycle message follow its cycle's sample,
    in channel order."""
    problems = [problem for topic in (lf.TOPIC_SAMPLE, *_ROW_OF)
                if (problem := _cycle_problem(path, topic, channels[topic], first_cycle)) is not None]
    if problems:  # a broken cycle sequence puts every message after it out of place: name the break itself
        return problems
    for topic in _ROW_OF:
        channel = channels[topic]
        cycle = np.searchsorted(sample_positions, channel.positions) - 1  # the last sample's before each
        out_of_place = ((np.asarray(channel.sequences, dtype=np.int64) != cycle + first_cycle)
                        | (cycle != np.arange(cycle.size)))
        if out_of_place.any():
            j = int(np.argmax(out_of_place))
            problems.append((channel.positions[j], _OUT_OF_ORDER,
                             f"ride log {path}: a {topic} message of cycle {channel.sequences[j]} out of place "
                             f"(after the sample of cycle {first_cycle + cycle[j]})"))
    return problems


def _cycle_problem(path: str, topic: str, channel: ChannelMessages, first_cycle: int = 0) -> tuple | None:
    """The first break (position, rank, text) in the cycle numbers ``first_cycle``,
    ``first_cycle + 1``, … of a per-cycle channel's messages (their MCAP sequence
    numbers), named as what it is: a duplicated message (or a second, different one for a
    cycle), two messages out of order, or cycles the recorder dropped; None when there is
    none."""
    sequences = channel.sequences
    if sequences == list(range(first_cycle, first_cycle + len(sequences))):
        return None
    k = next(k for k, sequence in enumerate(sequences, start=first_cycle) if sequence != k)
    cycle, times, at = sequences[k - first_cycle], channel.log_times, k - first_cycle
    where = f"ride log {path}: the {topic} message of cycle {cycle} at log time {times[at]} ns"
    if cycle < k:
        j = sequences.index(cycle)
        what = "a duplicated message" if channel.data[j] == channel.data[at] else "a second, different message"
        text = f"{where} comes again after cycle {k - 1} ({what}; the first at log time {times[j]} ns)"
    elif k in sequences[at + 1:]:
        j = sequences.index(k, at + 1)
        text = f"{where} comes before the one of cycle {k} at log time {times[j]} ns (messages out of order)"
    else:
        text = (f"ride log {path} lacks {topic} messages of cycles {k}–{cycle - 1} (the recorder dropped them): "
                "an exact rerun needs every cycle")
    return channel.positions[at], _OUT_OF_ORDER, text


@contextmanager
def _collector_paused():
    """The cyclic garbage collector off, and back on after: building a long log's
    millions of acyclic messages and rows, or replaying its cycles next to them, it would
    traverse them again and again (40 % of the load time, 5 % of a replay's)."""
    enabled = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if enabled:
            gc.enable()


def data_ends(ride: LoggedRide) -> dict | None:
    """Where the data of a recovered ``ride`` ends — the stretch :func:`load_ride` loads
    (its first, or the first from a checkpoint when the log's start is lost) and
    :mod:`replay.offline.identify` and :mod:`replay.offline.tune` use — in ride time (since
    cycle 0, :attr:`LoggedRide.origin_ns`, the time they work in) [s]: ``data_starts_s``
    (the ride's first cycle: 0, or its checkpoint's), ``data_ends_s`` (the last cycle plus
    one period), ``gaps`` ([start_s or None for the start of the log, end_s or None for
    its end] each), ``later_stretches`` (the other readable stretches, not used) and a
    ``text`` saying so.  A log that stops early without being recovered
    (``truncated_at``) ends where it stops; None for a complete log without gaps."""
    t0 = ride.origin_ns
    start_s = (ride.samples[0].t_ns - t0) / 1e9
    end_s = (ride.samples[-1].t_ns - t0) / 1e9 + 1.0 / ride.config.rate_hz
    if not ride.gaps:
        t = ride.truncated_at
        if t is None:
            return None
        stop = None if t.log_time_ns is None else (t.log_time_ns - t.offset_ns - t0) / 1e9
        return {"data_starts_s": start_s, "data_ends_s": end_s, "gaps": [[stop, None]], "later_stretches": None,
                "text": f"data ends at {end_s:.3f} s (the log stops being readable there, at byte {t.offset}: "
                        f"{t.reason}; `htv log recover` keeps every intact chunk after it)"}
    gaps = [[None if g.before_sample_ns is None else (g.before_sample_ns - t0) / 1e9,
             None if g.after_sample_ns is None else (g.after_sample_ns - t0) / 1e9] for g in ride.gaps]
    later = len(ride.stretches) - 1
    spans = ", ".join(f"{'the start' if a is None else f'{a:.3f} s'}-{'the end' if b is None else f'{b:.3f} s'}"
                      for a, b in gaps)
    unused = f"; {later} other readable stretch{'es' if later != 1 else ''} not used" if later else ""
    starts = "" if not ride.first_cycle else \
        f"data starts at {start_s:.3f} s (cycle {ride.first_cycle}, its first checkpoint after the lost start), "
    return {"data_starts_s": start_s, "data_ends_s": end_s, "gaps": gaps, "later_stretches": later,
            "text": f"{starts}data ends at {end_s:.3f} s (recovered log; gap{'s' if len(gaps) != 1 else ''} "
                    f"{spans}{unused})"}


def _stretches(samples: ChannelMessages, gaps: tuple[Gap, ...], offset_ns: int,
               checkpoints: dict[int, dict]) -> tuple[Stretch, ...]:
    """The readable stretches of a recovered log with ``gaps`` from its sample channel
    ``samples`` (MCAP sequence = cycle); ``offset_ns`` is log time − sample time [ns];
    each later one with its first of the cycles of ``checkpoints``, or why it has none.
    A gap's log times are those of the last message read before it and the first after,
    and a cycle's messages share its log time (docs/log-format.md), so the cycles wholly
    read are those strictly between one gap's last time and the next one's first."""
    bounds = [None, *(t for g in gaps for t in (g.before_log_ns, g.after_log_ns)), None]
    times = np.asarray(samples.log_times, dtype=np.int64)
    stretches = []
    for number, (start, end) in enumerate(zip(bounds[::2], bounds[1::2])):
        if number and start is None:  # a gap with nothing read after it ends the log
            break
        if number < len(gaps) and end is None:  # a gap with nothing read before it starts the log
            continue
        inside = np.ones(times.size, dtype=bool)
        if start is not None:
            inside &= times > start
        if end is not None:
            inside &= times < end
        index = np.flatnonzero(inside)
        if index.size:
            first, last = int(index[0]), int(index[-1])
            cycle = samples.sequences[first]
            checkpoint = None if cycle == 0 else \
                min((k for k in checkpoints if cycle <= k < cycle + index.size), default=None)
            stretches.append(Stretch(cycle, index.size, samples.log_times[first] - offset_ns,
                                     samples.log_times[last] - offset_ns, checkpoint,
                                     NO_CHECKPOINT if cycle and checkpoint is None else None))
    return tuple(stretches)


def _before(channel: ChannelMessages, log_time_ns: int | None) -> ChannelMessages:
    """The messages of ``channel`` up to the first with a log time at or after
    ``log_time_ns`` [ns] (none for None)."""
    times = channel.log_times
    n = 0 if log_time_ns is None else next((i for i, t in enumerate(times) if t >= log_time_ns), len(times))
    return ChannelMessages(*(column[:n] for column in channel))


def _between(channel: ChannelMessages, first_ns: int, last_ns: int) -> ChannelMessages:
    """The messages of ``channel`` with log times from ``first_ns`` to ``last_ns`` [ns], both included."""
    times = np.asarray(channel.log_times, dtype=np.int64)
    index = np.flatnonzero((times >= first_ns) & (times <= last_ns)).tolist()
    return ChannelMessages(*([column[i] for i in index] for column in channel))


def _checkpoints(path: str, channel: ChannelMessages | None) -> dict[int, dict]:
    """{cycle (the MCAP sequence): message} of the /htv/checkpoint channel (empty for a
    log without one)."""
    if channel is None:
        return {}
    try:
        return dict(zip(channel.sequences, lf.decode_messages(channel.data)))
    except LogFormatError as err:
        raise LogFormatError(f"ride log {path}: a {lf.TOPIC_CHECKPOINT} message: {err}") from None


def _restart_state(ride: LoggedRide, message: dict, config=None, devices=None) -> tuple:
    """The (PipelineState, LoopState) of the checkpoint ``message`` at ``ride``'s first
    cycle, in the classes of this code's pipeline for the ride's configuration (or
    ``config`` / ``devices``); raises CheckpointMismatch naming what does not fit."""
    template = ride_pipeline(ride.config if config is None else config, ride.excitation,
                             ride.devices if devices is None else devices).initial_state(ride.samples[0])
    loop = message.get("loop")
    if not isinstance(loop, dict) or set(loop) != set(cp.LoopState._fields):
        raise cp.CheckpointMismatch(f"the checkpoint's loop fields are not {', '.join(cp.LoopState._fields)}")
    return cp.rebuild(template, message.get("state")), cp.LoopState(**loop)


def _load(ride: LoggedRide, channels: dict[str, ChannelMessages], checkpoints: dict[int, dict],
          first_cycle: int = 0) -> LoggedRide:
    """``ride`` (path, configuration, devices, excitation and truncation set) filled from
    ``channels``, whose per-cycle messages are cycles ``first_cycle``, ``first_cycle +
    1``, …: the whole log, its first stretch, or a later stretch from its checkpoint at
    ``first_cycle`` (``ride.start`` then, from ``checkpoints``; CheckpointMismatch for
    one that does not fit this code)."""
    path = ride.path
    rows, problems = {}, []
    for topic in _TOPICS:
        rows[topic], problem = _rows(path, topic, channels[topic])
        problems += [problem] if problem else []
    sample_positions = np.asarray(channels[lf.TOPIC_SAMPLE].positions, dtype=np.int64)
    problems += _order_problems(path, channels, sample_positions, first_cycle)
    if problems:
        raise LogFormatError(min(problems)[2])
    cycles = len(rows[lf.TOPIC_SAMPLE])
    complete = min([cycles] + [len(rows[topic]) for topic in _ROW_OF])
    if ride.truncated_at is None and complete < cycles:
        lacking = next(topic for topic in _ROW_OF if len(rows[topic]) == complete)
        raise LogFormatError(f"ride log {path}: cycle {first_cycle + complete} has no {lacking} message")
    if ride.truncated_at is not None:
        # the last cycle's supervisor messages and events may lie beyond the break: leave it out
        complete = max(complete - 1, 0)
    def by_cycle(topic: str) -> list[tuple[int, tuple]]:
        """(cycle, row) of the complete cycles' messages: each belongs to the last sample before it."""
        cycles = np.searchsorted(sample_positions, channels[topic].positions) - 1
        return [(int(k), row) for k, row in zip(cycles, rows[topic]) if row is not None and 0 <= k < complete]

    ride.supervisor = dict(by_cycle(lf.TOPIC_SUPERVISOR))
    for k, event in by_cycle(lf.TOPIC_EVENTS):
        ride.events.setdefault(k, []).append(event)
    if complete == 0:
        where = f" ({ride.truncated_at})" if ride.truncated_at else ""
        raise LogFormatError(f"ride log {path} holds no complete cycle to replay{where}")
    *fields, missed, wheel_left, wheel_right, late, stop, intact = zip(*rows[lf.TOPIC_SAMPLE][:complete])
    ride.samples, ride.samples_missed = list(map(Sample, *fields, wheel_left, wheel_right)), list(missed)
    ride.late_logged = late[0] is not None
    ride.late_periods = list(late) if ride.late_logged else [0] * complete
    ride.stop_requests, ride.intact = list(stop), list(intact)
    ride.arrival_ns = list(rows[lf.TOPIC_TIMING][:complete])
    ride.values = dict(zip(FIELDS, (column for topic in (lf.TOPIC_COMMAND, lf.TOPIC_ESTIMATE, lf.TOPIC_REGULATOR,
                                                         lf.TOPIC_MEASUREMENTS)
                                    for column in zip(*rows[topic][:complete]))))
    for name in OPTIONAL_FIELDS:
        if ride.values[name][0] is None:  # recorded before the field
            del ride.values[name]
    ride.first_cycle = first_cycle
    ride.checkpoints = {k - first_cycle: message for k, message in checkpoints.items()
                        if first_cycle <= k < first_cycle + complete}
    if first_cycle:
        ride.start = _restart_state(ride, ride.checkpoints[0])
    return ride


@_collector_paused()
def load_ride(log: RideLog) -> LoggedRide:
    """The replay inputs and logged outputs of ``log``, in one pass (see the module
    docstring): the channels are read whole and decoded channel by channel; of a
    recovered log, every later stretch with a checkpoint too (``restarts``).  Raises
    :class:`~htv_ctrl.errors.LogFormatError` (one line, on the first message at fault in
    file order) for a log without a complete cycle, with missing fields or messages, or
    whose cycles are not consecutive, or of an older format than this htv replays."""
    path = str(log.path)
    if log.format_version < lf.FORMAT_VERSION:
        raise LogFormatError(f"ride log {path} has log format version {log.format_version}: a replay needs version "
                             f"{lf.FORMAT_VERSION} (docs/log-format.md); record the ride again")
    try:
        config, devices = log.controller_config(), log.device_set()
    except ConfigError as err:
        raise LogFormatError(f"ride log {path}: its stored configuration is invalid: {err}") from None

    def new_ride() -> LoggedRide:
        return LoggedRide(path, config, devices, truncated_at=log.truncated_at, excitation=excitation)

    excitation = _excitation(log)
    channels = log.read_channels(_TOPICS + ((lf.TOPIC_CHECKPOINT,) if lf.TOPIC_CHECKPOINT in log.channels else ()))
    checkpoints = _checkpoints(path, channels.pop(lf.TOPIC_CHECKPOINT, None))
    gaps = tuple(recovery_gaps(log))
    if not gaps:
        return _load(new_ride(), channels, checkpoints)
    # a recovered log: the ride is its first stretch, the messages before the first gap, or,
    # when the start of the log is lost, the first stretch restartable at its checkpoint
    stretches = list(_stretches(channels[lf.TOPIC_SAMPLE], gaps, log.log_time_offset_ns, checkpoints))
    ride = None
    if stretches and stretches[0].first_cycle == 0:
        ride = _load(new_ride(), {topic: _before(channel, gaps[0].before_log_ns)
                                  for topic, channel in channels.items()}, checkpoints)
    for number, stretch in enumerate(stretches):
        if stretch.checkpoint is None:
            continue
        try:
            first_ns = checkpoints[stretch.checkpoint]["t_ns"] + log.log_time_offset_ns
            window = {topic: _between(channel, first_ns, stretch.end_ns + log.log_time_offset_ns)
                      for topic, channel in channels.items()}
            restart = _load(new_ride(), window, checkpoints, stretch.checkpoint)
        except (cp.CheckpointMismatch, KeyError, TypeError) as err:
            stretches[number] = replace(stretch, why_not=f"its checkpoint at cycle {stretch.checkpoint} does not fit "
                                                         f"this code's pipeline state: {err}")
            continue
        except LogFormatError as err:  # the stretch's own messages: not rerunnable from there
            stretches[number] = replace(stretch, why_not=f"from its checkpoint at cycle {stretch.checkpoint}: {err}")
            continue
        if ride is None:
            ride = restart
        else:
            ride.restarts[stretch.first_cycle] = restart
    if ride is None:
        why = next((s.why_not for s in stretches if s.checkpoint is not None), None)
        raise LogFormatError(f"ride log {path}: its first gap ({gaps[0]}) leaves no readable stretch from cycle 0, "
                             "where a replay starts, and "
                             + (f"no later stretch restarts at its checkpoint (the first: {why})" if why else
                                f"no later stretch holds a checkpoint ({lf.TOPIC_CHECKPOINT}; a log recorded "
                                f"before them has none): after a gap {NO_RESTART_STATE}"))
    ride.gaps, ride.stretches = gaps, tuple(stretches)
    return ride


# -- rerunning ----------------------------------------------------------------------------
_new_tuple = tuple.__new__


def _logged_motion_setter(state):
    """A function ``(state, accel, torque) -> state`` for PipelineStates of the types of
    ``state``: the state with the logged run's models of the vehicle's own motion carried
    from the previous cycle: the commanded axle acceleration ``accel`` [m/s²] that
    compensates the tilt sensor and the torque ``torque`` [N·m] the tilt observer
    predicts with (``/htv/estimate``'s ``accel_compensation``, ``observer_torque``).  The
    three NamedTuples are rebuilt by field position (``tuple.__new__``): the values
    ``_replace`` gives, at a third of its cost, on every cycle of an open-loop replay."""
    state_type, ctrl_type = type(state), type(state.controller)
    observer_type = type(state.controller.observer)
    at_ctrl = state_type._fields.index("controller")
    at_accel, at_observer = ctrl_type._fields.index("accel"), ctrl_type._fields.index("observer")
    at_torque = observer_type._fields.index("torque")

    def with_logged_motion(state, accel: float, torque: float):
        state = list(state)
        ctrl = list(state[at_ctrl])
        observer = list(ctrl[at_observer])
        observer[at_torque] = torque
        ctrl[at_accel], ctrl[at_observer] = accel, _new_tuple(observer_type, observer)
        state[at_ctrl] = _new_tuple(ctrl_type, ctrl)
        return _new_tuple(state_type, state)

    return with_logged_motion


@_collector_paused()
def replay(ride: LoggedRide, config=None, devices=None, show_progress: bool | None = False) -> ReplayResult:
    """Run ``ride``'s samples through a pipeline built from ``config`` (a
    ControllerConfig) and ``devices`` (a DeviceSet) — the logged ones by default — as
    the ride loop does: filters start at the first sample, ``samples_missed`` as logged,
    Step 5 after each output.  Per-cycle results in a :class:`ReplayResult`.
    ``show_progress``: draw a bar over the cycles (None: when stderr is a terminal,
    :mod:`replay.offline.progress`).

    With a configuration or devices other than the logged ones the replay is open loop:
    the vehicle moved as logged, so what the pipeline knows of that motion from its own
    commands — the tilt sensor's acceleration compensation and the tilt observer's
    torque, carried from cycle to cycle — is the logged run's.  Without this the
    compensation would subtract an acceleration the vehicle never had, and a changed
    gain would read as tilt.  The supervisor's speed estimate is not replaced: from the
    logged wheel encoders it is the logged motion already; without them (or with
    ``speed_source = "commands"``) it comes from the replayed wheel speed commands
    (34)/(35), so pushback in a what-if acts on the speed the changed controller
    commanded.

    A ride restarted at a checkpoint (``ride.start``, a stretch of a recovered log)
    starts from the logged state instead of the initial one — with another
    configuration, that state rebuilt in its pipeline's classes (ConfigError, one line,
    where they differ, e.g. another filter kind).  At every cycle of
    ``ride.checkpoints`` the state the cycle starts from is kept
    (:attr:`ReplayResult.states`), for :func:`compare`."""
    config = ride.config if config is None else config
    devices = ride.devices if devices is None else devices
    pipeline = ride_pipeline(config, ride.excitation, devices)
    open_loop = config != ride.config or devices != ride.devices
    logged_accel = ride.values["estimate.accel_compensation"]
    logged_torque = ride.values["estimate.observer_torque"]
    samples, missed, late, stops = ride.samples, ride.samples_missed, ride.late_periods, ride.stop_requests
    n = len(samples)
    rows = [None] * n
    modes, reasons, fault_flags, expected = [None] * n, [None] * n, [0] * n, [0] * n
    events: dict[int, list[Event]] = {}
    output, advance = pipeline.output, pipeline.advance
    state, loop = ride.start if ride.start is not None else (pipeline.initial_state(samples[0]), None)
    if ride.start is not None and open_loop:
        try:
            state, loop = _restart_state(ride, ride.checkpoints[0], config, devices)
        except cp.CheckpointMismatch as err:
            raise ConfigError(f"ride log {ride.path}: this replay starts at the checkpoint of cycle "
                              f"{ride.first_cycle}, whose state the changed configuration's pipeline does not "
                              f"hold: {err}") from None
    with_logged_motion = _logged_motion_setter(state)
    previous_seq = previous_seq_at_start = None if loop is None else loop.previous_seq
    states, kept = {}, ride.checkpoints
    for k in progress(range(n), n, "replay", "cycle", show_progress):
        sample = samples[k]
        if k in kept:
            states[k] = state
        expected[k] = classify(previous_seq, sample.seq).missed
        previous_seq = sample.seq
        if open_loop and k:
            state = with_logged_motion(state, logged_accel[k - 1], logged_torque[k - 1])
        out = output(state, sample, missed[k], late[k], stops[k])
        state = advance(state, out)
        c, b, d, cmd, r = out.cycle, out.bridge, out.decision, out.command, out.readings
        p, y = state.controller.pitch, state.controller.yaw
        rows[k] = (c.c_theta, c.c_delta, c.c_left, c.c_right, c.omega_left, c.omega_right, c.duty_left,
                   c.duty_right, cmd.duty_left, cmd.duty_right, b.brake, b.flags_left, b.flags_right, cmd.seq,
                   c.finite, c.theta, c.omega, c.gyro_bias, c.nis, c.delta, c.delta_dot,
                   state.controller.accel, state.controller.observer.torque, d.speed, p.kp_hat, p.kd_hat, p.k_robust, c.s_pitch,
                   p.t, y.kp_hat, y.kd_hat, y.k_robust, c.s_yaw, y.t, c.theta_ref, d.engaged, c.steering,
                   r.gyro.value, r.gyro.flags, r.tilt.value, r.tilt.flags, r.pot.value, r.pot.flags, r.battery.value,
                   r.battery.flags, r.wheel_left.value, r.wheel_left.flags, r.wheel_right.value, r.wheel_right.flags)
        modes[k] = d.mode.name
        fault_flags[k] = out.supervisor_state.faults
        if d.events:
            events[k] = [(int(e.level), e.name, e.message) for e in d.events]
            reasons[k] = d.events[-1].message
        else:
            reasons[k] = ""
    lateness = Lateness(round(1e9 / ride.config.rate_hz))  # as the ride loop measured it
    if loop is not None:
        lateness.resume(loop.best_ns, loop.last_t_ns)
    t_ns = [s.t_ns for s in samples]
    expected_late: list[int] = []
    starts = sorted({0, *kept})
    for k, until in zip(starts, [*starts[1:], n]):  # the loop's state kept at each checkpoint's cycle
        if k in kept:
            states[k] = (states[k], cp.LoopState(samples[k - 1].seq if k else previous_seq_at_start,
                                                 *lateness.carried()))
        expected_late += map(lateness.late_periods, t_ns[k:until], ride.arrival_ns[k:until])
    return ReplayResult(t_ns, dict(zip(FIELDS, zip(*rows))), modes, reasons, fault_flags,
                        events, expected, expected_late, states)


# -- comparing ----------------------------------------------------------------------------
def abs_diff(a, b) -> float | None:
    """|a − b| for numbers (0 where equal or both NaN, inf where exactly one is NaN); None
    for other values.  One value at a time, as a mismatch is tallied; whole columns at
    once: :func:`largest_abs_diff`."""
    if not (isinstance(a, (int, float)) and isinstance(b, (int, float))):
        return None
    a, b = float(a), float(b)
    if a != a or b != b:
        return 0.0 if (a != a and b != b) else math.inf
    return abs(a - b) if a != b else 0.0


def largest_abs_diff(a, b) -> float:
    """The largest :func:`abs_diff` over two equally long columns of numbers, the same
    rule taken at once in numpy; 0 for empty columns."""
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    if a.size == 0:
        return 0.0
    with np.errstate(invalid="ignore"):  # inf − inf: equal, set to 0 below
        diff = np.abs(a - b)
    nan_a, nan_b = np.isnan(a), np.isnan(b)
    diff[(a == b) | (nan_a & nan_b)] = 0.0
    diff[nan_a ^ nan_b] = math.inf
    return float(diff.max())


class _Tally:
    """Mismatch counting: per field, the first one overall (lowest cycle, then field
    order) and per field, the largest numeric difference.  Cycles are given as indexes
    into ``t_ns`` and reported from ``first_cycle`` on."""

    def __init__(self, t_ns: list[int], first_cycle: int = 0) -> None:
        self.t_ns = t_ns
        self.first_cycle = first_cycle
        self.count = 0
        self.by_field: dict[str, int] = {}
        self.first: Mismatch | None = None
        self._first_key = (0, 0)
        self.first_by_field: dict[str, Mismatch] = {}
        self.max_abs_diff = 0.0

    def add(self, index: int, name: str, logged, recomputed, order: int) -> None:
        cycle, t_ns = self.first_cycle + index, self.t_ns[index]
        self.count += 1
        self.by_field[name] = self.by_field.get(name, 0) + 1
        mismatch = None
        if name not in self.first_by_field or cycle < self.first_by_field[name].cycle:
            mismatch = Mismatch(cycle, t_ns, name, logged, recomputed)
            self.first_by_field[name] = mismatch
        diff = abs_diff(logged, recomputed)
        if diff is not None and diff > self.max_abs_diff:
            self.max_abs_diff = diff
        if self.first is None or (cycle, order) < self._first_key:
            self.first = mismatch or Mismatch(cycle, t_ns, name, logged, recomputed)
            self._first_key = (cycle, order)


def compare(ride: LoggedRide, result: ReplayResult) -> CheckReport:
    """Every recomputed value of :data:`FIELDS`, supervisor mode, mode-change record and
    event of ``result`` against the logged one in ``ride`` (``==``, NaN equal to NaN),
    the logged ``samples_missed`` against the sequence numbers and ``late_periods``
    against the timestamps and arrival times (where the log has them); the logged inputs'
    integrity (:func:`replay.offline.integrity.findings`); the :class:`CheckReport`."""
    n = ride.cycles
    if result.cycles != n:
        raise ValueError(f"the replay has {result.cycles} cycles, the log {n}")
    tally = _Tally(result.t_ns, ride.first_cycle)
    if ride.samples_missed != result.expected_missed:
        for k, (logged, recomputed) in enumerate(zip(ride.samples_missed, result.expected_missed)):
            if logged != recomputed:
                tally.add(k, "sample.samples_missed", logged, recomputed, 0)
    if ride.late_logged and ride.late_periods != result.expected_late:
        for k, (logged, recomputed) in enumerate(zip(ride.late_periods, result.expected_late)):
            if logged != recomputed:
                tally.add(k, "sample.late_periods", logged, recomputed, 0)
    for order, name in enumerate(FIELDS, start=1):
        if name not in ride.values:  # an optional field the log lacks
            continue
        logged_column, recomputed_column = ride.values[name], result.values[name]
        if logged_column == recomputed_column:  # all equal (a NaN only where it is the same object)
            continue
        for k in range(n):
            a, b = logged_column[k], recomputed_column[k]
            if not (a == b or (a != a and b != b)):
                tally.add(k, name, a, b, order)
    order = len(FIELDS) + 1
    modes = result.modes
    changes = sorted(k for k in ride.supervisor if 0 <= k < n)
    # the logged mode of every cycle: the last change's (before the first, a restart's: its checkpoint's)
    logged_modes = [None if ride.start is None else ride.start[0].supervisor.mode.name] * n
    for k, until in zip(changes, changes[1:] + [n]):
        logged_modes[k:until] = [ride.supervisor[k][0]] * (until - k)
    found = []  # (cycle, rank within the cycle, field, logged, recomputed)
    if logged_modes != modes:
        found += [(k, 0, "mode", a, b) for k, (a, b) in enumerate(zip(logged_modes, modes)) if a != b]
    for k in changes:
        if k == 0 or modes[k] != modes[k - 1]:
            _, reason, flags = ride.supervisor[k]
            if reason != result.reasons[k]:
                found.append((k, 1, "supervisor.reason", reason, result.reasons[k]))
            if flags != result.fault_flags[k]:
                found.append((k, 2, "supervisor.flags", flags, result.fault_flags[k]))
    for k, rank, name, logged, recomputed in sorted(found, key=lambda mismatch: mismatch[:2]):
        tally.add(k, name, logged, recomputed, order + rank)
    for k in sorted(set(ride.events) | set(result.events)):
        logged_events, recomputed_events = ride.events.get(k, []), result.events.get(k, [])
        if logged_events != recomputed_events:
            tally.add(k, "events", logged_events, recomputed_events, order + 3)
    for k in sorted(ride.checkpoints):
        name, logged, recomputed = _checkpoint_mismatch(ride.checkpoints[k], *result.states[k])
        if name is not None:
            tally.add(k, name, logged, recomputed, order + 4)
    found = findings(ride.samples, round(1e9 / ride.config.rate_hz), ride.late_periods, ride.stop_requests,
                     ride.intact, ride.first_cycle)
    return CheckReport(ride.path, n, tally.count, tally.by_field, tally.first_by_field, tally.max_abs_diff,
                       tally.first, ride.truncated_at, tuple(found), ride.first_cycle)


def _checkpoint_mismatch(message: dict, state, loop: cp.LoopState) -> tuple:
    """The first field (``checkpoint.state.…`` or ``checkpoint.loop.…``, in field order) in
    which the logged checkpoint ``message`` differs from the replayed ``state`` and
    ``loop`` (``==``, NaN equal to NaN), with both values; (None, None, None) when none
    does.  Only the fields both have are compared: a log recorded by code whose states
    had other fields is checked on the ones it shares with this code's."""
    for part, replayed in (("state", cp.as_dict(state)), ("loop", loop._asdict())):
        logged = message.get(part)
        logged = cp.leaves(logged) if isinstance(logged, dict) else {}
        for path, b in cp.leaves(replayed).items():
            if path in logged:
                a = logged[path]
                if not (a == b or (a != a and b != b)):
                    return f"checkpoint.{part}.{path}", a, b
    return None, None, None


def check(log: RideLog, config=None, devices=None) -> CheckReport:
    """Rerun ``log`` (with its own configuration, or ``config`` / ``devices`` instead) and
    compare every command and supervisor decision with the logged ones, bit for bit."""
    ride = load_ride(log)
    return compare(ride, replay(ride, config, devices))
