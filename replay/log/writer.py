"""The recorder's writer process: takes the records out of the shared-memory ring the
control thread fills (:class:`replay.vehicle.recorder.Recorder`, layouts in
:mod:`replay.vehicle.records`), builds the JSON messages of :mod:`replay.format` and writes
the MCAP file with the ``mcap`` package; optionally serves the same messages live
(:mod:`replay.log.live`).

Crash safety.  The writer closes the chunk in progress and hands every byte to the OS
every :data:`FLUSH_INTERVAL_S` (``mcap.Writer.flush``), and ``fsync``s every
:data:`FSYNC_INTERVAL_S`, so a ride killed with SIGKILL (writer included) leaves a file
whose complete chunks hold every message older than about half a second; a power cut
loses at most the last :data:`FSYNC_INTERVAL_S` plus the drive's own cache.  If only the
ride process dies, the writer sees its stdin close, takes what the ring holds and
finishes the file normally: every record the ride process had handed over is in it.  The
writer ignores SIGINT and SIGTERM, so Ctrl-C reaches the ride process, which stops the
motors and then closes the recorder.  The bytes on disk are always a prefix of the log,
so :mod:`replay.log.recover` can rebuild any crashed file.

Write errors (disk full, EIO) are counted in the writer, raised as an event in the log,
reported back over the writer's stdout and exposed as :attr:`Recorder.errors` and
:attr:`Recorder.last_error`; unwritten bytes are kept and retried at each flush (up to
:data:`MAX_PENDING_BYTES`, after which the log ends there).  Nothing raises into the
control thread.
"""
from __future__ import annotations

import collections
import errno
import json
import os
import select
import signal
import struct
import time

from htv_ctrl.errors import ConfigError, LogFormatError
from replay import format as lf
from replay.vehicle import checkpoint as cp
from replay.vehicle.records import (CHECKPOINT, CYCLE, EVENT, FIXED_SIZE, HEADER, KIND_CHECKPOINT, KIND_CLOSE,
                                    KIND_CYCLE, KIND_EVENT, KIND_SUPERVISOR, KIND_TRUTH, SUPERVISOR, TRUTH,
                                    TRUTH_FIELDS, CheckpointRecord, CycleRecord, EventRecord, SupervisorRecord,
                                    TruthRecord)
from replay.vehicle.ring import SlotRing

#: the writer closes its chunk and writes to the OS at least this often [s]
FLUSH_INTERVAL_S = 0.25
#: the writer fsyncs the file at least this often [s]
FSYNC_INTERVAL_S = 1.0
#: the writer takes what the ring holds this often, not once per record [s]
READ_INTERVAL_S = 0.02
#: unwritten bytes the writer keeps for retrying after a write error [bytes]; beyond, the log ends
MAX_PENDING_BYTES = 64 * 1024 * 1024
# -- the writer process -------------------------------------------------------------------
class _FileSink:
    """The byte stream mcap's Writer writes into: bytes collect in memory and
    :meth:`flush` hands them to the OS, so the file is always a prefix of the log.  A
    failed write keeps the unwritten bytes for the next flush, counted in ``errors``."""

    def __init__(self, fd: int) -> None:
        self.fd = fd
        self._pending = bytearray()
        self._position = 0
        self.errors = 0
        self.last_error = ""
        self.abandoned = False  # more than MAX_PENDING_BYTES piled up: the log ends on disk

    def write(self, data) -> int:
        if not self.abandoned:
            self._pending += data
            if len(self._pending) > MAX_PENDING_BYTES:
                self.abandoned = True
                self._pending.clear()
        self._position += len(data)
        return len(data)

    def tell(self) -> int:
        return self._position

    def flush(self) -> None:
        done = 0
        try:
            with memoryview(self._pending) as view:
                while done < len(view):
                    done += os.write(self.fd, view[done:])
        except OSError as err:
            self.errors += 1
            self.last_error = f"{err.strerror or err} (errno {err.errno})"
        del self._pending[:done]

    def fsync(self) -> None:
        try:
            os.fsync(self.fd)
        except OSError as err:
            if err.errno not in (errno.EINVAL, errno.EOPNOTSUPP):  # a device or pipe: nothing to sync
                self.errors += 1
                self.last_error = f"fsync: {err.strerror or err} (errno {err.errno})"



