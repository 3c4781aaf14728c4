"""The serial framing: binary frames between the host and the vehicle's microcontroller.

One frame, little-endian throughout (the full byte-by-byte specification, with an
example frame, is ``docs/protocol.md``, part "Serial framing")::

    offset  size  field
    0       2     sync bytes 0xA5 0x5A
    2       1     payload length [bytes]; must equal the payload size of the type
    3       1     message type (:class:`MessageType`)
    4       2     sequence number, uint16 (wraps); the message's ``seq``
    6       len   payload
    6+len   2     CRC-16/CCITT-FALSE of bytes 2 .. 5+len (length, type, seq, payload)

Up (microcontroller → host): SAMPLE, or SAMPLE_WHEELS from a device with wheel
encoders (the same payload followed by the two encoder counters; a host that does not
know it counts its frames bad, a host that does reads both, and a device without
encoders keeps sending SAMPLE).  Down (host → microcontroller): COMMAND,
HEARTBEAT, ARM.  The encoders turn one message into one frame and raise
:class:`EncodeError` for a message the frame cannot carry exactly; the
:class:`StreamDecoder` turns a byte stream, in chunks of any size, back into messages.
"""

from __future__ import annotations

import enum
import struct
from binascii import crc_hqx
from collections.abc import Iterable
from typing import Callable

from htv_ctrl.errors import TransportError
from htv_hw.hal import STATUS_MASK, LinkStats, PwmCommand, Sample
from htv_hw.sequence import SequenceTracker
from htv_hw.transport.messages import ArmRequest, Heartbeat

SYNC0 = 0xA5
SYNC1 = 0x5A
SYNC = bytes((SYNC0, SYNC1))
#: Bytes of a frame besides its payload: sync (2), length, type, seq (2), CRC (2).
FRAME_OVERHEAD = 8
#: Initial value of the CRC register (CRC-16/CCITT-FALSE: poly 0x1021, no reflection,
#: no final XOR; ``binascii.crc_hqx(b"123456789", 0xFFFF) == 0x29B1``).
CRC_INIT = 0xFFFF

#: Full-scale duty on the wire: ±10000 counts = ±100 % (1 count = 0.01 %).
DUTY_FULL_SCALE = 10000
#: ``Sample.battery`` value meaning "this vehicle does not measure the battery".
BATTERY_ABSENT = -1
#: ``Sample.wheel_left``/``wheel_right`` value meaning "this vehicle has no wheel encoders"
WHEELS_ABSENT = -1
_NS_PER_US = 1000


class MessageType(enum.IntEnum):
    """The message-type byte.  No code equals any payload length, so a frame whose
    length byte was dropped can never pass the length check."""

    SAMPLE = 0x53     # 'S', up
    SAMPLE_WHEELS = 0x57  # 'W', up: SAMPLE + the wheel encoder counters
    COMMAND = 0x43    # 'C', down
    HEARTBEAT = 0x48  # 'H', down
    ARM = 0x41        # 'A', down


class EncodeError(TransportError, ValueError):
    """A message holds a value its serial frame cannot carry exactly."""


_HEADER_FORMAT = "<BBH"  # length, type, seq: the CRC-covered header after the sync bytes
_PAYLOAD_FORMAT = {
    MessageType.SAMPLE: "<QHHHhB",   # t [µs], gyro, tilt, pot, battery [counts], status
    MessageType.SAMPLE_WHEELS: "<QHHHhBHH",   # SAMPLE's, then wheel_left, wheel_right [counts]
    MessageType.COMMAND: "<hhB",     # duty left, duty right [0.01 %], flags (bit 0 brake)
    MessageType.HEARTBEAT: "<",      # no payload
    MessageType.ARM: "<B",           # flags (bit 0 armed)
}
_PAYLOAD = {t: struct.Struct(f) for t, f in _PAYLOAD_FORMAT.items()}
_BODY = {t: struct.Struct(_HEADER_FORMAT + f[1:]) for t, f in _PAYLOAD_FORMAT.items()}
_CRC = struct.Struct("<H")

