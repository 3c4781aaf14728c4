"""The ride recorder: the control thread hands each cycle to a separate writer process.

Why a process.  A writer *thread* that encodes JSON holds the GIL, and a control thread
woken by its next sample then waits up to ``sys.getswitchinterval()`` (5 ms) for it — fifty
deadlines at 1 kHz.  So the control thread only packs one fixed-layout struct per cycle
(plain floats and ints; a simulated ride adds one per sample for ``/htv/truth``,
:meth:`Recorder.record_truth`) straight into a shared-memory ring of fixed-size slots
(:class:`replay.vehicle.ring.SlotRing`: lock-free, one producer and one consumer, no system call
and no allocation per record).  The ring holds :data:`DEFAULT_QUEUE_SIZE` cycles — two
minutes at 1 kHz — so a writer starved of CPU time for a minute loses nothing.  A child
process (``python -c`` running :func:`serve_writer`) takes the records out of the ring,
builds the JSON messages of :mod:`replay.log.format` and writes the MCAP file with the
``mcap`` package.  The control thread never waits.  The parent process runs no extra thread.

When the ring fills anyway.  Records are replay inputs or diagnostics.  Diagnostics are
the simulator's truth (``/htv/truth``) and the events of :data:`DIAGNOSTIC_SOURCES` (the
ride loop's and the recorder's: deadline overruns, dropped samples, stop steps), which a
replay neither reads nor compares; everything else — the cycles (raw samples, commands
and all the pipeline computed), the supervisor's states and its events — is a replay
input.  Diagnostics may fill the ring only up to :data:`DIAGNOSTIC_HEADROOM` short of
full; beyond, they are shed (counted per channel) and the replay inputs keep the rest.
When space comes back, the recorder logs a WARNING event ``recorder ring full: shed …``
with the counts per channel and the time span.  A replay input that finds no room at all
is dropped and counted (:attr:`Recorder.drops`), and the writer logs the drop as an event
on the next record it gets; ``RideLoop(disarm_on_log_error=True)`` ends the ride on it.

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
import stat
import struct
import subprocess
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING, NamedTuple

from htv_ctrl.errors import ConfigError, LogFormatError
from replay.log import format as lf
from replay.vehicle.ring import SlotRing, slots_for

if TYPE_CHECKING:  # the writer process imports this module: keep it light
    from htv_hw.hal import Sample
    from htv_hw.sim.vehicle import SampleTruth
    from replay.vehicle.pipeline import PipelineOutput, PipelineState

#: the writer closes its chunk and writes to the OS at least this often [s]
FLUSH_INTERVAL_S = 0.25
#: the writer fsyncs the file at least this often [s]
FSYNC_INTERVAL_S = 1.0
#: the writer takes what the ring holds this often, not once per record [s]
READ_INTERVAL_S = 0.02
#: unwritten bytes the writer keeps for retrying after a write error [bytes]; beyond, the log ends
MAX_PENDING_BYTES = 64 * 1024 * 1024
#: cycles the ring to the writer holds by default [1]: 2 minutes at 1 kHz (61 MB); with a
#: simulated ride's truth at the same rate, 96 s before it sheds diagnostics
DEFAULT_QUEUE_SIZE = 120_000
#: the share of the ring diagnostics may not fill: kept for the replay inputs [1]
DIAGNOSTIC_HEADROOM = 0.25
#: event sources whose events are diagnostics (the ride loop's and the recorder's own),
#: shed first when the ring is full; replay does not compare them
DIAGNOSTIC_SOURCES = frozenset(("loop", "recorder"))
#: how often a recorder that must wait for room (``lossless``, or closing) looks again [s]
WAIT_INTERVAL_S = 0.0005
#: how long construction waits for the writer to have written the file's header [s]
START_TIMEOUT_S = 30.0
#: how long close() waits for the writer to finish the file [s]
CLOSE_TIMEOUT_S = 60.0

class CycleTiming(NamedTuple):
    """Host-clock timing of one control cycle (``time.perf_counter_ns`` or
    ``time.monotonic_ns``; the ride loop's choice, the same clock for all three).

    ``arrival_ns`` the sample arrived [ns]; ``written_ns`` the PWM command had been
    written [ns]; ``period_ns`` this arrival minus the previous cycle's [ns] (0 on the
    first cycle); ``overrun`` the latency exceeded the deadline (10 % of T)."""

    arrival_ns: int
    written_ns: int
    period_ns: int
    overrun: bool

    @property
    def latency_ns(self) -> int:
        """Sample arrival → PWM written [ns]."""
        return self.written_ns - self.arrival_ns


# -- the records of the ring (control thread → writer) -----------------------------------
def _layout(*fields: tuple[str, str]):
    """A struct for named fields and the namedtuple that names its unpacked values."""
    names = [name for name, _ in fields]
    return struct.Struct("<" + "".join(code for _, code in fields)), collections.namedtuple("_Record", names)


_HEADER_FIELDS = (("kind", "B"), ("size", "H"), ("drops", "Q"), ("t_ns", "q"))
_HEADER, _Header = _layout(*_HEADER_FIELDS)
_CYCLE, _CycleRecord = _layout(
    *_HEADER_FIELDS, ("cycle", "Q"),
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
    ("command_seq", "q"), ("finite", "?"))
_EVENT, _EventRecord = _layout(*_HEADER_FIELDS, ("level", "B"), ("line", "Q"), ("message_len", "H"),
                               ("name_len", "H"), ("file_len", "H"))
_SUPERVISOR, _SupervisorRecord = _layout(*_HEADER_FIELDS, ("flags", "q"), ("mode_len", "H"), ("reason_len", "H"))
#: a simulated sample's truth: the fields of htv_hw.sim.vehicle.SampleTruth after t_ns (the header's), in order
_TRUTH_FIELDS = (("t", "d"), ("pitch", "d"), ("pitch_rate", "d"), ("speed", "d"), ("yaw_error", "d"),
                 ("yaw_rate", "d"), ("fallen", "?"), ("slipping", "?"), ("bridge", "q"), ("duty_left", "d"),
                 ("duty_right", "d"), ("current_left", "d"), ("current_right", "d"))
_TRUTH, _TruthRecord = _layout(*_HEADER_FIELDS, *_TRUTH_FIELDS)

_KIND_CYCLE, _KIND_EVENT, _KIND_SUPERVISOR, _KIND_CLOSE, _KIND_TRUTH = 1, 2, 3, 4, 5
_FIXED_SIZE = {_KIND_CYCLE: _CYCLE.size, _KIND_EVENT: _EVENT.size, _KIND_SUPERVISOR: _SUPERVISOR.size,
               _KIND_CLOSE: _HEADER.size, _KIND_TRUTH: _TRUTH.size}
_pack_cycle_into = _CYCLE.pack_into
_CYCLE_SIZE = _CYCLE.size
#: the channels of each record kind's messages (what a lost record costs, per channel)
_KIND_TOPICS = {_KIND_CYCLE: (lf.TOPIC_SAMPLE, lf.TOPIC_MEASUREMENTS, lf.TOPIC_ESTIMATE, lf.TOPIC_REGULATOR,
                              lf.TOPIC_COMMAND, lf.TOPIC_TIMING),
                _KIND_EVENT: (lf.TOPIC_EVENTS,), _KIND_SUPERVISOR: (lf.TOPIC_SUPERVISOR,), _KIND_TRUTH: (lf.TOPIC_TRUTH,)}

#: largest UTF-8 sizes of an event's / a supervisor state's strings [bytes]: a record takes at most 29 slots
_TEXT_LIMITS = {"message": 3000, "name": 200, "file": 300, "mode": 200, "reason": 3000}
_CUT_MARK = "…[cut]".encode()
#: the largest record [bytes]: an event or a supervisor state with every text at its limit
_LARGEST_RECORD = max(_EVENT.size + _TEXT_LIMITS["message"] + _TEXT_LIMITS["name"] + _TEXT_LIMITS["file"],
                      _SUPERVISOR.size + _TEXT_LIMITS["mode"] + _TEXT_LIMITS["reason"])
_SHED_TEXT_BYTES = 400  # what the texts of the event that reports shed diagnostics take at most [bytes]


def _text(value: str, kind: str) -> bytes:
    """UTF-8 of ``value``; beyond its limit it is cut, visibly marked ``…[cut]``."""
    data = str(value).encode("utf-8", "replace")
    limit = _TEXT_LIMITS[kind]
    if len(data) <= limit:
        return data
    return data[:limit - len(_CUT_MARK)].decode("utf-8", "ignore").encode() + _CUT_MARK


# -- the parent side ----------------------------------------------------------------------
def _open_output(path: Path, force: bool) -> tuple[int, bool]:
    """Open the log file for writing: (fd, whether this call created it).  Raises
    :class:`~htv_ctrl.errors.ConfigError` with one line for every reason it cannot."""
    if path.is_dir():
        raise ConfigError(f"ride log {path} is a directory")
    existed = path.exists()
    if existed and not force:
        raise ConfigError(f"ride log {path} already exists (use --force to overwrite it)")
    flags = os.O_WRONLY | os.O_CREAT | (os.O_TRUNC if force else os.O_EXCL)
    try:
        fd = os.open(path, flags | getattr(os, "O_CLOEXEC", 0), 0o644)
    except FileExistsError:
        raise ConfigError(f"ride log {path} already exists (use --force to overwrite it)") from None
    except OSError as err:
        raise ConfigError(f"cannot create ride log {path}: {err.strerror or err}") from None
    return fd, not existed


def _metadata_from(metadata: dict) -> dict[str, dict[str, str]]:
    """The MCAP metadata records of ``metadata`` = {"config", "devices", "scenario"} and
    optionally "excitation"."""
    if not isinstance(metadata, dict):
        raise ConfigError(f"recorder metadata must be a dict, got {type(metadata).__name__}")
    expected = {"config", "devices", "scenario"}
    missing, unknown = expected - metadata.keys(), metadata.keys() - expected - {"excitation"}
    if missing or unknown:
        raise ConfigError("recorder metadata needs the keys config, devices, scenario (and optionally excitation)"
                          + (f"; missing {', '.join(sorted(missing))}" if missing else "")
                          + (f"; unknown {', '.join(sorted(map(str, unknown)))}" if unknown else ""))
    return lf.metadata_records(metadata["config"], metadata["devices"], metadata["scenario"],
                               metadata.get("excitation"))


class Recorder:
    """Records a ride into the MCAP file ``path`` (see the module docstring).

    ``metadata`` = ``{"config": ControllerConfig, "devices": DeviceSet, "scenario": dict}``
    (the scenario/backend description, plain JSON data).  ``queue_size`` [cycles] sizes
    the ring to the writer (at least two records of the largest kind; the actual size is
    :attr:`queue_bytes`).  ``force`` overwrites an existing file.  ``background`` (default) runs the writer as a
    SCHED_IDLE process, on CPU time nothing else wants: a woken control thread always
    preempts it.  Measured on the 2-core development VM at 1 kHz, the loop's p99 latency
    stayed at its value without a recorder (0.47–0.67 ms against 0.49–0.54 ms, VM timer
    noise), where a writer at niceness 10 raised it to 1.5–3.7 ms (a 1–3 ms scheduler
    slice).  On a CPU saturated by other work such a writer falls behind, and the ring
    holds what it has not taken (module docstring); ``background=False`` keeps the normal
    priority.  :meth:`close` gives the writer the normal priority to finish the file.
    ``lossless`` makes a full ring wait for the writer instead of shedding or dropping — for rides
    in simulated time (``htv ride --fast``), which outrun any writer and must still
    leave a log that replays cycle for cycle; never on a vehicle.

    Every error a caller can cause before the ride — a directory, an existing file
    without ``force``, an unwritable path, a disk that takes no header — raises
    :class:`~htv_ctrl.errors.ConfigError` here, before any motor is armed.  After that,
    nothing the recorder does raises into the caller: ``record_*`` are meant for the
    control thread (one producer) and never block.
    """

    def __init__(self, path, metadata: dict, queue_size: int = DEFAULT_QUEUE_SIZE, force: bool = False,
                 background: bool = True, lossless: bool = False) -> None:
        if isinstance(queue_size, bool) or not isinstance(queue_size, int) or queue_size < 1:
            raise ConfigError(f"recorder queue_size must be a whole number of cycles >= 1, got {queue_size!r}")
        self.path = Path(path)
        self.lossless = bool(lossless)
        records = _metadata_from(metadata)
        #: replay-input records dropped because the ring was full [1]
        self.drops = 0
        self._lost = collections.Counter()      # records not in the log, by kind: dropped and shed
        self._shedding = collections.Counter()  # diagnostics shed, by kind, not yet reported in the log
        self._shed_span = [0, 0]                # first and last t_ns of those [ns]
        self._background = bool(background)
        self._local_errors = 0
        self._local_last_error = ""
        self._writer_status: dict = {"errors": 0, "last_error": "", "messages": 0}
        self._status_buffer = b""
        self._cycles = 0
        self._closed = False
        self._writer_gone = False
        # at least twice the largest record: one that must start past a padded end fits an empty ring
        slots = max(queue_size * slots_for(_CYCLE_SIZE), 2 * slots_for(_LARGEST_RECORD))
        try:
            self._ring = SlotRing.create(slots)
        except OSError as err:
            raise ConfigError(f"cannot make the recorder's {slots * 128 / 1e6:.0f} MB ring: "
                              f"{err.strerror or err}") from None
        #: slots diagnostics leave free for the replay inputs [1]
        self._keep_free = int(slots * DIAGNOSTIC_HEADROOM)
        try:
            fd, created = _open_output(self.path, force)
        except ConfigError:
            self._ring.close()
            raise
        try:
            self._proc = subprocess.Popen(
                # -P: the working directory does not go first on sys.path, so the writer imports
                # this checkout's code (PYTHONPATH), not a replay/ package where the ride was started
                [sys.executable, "-P", "-c", "import sys; from replay.vehicle.recorder import serve_writer; "
                 "sys.exit(serve_writer(int(sys.argv[1]), sys.argv[2] == 'background', int(sys.argv[3]), "
                 "int(sys.argv[4])))", str(fd), "background" if background else "normal",
                 str(self._ring.fd), str(slots)],
                stdin=subprocess.PIPE, stdout=subprocess.PIPE, pass_fds=(fd, self._ring.fd),
                env=_child_environment())
        except OSError as err:
            os.close(fd)
            self._ring.close()
            raise ConfigError(f"cannot start the log writer for {self.path}: {err.strerror or err}") from None
        os.close(fd)
        #: the writer process's id
        self.writer_pid = self._proc.pid
        self._status_fd = self._proc.stdout.fileno()
        setup = json.dumps({"metadata": records}).encode()
        try:
            self._proc.stdin.write(struct.pack("<I", len(setup)) + setup)
            self._proc.stdin.flush()
            ready = self._wait_ready()
        except (OSError, LogFormatError) as err:
            self._abort(created)
            raise ConfigError(f"cannot write ride log {self.path}: {err}") from None
        if ready.get("state") != "ready":
            self._abort(created)
            raise ConfigError(f"cannot write ride log {self.path}: {ready.get('last_error') or 'writer failed'}")
        os.set_blocking(self._status_fd, False)
        #: capacity of the ring to the writer [bytes]
        self.queue_bytes = self._ring.nbytes

    # -- construction helpers ----------------------------------------------------------
    def _wait_ready(self) -> dict:
        """The writer's first status line, once it has written the header and metadata."""
        deadline = time.monotonic() + START_TIMEOUT_S
        line = b""
        while not line.endswith(b"\n"):
            left = deadline - time.monotonic()
            if left <= 0 or not select.select([self._status_fd], [], [], left)[0]:
                raise LogFormatError(f"the log writer did not start within {START_TIMEOUT_S:g} s")
            chunk = os.read(self._status_fd, 4096)
            if not chunk:
                raise LogFormatError(f"the log writer exited (status {self._proc.wait()})")
            line += chunk
        first, _, rest = line.partition(b"\n")
        self._status_buffer = rest
        status = json.loads(first)
        self._writer_status.update({k: status[k] for k in ("errors", "last_error", "messages") if k in status})
        return status

    def _abort(self, created: bool) -> None:
        """Stop a writer that failed to start and remove the file this call created."""
        self._closed = True
        self._proc.kill()
        self._proc.wait()
        self._ring.close()
        for stream in (self._proc.stdin, self._proc.stdout):
            try:
                stream.close()
            except OSError:
                pass
        if created and self.path.exists() and stat.S_ISREG(self.path.stat().st_mode):
            self.path.unlink()

    # -- the control thread's calls ------------------------------------------------------
    def record_cycle(self, t_ns: int, sample: Sample, out: PipelineOutput, timing: CycleTiming,
                     state: PipelineState, samples_missed: int = 0, late_periods: int = 0, stop_request: int = 0,
                     samples_dropped: int = 0) -> None:
        """Record one cycle: the raw ``sample`` and the ``samples_missed``, ``late_periods``
        and ``stop_request`` the loop passed to ``Pipeline.output`` with it (the replay
        inputs), the ``samples_dropped`` (duplicates, late ones) the loop received before
        it and did not pass on, what the pipeline made of them
        (``out``: also θ_ref, steering and whether the supervisor engaged), ``state``
        after this cycle's Step 5 (for K̂P, K̂D, K and the regulators' t) and the loop
        ``timing``; logged at ``t_ns`` [ns, microcontroller clock].  Costs the caller a few
        µs (see docs/log-format.md); never blocks, and a value that cannot be packed is
        counted in :attr:`errors`, not raised."""
        at = self._claim(_CYCLE_SIZE, _KIND_CYCLE, t_ns, False)
        if at < 0:
            self._cycles += 1
            return
        r = out.readings
        c = out.cycle
        b = out.bridge
        cmd = out.command  # the duties handed to the HAL (an identification ride's excitation included)
        ctl = state.controller
        p, y = ctl.pitch, ctl.yaw
        try:
            _pack_cycle_into(
                self._ring.buffer, at, _KIND_CYCLE, _CYCLE_SIZE, self.drops, t_ns, self._cycles,
                timing.arrival_ns, timing.written_ns, timing.period_ns, timing.overrun,
                sample.t_ns, sample.seq, sample.gyro, sample.tilt, sample.pot, sample.battery, sample.status,
                samples_missed, late_periods, stop_request, samples_dropped, r.gyro.value, r.gyro.flags, r.tilt.value, r.tilt.flags, r.pot.value, r.pot.flags,
                r.battery.value, r.battery.flags,
                c.theta, c.omega, c.gyro_bias, c.nis, c.delta, c.delta_dot, ctl.accel, ctl.observer.torque,
                p.kp_hat, p.kd_hat, p.k_robust, c.s_pitch, y.kp_hat, y.kd_hat, y.k_robust, c.s_yaw,
                p.t, y.t, c.theta_ref, out.decision.engaged, c.steering, c.c_theta, c.c_delta, c.c_left, c.c_right, c.omega_left, c.omega_right,
                c.duty_left, c.duty_right, cmd.duty_left, cmd.duty_right, b.brake, b.flags_left, b.flags_right,
                cmd.seq, c.finite)
        except (struct.error, TypeError) as err:
            self._local_error(f"cycle {self._cycles} at t={t_ns} ns not recordable: {err}")
            return
        self._ring.publish()
        self._cycles += 1

    def record_truth(self, truth: SampleTruth) -> None:
        """Record a simulated sample's truth (``/htv/truth``, logged at ``truth.t_ns``), a
        diagnostic: for :attr:`htv_hw.sim.vehicle.SimVehicle.on_sample`.  Never blocks; a
        value that cannot be packed is counted in :attr:`errors`."""
        at = self._claim(_TRUTH.size, _KIND_TRUTH, truth[0], True)
        if at < 0:
            return
        try:
            _TRUTH.pack_into(self._ring.buffer, at, _KIND_TRUTH, _TRUTH.size, self.drops, *truth)
        except (struct.error, TypeError) as err:
            self._local_error(f"truth at t={truth[0]!r} ns not recordable: {err}")
            return
        self._ring.publish()

    def record_event(self, t_ns: int, level: int, message: str, name: str, file: str = "", line: int = 0) -> None:
        """Record an event (Foxglove Log panel): ``level`` a :class:`~replay.log.format.LogLevel`
        (0–5), ``name`` the component that raised it (those of :data:`DIAGNOSTIC_SOURCES`
        make it a diagnostic), optionally the source ``file`` and ``line``; at ``t_ns``
        [ns].  Never blocks; a level outside 0–5 raises
        :class:`~htv_ctrl.errors.LogFormatError` (a programming error)."""
        if not 0 <= level <= 5:
            raise LogFormatError(f"event level must be 0..5 (foxglove.LogLevel), got {level!r}")
        texts = (_text(message, "message"), _text(name, "name"), _text(file, "file"))
        try:
            head = _EVENT.pack(_KIND_EVENT, _EVENT.size + sum(map(len, texts)), self.drops, t_ns, int(level),
                               max(int(line), 0), *map(len, texts))
        except (struct.error, TypeError, ValueError) as err:
            self._local_error(f"event at t={t_ns!r} ns not recordable: {err}")
            return
        self._put(head, texts, _KIND_EVENT, t_ns, name in DIAGNOSTIC_SOURCES)

    def record_supervisor(self, t_ns: int, mode: str, reason: str, flags: int) -> None:
        """Record the supervisor's state (``mode``, ``reason``, ``flags`` bits) at ``t_ns``
        [ns].  Never blocks."""
        texts = (_text(mode, "mode"), _text(reason, "reason"))
        try:
            head = _SUPERVISOR.pack(_KIND_SUPERVISOR, _SUPERVISOR.size + sum(map(len, texts)), self.drops, t_ns,
                                    int(flags), *map(len, texts))
        except (struct.error, TypeError, ValueError) as err:
            self._local_error(f"supervisor state at t={t_ns!r} ns not recordable: {err}")
            return
        self._put(head, texts, _KIND_SUPERVISOR, t_ns, False)

    def _put(self, head: bytes, texts: tuple[bytes, ...], kind: int, t_ns: int, diagnostic: bool) -> None:
        """A record of ``head`` and ``texts`` into the ring (or counted as lost)."""
        size = len(head) + sum(map(len, texts))
        at = self._claim(size, kind, t_ns, diagnostic)
        if at < 0:
            return
        self._ring.buffer[at:at + size] = head + b"".join(texts)
        self._ring.publish()

    def _claim(self, length: int, kind: int, t_ns: int, diagnostic: bool) -> int:
        """Room in the ring for a ``length``-byte record of ``kind`` at ``t_ns``: its offset,
        or -1 with the record counted — shed (a ``diagnostic``, beyond the headroom),
        dropped (a replay input, ring full) or an error (after :meth:`close`).  Waits for
        room only when ``lossless``."""
        if self._closed:
            self._local_error("log writer unreachable: the recorder is closed")
            return -1
        if self._shedding:  # diagnostics were shed: say so in the log once there is room again
            self._report_shedding(t_ns, None)
        keep = self._keep_free if diagnostic else 0
        at = self._ring.claim(length, keep)
        if at < 0 and self.lossless:
            at = self._wait_claim(length, keep, None)
        if at < 0:
            self._lost[kind] += 1
            if diagnostic:
                if not self._shedding:
                    self._shed_span[0] = t_ns
                self._shed_span[1] = t_ns
                self._shedding[kind] += 1
            else:
                self.drops += 1
        return at

    def _wait_claim(self, length: int, keep: int, deadline: float | None) -> int:
        """:meth:`SlotRing.claim`, looking again while the writer lives, until ``deadline``
        (``time.monotonic()``; None: no limit); -1 when no room came."""
        while self._proc.poll() is None and (deadline is None or time.monotonic() < deadline):
            time.sleep(WAIT_INTERVAL_S)
            at = self._ring.claim(length, keep)
            if at >= 0:
                return at
        return -1

    def _report_shedding(self, t_ns: int, deadline: float | None) -> None:
        """The event that says which diagnostics were shed and when, once the ring has
        room for diagnostics again (waiting for it until ``deadline``, when given)."""
        needed = self._keep_free + slots_for(_EVENT.size + _SHED_TEXT_BYTES)
        while self._ring.free_slots() < needed:
            if deadline is None or self._proc.poll() is not None or time.monotonic() >= deadline:
                return
            time.sleep(WAIT_INTERVAL_S)
        shed, (first, last) = dict(self._shedding), self._shed_span
        self._shedding.clear()  # first: the event's own record comes through _claim
        counts = ", ".join(f"{n} {_KIND_TOPICS[kind][0]}" for kind, n in sorted(shed.items()))
        self.record_event(t_ns, lf.LogLevel.WARNING,
                          f"recorder ring full: shed {counts} messages (diagnostics; the replay inputs kept "
                          f"the room) from t = {first / 1e9:.3f} s to {last / 1e9:.3f} s", "recorder")

    def _local_error(self, text: str, records: int = 1) -> None:
        self._local_errors += records
        self._local_last_error = text

    # -- status --------------------------------------------------------------------------
    def _read_status(self) -> bool:
        """Take in the status lines the writer has sent (non-blocking); False once the
        writer has closed its end."""
        if self._proc.stdout.closed:
            return False
        open_ = True
        while True:
            try:
                chunk = os.read(self._status_fd, 65536)
            except OSError:  # BlockingIOError: nothing more for now
                break
            if not chunk:
                open_ = False
                break
            self._status_buffer += chunk
        *lines, self._status_buffer = self._status_buffer.split(b"\n")
        for line in lines:
            try:
                self._writer_status.update(json.loads(line))
            except ValueError:
                self._local_error(f"log writer sent a garbled status line: {line[:80]!r}")
        if not open_ and not self._closed and not self._writer_gone:
            self._writer_gone = True
            self._local_error("log writer unreachable: it exited during the ride")
        return open_

    @property
    def errors(self) -> int:
        """Write errors so far [1]: failed writes in the writer, records the writer
        could not be reached for, and a writer that exited before :meth:`close`."""
        self._read_status()
        return self._writer_status["errors"] + self._local_errors

    @property
    def last_error(self) -> str:
        """The most recent write error, "" when there was none."""
        self._read_status()
        return self._local_last_error or self._writer_status["last_error"]

    @property
    def drops_by_channel(self) -> dict[str, int]:
        """Messages missing from the log so far, per channel [1]: replay inputs dropped
        (:attr:`drops`) and diagnostics shed; every channel a record kind feeds, zeros included."""
        return {topic: self._lost[kind] for kind, topics in _KIND_TOPICS.items() for topic in topics}

    @property
    def ring_peak(self) -> float:
        """The fullest the ring to the writer has been, as a share of its size [1]."""
        return self._ring.peak / self._ring.slots

    @property
    def messages_written(self) -> int:
        """MCAP messages the writer has written [1] (up to date after :meth:`close`)."""
        self._read_status()
        return self._writer_status["messages"]

    # -- closing -------------------------------------------------------------------------
    def close(self) -> None:
        """Give the writer the normal priority, report diagnostics still being shed, send
        the final drop count, let the writer take what the ring holds and finish the file
        (summary and indexes), wait for it.  Idempotent; never raises — problems land in
        :attr:`errors` / :attr:`last_error`."""
        if self._closed:
            return
        deadline = time.monotonic() + CLOSE_TIMEOUT_S
        if self._background:  # the ride is over: the backlog drains on any CPU time, not idle time only
            try:
                os.sched_setscheduler(self.writer_pid, os.SCHED_OTHER, os.sched_param(0))
            except (AttributeError, OSError):  # not Linux, or not allowed: the writer does it at the end
                pass
        if self._shedding:
            self._report_shedding(self._shed_span[1], deadline)
        at = self._ring.claim(_HEADER.size)
        if at < 0:
            at = self._wait_claim(_HEADER.size, 0, deadline)
        if at >= 0:
            _HEADER.pack_into(self._ring.buffer, at, _KIND_CLOSE, _HEADER.size, self.drops, 0)
            self._ring.publish()
        self._closed = True
        try:
            self._proc.stdin.close()  # the writer takes what the ring holds and finishes
        except OSError:
            pass
        finished = False
        while not finished and time.monotonic() < deadline:
            if select.select([self._status_fd], [], [], 0.1)[0]:
                finished = not self._read_status()
        if not finished:
            self._proc.kill()
            self._local_error(f"log writer did not finish within {CLOSE_TIMEOUT_S:g} s and was killed")
        self._proc.stdout.close()
        code = self._proc.wait()
        self._ring.close()
        if code != 0 and not self._local_last_error:
            self._local_error(f"log writer exited with status {code}")

    def __enter__(self) -> "Recorder":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _child_environment() -> dict:
    """The writer's environment: this one, with this checkout first on PYTHONPATH."""
    env = dict(os.environ)
    root = str(Path(__file__).resolve().parents[1])
    env["PYTHONPATH"] = os.pathsep.join([root, env["PYTHONPATH"]]) if env.get("PYTHONPATH") else root
    return env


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
    sample's with its checksum (:func:`replay.log.format.sample_checksum`)."""
    sample = {"t_ns": r.sample_t_ns, "seq": r.seq, "gyro": r.gyro, "tilt": r.tilt, "pot": r.pot,
              "battery": r.battery, "status": r.status, "samples_missed": r.samples_missed,
              "late_periods": r.late_periods, "stop_request": r.stop_request, "samples_dropped": r.samples_dropped}
    sample["crc"] = lf.sample_checksum(sample)
    return (
        (lf.TOPIC_SAMPLE, sample),
        (lf.TOPIC_MEASUREMENTS, {"gyro": {"value": r.gyro_value, "flags": r.gyro_flags},
                                 "tilt": {"value": r.tilt_value, "flags": r.tilt_flags},
                                 "pot": {"value": r.pot_value, "flags": r.pot_flags},
                                 "battery": {"value": r.battery_value, "flags": r.battery_flags}}),
        (lf.TOPIC_ESTIMATE, {"theta": r.theta, "omega": r.omega, "gyro_bias": r.gyro_bias, "nis": r.nis,
                             "delta": r.delta, "delta_dot": r.delta_dot, "accel_compensation": r.accel_compensation,
                             "observer_torque": r.observer_torque}),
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
        self.mcap.add_message(channel, log_time, lf.encode_message(message), log_time, sequence & 0xFFFFFFFF)
        self.messages += 1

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
        while end - pos >= _HEADER.size:
            kind, size, drops, t_ns = _HEADER.unpack_from(buffer, pos)
            if kind not in _FIXED_SIZE or size < _FIXED_SIZE[kind]:
                raise LogFormatError(f"log writer got a corrupt record (kind {kind}, size {size})")
            if end - pos < size:
                break
            if kind == _KIND_CLOSE:
                t_ns = self.last_t_ns
            self.note_drops(drops, t_ns)
            if kind == _KIND_CYCLE:
                r = _CycleRecord._make(_CYCLE.unpack_from(buffer, pos))
                for topic, message in _cycle_messages(r):
                    self.add(topic, t_ns, message, r.cycle)
            elif kind == _KIND_EVENT:
                r = _EventRecord._make(_EVENT.unpack_from(buffer, pos))
                texts = _split(buffer, pos + _EVENT.size, (r.message_len, r.name_len, r.file_len))
                self.add(lf.TOPIC_EVENTS, t_ns, {"timestamp": lf.foxglove_time(t_ns), "level": r.level,
                                                 "message": texts[0], "name": texts[1], "file": texts[2],
                                                 "line": r.line})
            elif kind == _KIND_TRUTH:
                r = _TruthRecord._make(_TRUTH.unpack_from(buffer, pos))
                self.add(lf.TOPIC_TRUTH, t_ns, {"t_ns": t_ns, **{name: getattr(r, name) for name, _ in _TRUTH_FIELDS}})
            elif kind == _KIND_SUPERVISOR:
                r = _SupervisorRecord._make(_SUPERVISOR.unpack_from(buffer, pos))
                mode, reason = _split(buffer, pos + _SUPERVISOR.size, (r.mode_len, r.reason_len))
                self.add(lf.TOPIC_SUPERVISOR, t_ns, {"mode": mode, "reason": reason, "flags": r.flags})
            else:
                self.closed_by_recorder = True
            self.last_t_ns = t_ns
            pos += size
        return pos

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

    def status(self, state: str) -> bytes:
        return (json.dumps({"state": state, "errors": self.sink.errors, "last_error": self.sink.last_error,
                            "messages": self.messages}) + "\n").encode()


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
    os.write(1, log.status("ready"))
    if background:  # from now on, only CPU time nothing else wants
        try:
            os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
        except (AttributeError, OSError):  # not Linux
            os.nice(19)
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
    os.set_blocking(1, True)
    _write_status(log.status("closed"))
    return 0