def _cycle_messages(r) -> tuple:
    """The channel messages of one cycle record, as (topic, message dict) pairs; the
    sample's with its checksum (:func:`replay.format.sample_checksum`)."""
    sample = {"t_ns": r.sample_t_ns, "seq": r.seq, "gyro": r.gyro, "tilt": r.tilt, "pot": r.pot,
              "battery": r.battery, "status": r.status, "samples_missed": r.samples_missed,
              "late_periods": r.late_periods, "stop_request": r.stop_request, "samples_dropped": r.samples_dropped,
              "wheel_left": r.wheel_left, "wheel_right": r.wheel_right}
    sample["crc"] = lf.sample_checksum(sample)
    return (
        (lf.TOPIC_SAMPLE, sample),
        (lf.TOPIC_MEASUREMENTS, {"gyro": {"value": r.gyro_value, "flags": r.gyro_flags},
                                 "tilt": {"value": r.tilt_value, "flags": r.tilt_flags},
                                 "pot": {"value": r.pot_value, "flags": r.pot_flags},
                                 "battery": {"value": r.battery_value, "flags": r.battery_flags},
                                 "wheel_left": {"value": r.wheel_left_value, "flags": r.wheel_left_flags},
                                 "wheel_right": {"value": r.wheel_right_value, "flags": r.wheel_right_flags}}),
        (lf.TOPIC_ESTIMATE, {"theta": r.theta, "omega": r.omega, "gyro_bias": r.gyro_bias, "nis": r.nis,
                             "delta": r.delta, "delta_dot": r.delta_dot, "accel_compensation": r.accel_compensation,
                             "observer_torque": r.observer_torque, "speed": r.speed}),
        (lf.TOPIC_REGULATOR, {"pitch": {"kp_hat": r.pitch_kp_hat, "kd_hat": r.pitch_kd_hat,
                                        "k_robust": r.pitch_k_robust, "s": r.s_pitch, "t": r.pitch_t},
                              "yaw": {"kp_hat": r.yaw_kp_hat, "kd_hat": r.yaw_kd_hat,
                                      "k_robust": r.yaw_k_robust, "s": r.s_yaw, "t": r.yaw_t},
                              "theta_ref": r.theta_ref, "engaged": r.engaged, "steering": r.steering}),
        (lf.TOPIC_COMMAND, {"c_theta": r.c_theta, "c_delta": r.c_delta, "c_left": r.c_left, "c_right": r.c_right,
                            "omega_left": r.omega_left, "omega_right": r.omega_right,
                            "duty_left_requested": r.duty_left_requested,
                            "duty_right_requested": r.duty_right_requested,
                            "duty_left": r.duty_left, "duty_right": r.duty_right, "brake": r.brake,
                            "flags_left": r.flags_left, "flags_right": r.flags_right, "seq": r.command_seq,
                            "finite": r.finite}),
        (lf.TOPIC_TIMING, {"cycle": r.cycle, "arrival_ns": r.arrival_ns, "written_ns": r.written_ns,
                           "latency_ns": r.written_ns - r.arrival_ns, "period_ns": r.period_ns,
                           "overrun": r.overrun, "recorder_drops": r.drops}),
    )