#: Payload size [bytes] of each message type: the only length byte accepted for it.
PAYLOAD_SIZE: dict[MessageType, int] = {t: s.size for t, s in _PAYLOAD.items()}
#: Whole frame size [bytes] of each message type.
FRAME_SIZE: dict[MessageType, int] = {t: FRAME_OVERHEAD + s for t, s in PAYLOAD_SIZE.items()}
#: The types the host receives, and the types the microcontroller receives.
UPLINK = frozenset({MessageType.SAMPLE, MessageType.SAMPLE_WHEELS})
DOWNLINK = frozenset({MessageType.COMMAND, MessageType.HEARTBEAT, MessageType.ARM})
ALL_TYPES = UPLINK | DOWNLINK

#: The message attribute behind each body field after the length and type bytes.
_FIELD_ATTRS = {
    MessageType.SAMPLE: ("seq", "t_ns", "gyro", "tilt", "pot", "battery", "status"),
    MessageType.SAMPLE_WHEELS: ("seq", "t_ns", "gyro", "tilt", "pot", "battery", "status", "wheel_left",
                                "wheel_right"),
    MessageType.COMMAND: ("seq", "duty_left", "duty_right", "brake"),
    MessageType.HEARTBEAT: ("seq",),
    MessageType.ARM: ("seq", "armed"),
}


def _frame(msg_type: MessageType, msg: object, *fields) -> bytes:
    """Sync + body + CRC for one message; ``fields`` are the body's values after the
    length and type bytes.  The integer ranges of the fields are struct's to check."""
    try:
        body = _BODY[msg_type].pack(PAYLOAD_SIZE[msg_type], msg_type, *fields)
    except struct.error as err:
        raise _field_error(msg_type, msg, fields, err) from None
    return SYNC + body + _CRC.pack(crc_hqx(body, CRC_INIT))


def _field_error(msg_type: MessageType, msg: object, fields: tuple,
                 err: struct.error) -> EncodeError:
    """The error naming the first field that does not fit its integer type."""
    codes = _BODY[msg_type].format[3:]  # after "<", length "B", type "B"
    for attr, code, value in zip(_FIELD_ATTRS[msg_type], codes, fields):
        bits = 8 * struct.calcsize(code)
        signed = code.islower()
        lo, hi = (-(1 << bits - 1), (1 << bits - 1) - 1) if signed else (0, (1 << bits) - 1)
        if isinstance(value, int) and not lo <= value <= hi:
            return EncodeError(f"cannot encode {type(msg).__name__}.{attr}={getattr(msg, attr)!r} "
                               f"({msg_type.name} frame): does not fit its {bits}-bit "
                               f"{'signed' if signed else 'unsigned'} field")
    return EncodeError(f"cannot encode {msg!r} ({msg_type.name} frame): {err}")


def encode_sample(sample: Sample) -> bytes:
    """One SAMPLE frame (25 bytes), or SAMPLE_WHEELS (29 bytes) when the sample carries
    wheel encoder counters.  The wire carries the timestamp in whole
    microseconds, so ``sample.t_ns`` [ns] must be a non-negative multiple of 1000; counts
    must fit their fields (gyro/tilt/pot uint16, battery -1 or 0..32767, the encoder
    counters both -1 or both uint16) and only defined status bits may be set.  Raises
    :class:`EncodeError` otherwise (never rounds or clamps)."""
    t_us, rem_ns = divmod(sample.t_ns, _NS_PER_US)
    if rem_ns:
        raise EncodeError(f"cannot encode Sample.t_ns={sample.t_ns!r} (SAMPLE frame): "
                          "not a whole number of microseconds")
    if sample.battery < BATTERY_ABSENT:
        raise EncodeError(f"cannot encode Sample.battery={sample.battery!r} (SAMPLE frame): "
                          f"below {BATTERY_ABSENT} (= not measured)")
    if sample.status & ~STATUS_MASK:
        raise EncodeError(f"cannot encode Sample.status={sample.status!r} (SAMPLE frame): "
                          f"bits outside the defined mask {STATUS_MASK:#04x}")
    wheels = (sample.wheel_left, sample.wheel_right)
    if wheels == (WHEELS_ABSENT, WHEELS_ABSENT):
        return _frame(MessageType.SAMPLE, sample, sample.seq, t_us, sample.gyro, sample.tilt,
                      sample.pot, sample.battery, sample.status)
    if WHEELS_ABSENT in wheels:
        raise EncodeError(f"cannot encode Sample.wheel_left={wheels[0]!r}, wheel_right={wheels[1]!r} "
                          "(SAMPLE_WHEELS frame): both encoders or neither")
    return _frame(MessageType.SAMPLE_WHEELS, sample, sample.seq, t_us, sample.gyro, sample.tilt,
                  sample.pot, sample.battery, sample.status, *wheels)


