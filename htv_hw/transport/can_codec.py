"""The CAN encoding of the htv messages, read from ``htv.dbc``.

The DBC is the one source of the frame layout: identifiers, bit positions, scales and
valid ranges all come from it, and cantools packs and unpacks the bits (its decode
takes about 1.6 µs per frame on this machine, cheap enough at 1 kHz × 2 frames, so
there is no hand-written fast path).  This module adds what a DBC cannot say:

- the mapping between DBC signals and :class:`~htv_hw.hal.Sample`,
  :class:`~htv_hw.hal.PwmCommand`, :class:`~htv_hw.transport.messages.Heartbeat` and
  :class:`~htv_hw.transport.messages.ArmRequest`;
- range checks against the DBC's [min|max] on encode and on decode (cantools only
  checks on encode), so an out-of-range value is rejected, never turned into a
  valid-looking one;
- :class:`CanSampleAssembler`, which pairs the two halves of a sample (SAMPLE_ADC and
  SAMPLE_TIME, linked by their common sequence number) and counts loss;
- :func:`bus_load`, the share of the bus one control cycle occupies.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import can
import cantools

from htv_ctrl.errors import ConfigError, TransportError
from htv_hw.hal import LinkStats, PwmCommand, Sample, Status
from htv_hw.sequence import SequenceTracker
from htv_hw.transport.messages import ArmRequest, Heartbeat, HostMessage

#: The DBC shipped in the package.
DBC_PATH = Path(__file__).with_name("htv.dbc")

#: The vehicle's CAN database, loaded once at import.
DATABASE = cantools.database.load_file(DBC_PATH)

_ARM = DATABASE.get_message_by_name("ARM")
_COMMAND = DATABASE.get_message_by_name("COMMAND")
_HEARTBEAT = DATABASE.get_message_by_name("HEARTBEAT")
_SAMPLE_ADC = DATABASE.get_message_by_name("SAMPLE_ADC")
_SAMPLE_TIME = DATABASE.get_message_by_name("SAMPLE_TIME")
_SAMPLE_WHEELS = DATABASE.get_message_by_name("SAMPLE_WHEELS")

ARM_ID = _ARM.frame_id
COMMAND_ID = _COMMAND.frame_id
HEARTBEAT_ID = _HEARTBEAT.frame_id
SAMPLE_ADC_ID = _SAMPLE_ADC.frame_id
SAMPLE_TIME_ID = _SAMPLE_TIME.frame_id
SAMPLE_WHEELS_ID = _SAMPLE_WHEELS.frame_id
#: Identifiers of the frames the microcontroller sends (up); SAMPLE_WHEELS only with encoders.
SAMPLE_IDS = (SAMPLE_WHEELS_ID, SAMPLE_ADC_ID, SAMPLE_TIME_ID)

#: SAMPLE_TIME's 5-bit Status signal carries Status 0x01-0x10; FALLBACK and
#: FALLBACK_DONE travel in their own one-bit signals (bits 62, 63: reserved before them)
_FALLBACK, _FALLBACK_DONE = int(Status.FALLBACK), int(Status.FALLBACK_DONE)
_NS_PER_US = 1000


class CanFrameError(TransportError):
    """A CAN frame on one of the htv identifiers could not be decoded or encoded."""


def one_line(err: BaseException) -> str:
    """The message of a library exception (cantools, python-can, OS) on one line, for
    the one-line htv errors built from it."""
    return " ".join(str(err).split()) or type(err).__name__


#: frame id → ((signal name, minimum, maximum), ...): the DBC's physical ranges.
_LIMITS = {m.frame_id: tuple((s.name, s.minimum, s.maximum) for s in m.signals)
           for m in DATABASE.messages}


def _check_ranges(message, values: dict) -> None:
    """Raise :class:`CanFrameError` naming the first signal outside its DBC range
    (NaN is outside every range)."""
    for name, minimum, maximum in _LIMITS[message.frame_id]:
        value = values[name]
        if not minimum <= value <= maximum:
            raise CanFrameError(f"{message.name}.{name} = {value!r} outside "
                                f"[{minimum:g}, {maximum:g}]")


def _frame(message, values: dict) -> can.Message:
    _check_ranges(message, values)
    try:
        data = message.encode(values, strict=False)
    except (cantools.database.EncodeError, ValueError, KeyError, TypeError) as err:
        raise CanFrameError(f"cannot encode {message.name}: {one_line(err)}") from None
    return can.Message(arbitration_id=message.frame_id, is_extended_id=False, data=data)


def _decode(message, frame: can.Message) -> dict:
    """Signals of ``frame`` as ``message`` (scaled, range-checked)."""
    if frame.is_remote_frame:
        raise CanFrameError(f"{message.name}: remote frame carries no data")
    try:
        values = message.decode_simple(frame.data, decode_choices=False, scaling=True,
                                       allow_truncated=False, allow_excess=False)
    except (cantools.database.DecodeError, ValueError) as err:
        raise CanFrameError(f"{message.name}: {one_line(err)}") from None
    _check_ranges(message, values)
    return values


def encode(message: Sample | HostMessage) -> list[can.Message]:
    """The CAN frames carrying ``message``: two for a :class:`Sample` (SAMPLE_ADC then
    SAMPLE_TIME), three with its wheel encoder counters (SAMPLE_WHEELS first: a vehicle
    with encoders; ``wheel_left``/``wheel_right`` -1 = not measured sends none), one for
    each host message.

    Duties are quantised to the DBC's 0.01 % step; ``Sample.t_ns`` must be a whole
    number of microseconds (the wire carries µs); ``Sample.battery`` -1 (absent) is
    sent as BatteryAbsent = 1 with Battery = 0.  Anything that does not fit
    raises :class:`CanFrameError`; nothing is clamped.
    """
    if isinstance(message, Sample):
        t_us, sub_us = divmod(message.t_ns, _NS_PER_US)
        if sub_us:
            raise CanFrameError(f"Sample.t_ns = {message.t_ns} is not a whole number of "
                                "microseconds (SAMPLE_TIME carries µs)")
        absent = message.battery == -1
        wheels = [] if message.wheel_left == -1 and message.wheel_right == -1 else [
            _frame(_SAMPLE_WHEELS, {"Seq": message.seq, "WheelLeft": message.wheel_left,
                                    "WheelRight": message.wheel_right})]
        return wheels + [
            _frame(_SAMPLE_ADC, {"Seq": message.seq, "Gyro": message.gyro,
                                 "Tilt": message.tilt, "Pot": message.pot,
                                 "Battery": 0 if absent else message.battery}),
            _frame(_SAMPLE_TIME, {"Seq": message.seq, "TimestampUs": t_us,
                                  "Status": message.status & ~(_FALLBACK | _FALLBACK_DONE),
                                  "BatteryAbsent": int(absent),
                                  "Fallback": int(bool(message.status & _FALLBACK)),
                                  "FallbackDone": int(bool(message.status & _FALLBACK_DONE))}),
        ]
    if isinstance(message, PwmCommand):
        return [_frame(_COMMAND, {"Seq": message.seq, "DutyLeft": message.duty_left,
                                  "DutyRight": message.duty_right,
                                  "Brake": int(message.brake)})]
    if isinstance(message, Heartbeat):
        return [_frame(_HEARTBEAT, {"Seq": message.seq})]
    if isinstance(message, ArmRequest):
        return [_frame(_ARM, {"Seq": message.seq, "Armed": int(message.armed)})]
    raise TypeError(f"no CAN encoding for {type(message).__name__}")


def decode_host_message(frame: can.Message) -> HostMessage | None:
    """The host message in ``frame``, or None when the frame is not one of the host's
    identifiers (other traffic on the bus).  Raises :class:`CanFrameError` for a frame
    on a host identifier that is malformed or out of range (e.g. |duty| > 100 %)."""
    if frame.is_extended_id or frame.is_error_frame:
        return None
    frame_id = frame.arbitration_id
    if frame_id == COMMAND_ID:
        v = _decode(_COMMAND, frame)
        return PwmCommand(v["Seq"], v["DutyLeft"], v["DutyRight"], bool(v["Brake"]))
    if frame_id == HEARTBEAT_ID:
        return Heartbeat(_decode(_HEARTBEAT, frame)["Seq"])
    if frame_id == ARM_ID:
        v = _decode(_ARM, frame)
        return ArmRequest(v["Seq"], bool(v["Armed"]))
    return None


@dataclass(frozen=True, slots=True)
class _Half:
    """One decoded sample frame waiting for its partner."""

    frame_id: int
    seq: int
    values: dict
    data: bytes


class CanSampleAssembler:
    """Pairs SAMPLE_ADC and SAMPLE_TIME frames into :class:`Sample` values, in order.

    The two halves of a sample are sent back to back and share ``Seq``; either may
    come first.  A vehicle with wheel encoders sends a SAMPLE_WHEELS frame of the same
    ``Seq`` before them (its lower identifier wins arbitration): it is held until its
    sample completes and gives its ``wheel_left``/``wheel_right`` (-1 without one).
    Counts into ``stats`` (a :class:`~htv_hw.hal.LinkStats`):

    - ``frames_ok``: sample frames used in a delivered sample (two per sample, three
      with SAMPLE_WHEELS);
    - ``frames_bad``: sample frames discarded — undecodable (wrong length, remote),
      a signal outside its DBC range, an orphan half (its partner never followed),
      or a repeated half with different data, or a SAMPLE_WHEELS whose sample does
      not follow it;
    - ``frames_lost``, ``duplicates``, ``late``, ``restarts``: the delivered samples'
      sequence numbers by the rule of :mod:`htv_hw.sequence` (a restarted counter is a
      restart, not ~65 000 lost samples).  Every assembled sample is delivered, a
      repeated or late one too: dropping it is the receiver's call (the ride loop's),
      by the same rule.

    Frames on other identifiers are ignored and not counted.  A half waiting for its
    partner is not yet counted, so after :meth:`feed` returns,
    ``frames_ok + frames_bad + pending`` equals the sample frames fed.
    """

    def __init__(self, stats: LinkStats | None = None) -> None:
        self.stats = stats if stats is not None else LinkStats()
        self._pending: _Half | None = None
        self._wheels: _Half | None = None    # a SAMPLE_WHEELS waiting for its sample
        self._sequence = SequenceTracker(self.stats)

    @property
    def pending(self) -> int:
        """Number of sample frames (0 to 2) held while waiting for the rest of their sample."""
        return (self._pending is not None) + (self._wheels is not None)

    def feed(self, frame: can.Message) -> Sample | None:
        """Take one received frame; return the sample it completes, if any."""
        frame_id = frame.arbitration_id
        if frame.is_extended_id or frame.is_error_frame or frame_id not in SAMPLE_IDS:
            return None
        stats = self.stats
        message = (_SAMPLE_ADC if frame_id == SAMPLE_ADC_ID else
                   _SAMPLE_TIME if frame_id == SAMPLE_TIME_ID else _SAMPLE_WHEELS)
        try:
            values = _decode(message, frame)
        except CanFrameError:
            stats.frames_bad += 1
            return None
        half = _Half(frame_id, values["Seq"], values, bytes(frame.data))
        if frame_id == SAMPLE_WHEELS_ID:
            if self._wheels is not None:     # the earlier one's sample never came
                stats.frames_bad += 1
            self._wheels = half
            return None
        pending = self._pending
        if pending is None:
            self._pending = half
            return None
        if pending.seq != half.seq:          # the pending half's partner never came
            stats.frames_bad += 1
            self._pending = half
            return None
        if pending.frame_id == half.frame_id:
            if pending.data == half.data:    # a repeated frame: keep one
                stats.frames_bad += 1
            else:                            # two different halves claim one seq
                stats.frames_bad += 2
                self._pending = None
            return None
        self._pending = None
        if pending.frame_id == SAMPLE_ADC_ID:
            return self._deliver(pending.values, half.values)
        return self._deliver(half.values, pending.values)

    def _deliver(self, adc: dict, time_: dict) -> Sample:
        seq = adc["Seq"]
        self._sequence.step(seq)
        self.stats.frames_ok += 2
        wheels, self._wheels = self._wheels, None
        left = right = -1
        if wheels is not None and wheels.seq == seq:
            self.stats.frames_ok += 1
            left, right = wheels.values["WheelLeft"], wheels.values["WheelRight"]
        elif wheels is not None:             # counters of another sample
            self.stats.frames_bad += 1
        return Sample(t_ns=time_["TimestampUs"] * _NS_PER_US, seq=seq, gyro=adc["Gyro"],
                      tilt=adc["Tilt"], pot=adc["Pot"],
                      battery=-1 if time_["BatteryAbsent"] else adc["Battery"],
                      status=time_["Status"] | _FALLBACK * time_["Fallback"]
                      | _FALLBACK_DONE * time_["FallbackDone"], wheel_left=left, wheel_right=right)


def frame_bits(data_bytes: int, worst_case: bool = True) -> int:
    """Bit times one classic CAN base frame (11-bit ID) occupies on the bus, including
    the 3-bit interframe space: 47 + 8·n, plus with ``worst_case`` the most stuff bits
    ⌊(34 + 8·n − 1)/4⌋ (Davis, Burns, Bril, Lukkien, "Controller Area Network (CAN)
    schedulability analysis: refuted, revisited and revised", Real-Time Systems 35,
    2007, eq. for C_m with g = 34)."""
    bits = 47 + 8 * data_bytes
    if worst_case:
        bits += (34 + 8 * data_bytes - 1) // 4
    return bits


def bus_load(rate_hz: float, bitrate: float, worst_case: bool = True) -> float:
    """Fraction of a ``bitrate`` [bit/s] bus taken by one control cycle per sample
    period at ``rate_hz`` [Hz]: SAMPLE_WHEELS + SAMPLE_ADC + SAMPLE_TIME up (a vehicle with
    encoders; the most it sends) and one COMMAND down."""
    if not (math.isfinite(rate_hz) and rate_hz > 0 and math.isfinite(bitrate)
            and bitrate > 0):
        raise ConfigError(f"CAN rate {rate_hz!r} Hz and bitrate {bitrate!r} bit/s must be "
                          "finite and > 0")
    cycle_bits = sum(frame_bits(m.length, worst_case)
                     for m in (_SAMPLE_WHEELS, _SAMPLE_ADC, _SAMPLE_TIME, _COMMAND))
    return rate_hz * cycle_bits / bitrate