class _LogWriter:
    """The writer process's MCAP file: channels, metadata, messages, drop and error events."""

    def __init__(self, fd: int, metadata: dict[str, dict[str, str]]) -> None:
        from mcap.writer import CompressionType, Writer

        #: the live view every message also goes to (:class:`replay.log.live.LiveServer`), or None
        self.live = None
        self.sink = _FileSink(fd)
        self.mcap = Writer(self.sink, compression=CompressionType.ZSTD, index_types=lf.INDEX_TYPES)
        self.mcap.start(profile=lf.PROFILE, library=f"htv {metadata[lf.META_FORMAT]['htv']}")
        self.channel_ids = {}
        for topic in lf.REQUIRED_TOPICS:
            self.register(topic)
        for name, record in metadata.items():
            self.mcap.add_metadata(name, record)
        self.sequence = collections.Counter()
        self.messages = 0
        self.drops_logged = 0
        self.last_t_ns = 0
        self.closed_by_recorder = False
        self.errors_reported = 0
        self.checkpoint_layouts: dict[bytes, tuple[list, struct.Struct]] = {}  # by the record's layout JSON
        #: the recording start [ns since 1970 UTC]: log times are on this wall clock (lf.clock_record)
        self.start_utc_ns = time.time_ns()
        self.log_time_offset_ns: int | None = None  # fixed by the first message
        self.mcap.flush()

    def register(self, topic: str) -> int:
        """Register the channel of ``topic`` (schema and channel records); its id."""
        spec = lf.CHANNEL_BY_TOPIC[topic]
        schema_id = self.mcap.register_schema(spec.schema_name, lf.SCHEMA_ENCODING, spec.schema_bytes())
        self.channel_ids[topic] = self.mcap.register_channel(topic, lf.MESSAGE_ENCODING, schema_id)
        return self.channel_ids[topic]

    def add(self, topic: str, t_ns: int, message: dict, sequence: int | None = None) -> None:
        channel = self.channel_ids.get(topic)
        if channel is None:  # an optional channel, registered with its first message
            channel = self.register(topic)
        if sequence is None:
            sequence = self.sequence[topic]
            self.sequence[topic] += 1
        if self.log_time_offset_ns is None:  # the first message: its log time is the recording start
            clock = lf.clock_record(self.start_utc_ns, t_ns)
            self.log_time_offset_ns = int(clock["log_time_offset_ns"])
            self.mcap.add_metadata(lf.META_CLOCK, clock)
        log_time = t_ns + self.log_time_offset_ns
        data = lf.encode_message(message)
        self.mcap.add_message(channel, log_time, data, log_time, sequence & 0xFFFFFFFF)
        self.messages += 1
        if self.live is not None:
            try:
                self.live.send(topic, data, log_time)
            except Exception as err:  # the SDK's own error types: the live view ends, the log goes on
                live, self.live = self.live, None
                self.event(t_ns, lf.LogLevel.ERROR, f"live view stopped: {type(err).__name__}: {err}")
                live.stop()

    def event(self, t_ns: int, level: lf.LogLevel, message: str, name: str = "recorder") -> None:
        self.add(lf.TOPIC_EVENTS, t_ns, {"timestamp": lf.foxglove_time(t_ns), "level": int(level), "message": message,
                                         "name": name, "file": "", "line": 0})

    def note_drops(self, drops: int, t_ns: int) -> None:
        """An event when the producer's drop count has grown since the last record."""
        if drops > self.drops_logged:
            self.event(t_ns, lf.LogLevel.WARNING,
                       f"recorder queue full: {drops - self.drops_logged} messages dropped ({drops} in total)")
            self.drops_logged = drops

    def take(self, buffer: bytearray) -> int:
        """Write every complete record at the start of ``buffer``; bytes consumed."""
        pos = 0
        end = len(buffer)
        while end - pos >= HEADER.size:
            kind, size, drops, t_ns = HEADER.unpack_from(buffer, pos)
            if kind not in FIXED_SIZE or size < FIXED_SIZE[kind]:
                raise LogFormatError(f"log writer got a corrupt record (kind {kind}, size {size})")
            if end - pos < size:
                break
            if kind == KIND_CLOSE:
                t_ns = self.last_t_ns
            self.note_drops(drops, t_ns)
            if kind == KIND_CYCLE:
                r = CycleRecord._make(CYCLE.unpack_from(buffer, pos))
                for topic, message in _cycle_messages(r):
                    self.add(topic, t_ns, message, r.cycle)
            elif kind == KIND_EVENT:
                r = EventRecord._make(EVENT.unpack_from(buffer, pos))
                texts = _split(buffer, pos + EVENT.size, (r.message_len, r.name_len, r.file_len))
                self.add(lf.TOPIC_EVENTS, t_ns, {"timestamp": lf.foxglove_time(t_ns), "level": r.level,
                                                 "message": texts[0], "name": texts[1], "file": texts[2],
                                                 "line": r.line})
            elif kind == KIND_TRUTH:
                r = TruthRecord._make(TRUTH.unpack_from(buffer, pos))
                self.add(lf.TOPIC_TRUTH, t_ns, {"t_ns": t_ns, **{name: getattr(r, name) for name, _ in TRUTH_FIELDS}})
            elif kind == KIND_CHECKPOINT:
                self.checkpoint(buffer, pos, t_ns)
            elif kind == KIND_SUPERVISOR:
                r = SupervisorRecord._make(SUPERVISOR.unpack_from(buffer, pos))
                mode, reason = _split(buffer, pos + SUPERVISOR.size, (r.mode_len, r.reason_len))
                self.add(lf.TOPIC_SUPERVISOR, t_ns, {"mode": mode, "reason": reason, "flags": r.flags})
            else:
                self.closed_by_recorder = True
            self.last_t_ns = t_ns
            pos += size
        return pos

    def checkpoint(self, buffer: bytearray, pos: int, t_ns: int) -> None:
        """The /htv/checkpoint message of the checkpoint record at ``pos``."""
        r = CheckpointRecord._make(CHECKPOINT.unpack_from(buffer, pos))
        start = pos + CHECKPOINT.size
        layout = bytes(buffer[start:start + r.layout_len])
        known = self.checkpoint_layouts.get(layout)
        if known is None:
            try:
                paths, codes = json.loads(layout)
                known = self.checkpoint_layouts[layout] = (paths, struct.Struct("<" + codes))
            except (ValueError, TypeError, struct.error) as err:
                raise LogFormatError(f"log writer got a checkpoint with a corrupt layout: {err}") from None
        paths, leaves = known
        if leaves.size != r.values_len:
            raise LogFormatError(f"log writer got a checkpoint of {r.values_len} value bytes for a {leaves.size}-byte "
                                 "layout")
        values = leaves.unpack_from(buffer, start + r.layout_len)
        self.add(lf.TOPIC_CHECKPOINT, t_ns, {
            "cycle": r.cycle, "t_ns": t_ns, "state": cp.nested(paths, values),
            "loop": {"previous_seq": r.previous_seq if r.known & 1 else None,
                     "best_ns": r.best_ns if r.known & 2 else None, "last_t_ns": r.last_t_ns}}, r.cycle)

    def flush(self, fsync: bool) -> None:
        """Close the chunk in progress and hand everything to the OS; events on errors."""
        self.mcap.flush()
        if fsync:
            self.sink.fsync()
        if self.sink.errors > self.errors_reported:
            self.errors_reported = self.sink.errors
            self.event(self.last_t_ns, lf.LogLevel.ERROR,
                       f"log write failed ({self.sink.errors} failures so far): {self.sink.last_error}"
                       + ("; the log ends here" if self.sink.abandoned else "; retrying"))

    def finish(self) -> None:
        """The recorder's summary record, then MCAP's summary and footer."""
        ending = "closed" if self.closed_by_recorder else "the ride process ended without closing the recorder"
        self.mcap.add_metadata(lf.META_RECORDER, {
            "drops": str(self.drops_logged), "write_errors": str(self.sink.errors),
            "messages": str(self.messages), "ending": ending})
        self.mcap.finish()
        self.sink.flush()
        self.sink.fsync()

    def status(self, state: str, **more) -> bytes:
        return (json.dumps({"state": state, "errors": self.sink.errors, "last_error": self.sink.last_error,
                            "messages": self.messages, **more}) + "\n").encode()