def _duty_counts(name: str, duty: float) -> int:
    """A duty fraction in [-1, 1] as wire counts (units of 0.01 %, rounded to nearest)."""
    if not -1.0 <= duty <= 1.0:  # also rejects NaN
        raise EncodeError(f"cannot encode PwmCommand.{name}={duty!r} (COMMAND frame): "
                          "outside [-1, 1]")
    return round(duty * DUTY_FULL_SCALE)


def encode_command(cmd: PwmCommand) -> bytes:
    """One COMMAND frame (13 bytes): duties in [-1, 1] quantised to 0.01 % (int16,
    ±10000 = ±100 %), flags bit 0 = brake.  Raises :class:`EncodeError` for a duty outside
    [-1, 1] or NaN, or a seq outside uint16."""
    return _frame(MessageType.COMMAND, cmd, cmd.seq, _duty_counts("duty_left", cmd.duty_left),
                  _duty_counts("duty_right", cmd.duty_right), 1 if cmd.brake else 0)


def encode_heartbeat(heartbeat: Heartbeat) -> bytes:
    """One HEARTBEAT frame (8 bytes, no payload)."""
    return _frame(MessageType.HEARTBEAT, heartbeat, heartbeat.seq)


def encode_arm(request: ArmRequest) -> bytes:
    """One ARM frame (9 bytes): flags bit 0 = armed."""
    return _frame(MessageType.ARM, request, request.seq, 1 if request.armed else 0)


# -- decoding -------------------------------------------------------------------------
# Each payload decoder takes (buffer, payload offset, seq) and returns the message, or
# None when a decoded value is out of range (the frame then counts as bad).
_SAMPLE_PAYLOAD = _PAYLOAD[MessageType.SAMPLE]
_SAMPLE_WHEELS_PAYLOAD = _PAYLOAD[MessageType.SAMPLE_WHEELS]
_COMMAND_PAYLOAD = _PAYLOAD[MessageType.COMMAND]


def _decode_sample(buf: bytearray, offset: int, seq: int) -> Sample | None:
    t_us, gyro, tilt, pot, battery, status = _SAMPLE_PAYLOAD.unpack_from(buf, offset)
    if battery < BATTERY_ABSENT or status & ~STATUS_MASK:
        return None
    return Sample(t_us * _NS_PER_US, seq, gyro, tilt, pot, battery, status)


def _decode_sample_wheels(buf: bytearray, offset: int, seq: int) -> Sample | None:
    t_us, gyro, tilt, pot, battery, status, left, right = _SAMPLE_WHEELS_PAYLOAD.unpack_from(buf, offset)
    if battery < BATTERY_ABSENT or status & ~STATUS_MASK:
        return None
    return Sample(t_us * _NS_PER_US, seq, gyro, tilt, pot, battery, status, left, right)


def _decode_command(buf: bytearray, offset: int, seq: int) -> PwmCommand | None:
    left, right, flags = _COMMAND_PAYLOAD.unpack_from(buf, offset)
    if not (-DUTY_FULL_SCALE <= left <= DUTY_FULL_SCALE
            and -DUTY_FULL_SCALE <= right <= DUTY_FULL_SCALE) or flags > 1:
        return None
    return PwmCommand(seq, left / DUTY_FULL_SCALE, right / DUTY_FULL_SCALE, flags == 1)


def _decode_heartbeat(buf: bytearray, offset: int, seq: int) -> Heartbeat:
    return Heartbeat(seq)


def _decode_arm(buf: bytearray, offset: int, seq: int) -> ArmRequest | None:
    flags = buf[offset]
    if flags > 1:
        return None
    return ArmRequest(seq, flags == 1)