def _split(buffer: bytearray, pos: int, lengths: tuple[int, ...]) -> list[str]:
    """The UTF-8 strings of lengths ``lengths`` starting at ``pos``."""
    texts = []
    for length in lengths:
        texts.append(bytes(buffer[pos:pos + length]).decode("utf-8", "replace"))
        pos += length
    return texts


def _read_exactly(fd: int, n: int) -> bytes:
    data = b""
    while len(data) < n:
        chunk = os.read(fd, n - len(data))
        if not chunk:
            raise EOFError("the recorder closed the pipe during setup")
        data += chunk
    return data


def _write_status(line: bytes) -> None:
    """A status line to the parent; dropped if the parent is not reading (it only needs
    the latest)."""
    try:
        os.write(1, line)
    except OSError:
        pass


def serve_writer(fd: int, background: bool, ring_fd: int, ring_slots: int) -> int:
    """The writer process: setup from stdin, then the records of the ring (the shared
    file ``ring_fd`` of ``ring_slots`` slots, :class:`replay.vehicle.ring.SlotRing`) until stdin
    closes, the MCAP file into ``fd``, status lines on stdout; ``background``: run as
    SCHED_IDLE (see :class:`Recorder`).  Returns the exit status."""
    for name in ("SIGINT", "SIGTERM", "SIGXFSZ"):
        if hasattr(signal, name):
            signal.signal(getattr(signal, name), signal.SIG_IGN)
    (length,) = struct.unpack("<I", _read_exactly(0, 4))
    setup = json.loads(_read_exactly(0, length))
    log = _LogWriter(fd, setup["metadata"])
    if log.sink.errors:
        os.write(1, log.status("failed"))
        return 1
    if background:  # from now on, only CPU time nothing else wants (the live server's threads inherit it)
        try:
            os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
        except (AttributeError, OSError):  # not Linux
            os.nice(19)
    live = {}
    if setup.get("live"):
        from replay.log.live import LiveServer

        try:
            log.live = LiveServer(*setup["live"])
        except ConfigError as err:
            os.write(1, log.status("live failed", last_error=str(err)))
            return 1
        live = {"live_port": log.live.port}
    os.write(1, log.status("ready", **live))
    os.set_blocking(1, False)
    os.set_blocking(0, False)
    ring = SlotRing(ring_fd, ring_slots)
    last_flush = last_fsync = time.monotonic()
    reported_errors = 0
    queue_open = True
    broken = False
    while queue_open:
        if select.select([0], [], [], READ_INTERVAL_S)[0]:  # stdin only ever ends: the ride process is done
            try:
                queue_open = bool(os.read(0, 4096))
            except BlockingIOError:
                pass
        try:
            while (record := ring.take()) is not None:  # all the ring holds
                if log.take(record) != len(record):
                    raise LogFormatError(f"log writer got a {len(record)}-byte entry that is no whole record")
        except LogFormatError as err:
            log.event(log.last_t_ns, lf.LogLevel.ERROR, f"log writer stopped: {err}")
            broken = True
            break
        now = time.monotonic()
        if now - last_flush >= FLUSH_INTERVAL_S:
            fsync = now - last_fsync >= FSYNC_INTERVAL_S
            log.flush(fsync)
            last_flush = now
            if fsync:
                last_fsync = now
            if log.sink.errors != reported_errors:
                reported_errors = log.sink.errors
                _write_status(log.status("running"))
    if not broken and ring.pending():
        log.event(log.last_t_ns, lf.LogLevel.ERROR, "log writer: an incomplete record at the end of the ring")
    ring.close()
    if background:  # the ride is over: finish the file at normal priority where allowed
        try:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        except (AttributeError, OSError):
            pass
    log.finish()
    if log.live is not None:
        log.live.stop()
    os.set_blocking(1, True)
    _write_status(log.status("closed"))
    return 0