_DECODERS: dict[MessageType, Callable[[bytearray, int, int], object]] = {
    MessageType.SAMPLE: _decode_sample,
    MessageType.SAMPLE_WHEELS: _decode_sample_wheels,
    MessageType.COMMAND: _decode_command,
    MessageType.HEARTBEAT: _decode_heartbeat,
    MessageType.ARM: _decode_arm,
}


class StreamDecoder:
    """Frames → messages, from a byte stream fed in chunks of any size.

    ``accept``: the message types this end receives (:data:`UPLINK` on the host,
    :data:`DOWNLINK` on the microcontroller); a frame of any other type is bad.
    Partial frames are kept across :meth:`feed` calls, so the result does not depend on
    how the stream is chunked.  ``stats`` (:class:`~htv_hw.hal.LinkStats`) counts:
    ``frames_ok`` accepted frames; ``frames_bad`` candidate frames rejected (unknown
    type, length not the type's, CRC mismatch, value out of range); ``frames_lost``,
    ``duplicates``, ``late`` and ``restarts``: each message type's sequence numbers by the
    rule of :mod:`htv_hw.sequence` (every intact message is still returned: dropping a
    duplicate or late one is the receiver's call, e.g. the ride loop's); ``resyncs`` times alignment was lost
    and the sync hunt began; ``bytes_discarded`` bytes that are in no accepted frame.

    Resynchronisation: after a rejected candidate the hunt resumes at the byte after its
    sync bytes' first byte, never after its claimed length, so the next intact frame is
    always found.
    """

    def __init__(self, accept: Iterable[MessageType] = ALL_TYPES) -> None:
        self.stats = LinkStats()
        self._buf = bytearray()
        self._specs = {int(t): (PAYLOAD_SIZE[t], _DECODERS[t]) for t in map(MessageType, accept)}
        # one sample counter, whichever of the two sample frames carries it
        self._trackers = {t: SequenceTracker(self.stats) for t in self._specs if t != MessageType.SAMPLE_WHEELS}
        if MessageType.SAMPLE_WHEELS in self._specs:
            self._trackers[int(MessageType.SAMPLE_WHEELS)] = self._trackers.setdefault(
                int(MessageType.SAMPLE), SequenceTracker(self.stats))
        self._aligned = True

    @property
    def pending_bytes(self) -> int:
        """Bytes held back as the start of a frame not yet complete."""
        return len(self._buf)

    def _discard(self, count: int) -> None:
        """Count ``count`` skipped bytes; the first skip after a good frame is a resync."""
        self.stats.bytes_discarded += count
        if self._aligned:
            self._aligned = False
            self.stats.resyncs += 1

    def feed(self, data: bytes) -> list:
        """Append ``data`` to the stream; return the messages of every frame completed,
        in stream order.  Never raises on any byte content."""
        buf = self._buf
        buf += data
        n = len(buf)
        specs = self._specs
        stats = self.stats
        trackers = self._trackers
        out = []
        pos = 0
        while True:
            start = buf.find(SYNC, pos)
            if start < 0:
                # No sync pair: everything is garbage except a last byte that may be
                # the first half of a sync pair still arriving.
                keep = n - 1 if n > pos and buf[n - 1] == SYNC0 else n
                if keep > pos:
                    self._discard(keep - pos)
                pos = keep
                break
            if start > pos:
                self._discard(start - pos)
                pos = start
            if n - pos < 4:
                break  # length and type not here yet
            msg_type = buf[pos + 3]
            spec = specs.get(msg_type)
            msg = None
            if spec is not None and spec[0] == buf[pos + 2]:
                end = pos + FRAME_OVERHEAD + spec[0]
                if end > n:
                    break  # wait for the rest of the frame
                if crc_hqx(buf[pos + 2:end - 2], CRC_INIT) == buf[end - 2] | buf[end - 1] << 8:
                    seq = buf[pos + 4] | buf[pos + 5] << 8
                    msg = spec[1](buf, pos + 6, seq)
            if msg is None:  # bad type, length, CRC or value: hunt on from the next byte
                stats.frames_bad += 1
                self._discard(1)
                pos += 1
                continue
            trackers[msg_type].step(seq)
            stats.frames_ok += 1
            self._aligned = True
            out.append(msg)
            pos = end
        if pos:
            del buf[:pos]
        return out
