"""The ride recorder: the control thread hands each cycle to a separate writer process.

Why a process.  A writer *thread* that encodes JSON holds the GIL, and a control thread
woken by its next sample then waits up to ``sys.getswitchinterval()`` (5 ms) for it — fifty
deadlines at 1 kHz.  So the control thread only packs one fixed-layout struct per cycle
(plain floats and ints; a simulated ride adds one per sample for ``/htv/truth``,
:meth:`Recorder.record_truth`) straight into a shared-memory ring of fixed-size slots
(:class:`replay.vehicle.ring.SlotRing`: lock-free, one producer and one consumer, no system call
and no allocation per record).  The ring holds :data:`DEFAULT_QUEUE_SIZE` cycles — two
minutes at 1 kHz — so a writer starved of CPU time for a minute loses nothing.  A child
process (``python -c`` running :func:`replay.log.writer.serve_writer`) takes the records out of the ring,
builds the JSON messages of :mod:`replay.format` and writes the MCAP file with the
``mcap`` package.  The control thread never waits.  The parent process runs no extra thread.

When the ring fills anyway.  Records are replay inputs or diagnostics.  Diagnostics are
the simulator's truth (``/htv/truth``), the checkpoints (``/htv/checkpoint``, the pipeline's
whole state once a second: a replay from cycle 0 does not need them, one restarting after
a gap of a recovered log does) and the events of :data:`DIAGNOSTIC_SOURCES` (the
ride loop's and the recorder's: deadline overruns, dropped samples, stop steps), which a
replay neither reads nor compares; everything else — the cycles (raw samples, commands
and all the pipeline computed), the supervisor's states and its events — is a replay
input.  Diagnostics may fill the ring only up to :data:`DIAGNOSTIC_HEADROOM` short of
full; beyond, they are shed (counted per channel) and the replay inputs keep the rest.
When space comes back, the recorder logs a WARNING event ``recorder ring full: shed …``
with the counts per channel and the time span.  A replay input that finds no room at all
is dropped and counted (:attr:`Recorder.drops`), and the writer logs the drop as an event
on the next record it gets; ``RideLoop(disarm_on_log_error=True)`` ends the ride on it.

Crash safety and write errors are the writer's (:mod:`replay.log.writer`): the file on disk
is always a prefix of the log, and nothing raises into the control thread — a write error
comes back over the writer's stdout as :attr:`Recorder.errors` and :attr:`Recorder.last_error`.
"""

from __future__ import annotations

import collections
import json
import os
import select
import stat
import struct
import subprocess
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING, NamedTuple

from htv_ctrl.errors import ConfigError, LogFormatError
from replay import format as lf
from replay.vehicle import checkpoint as cp
from replay.vehicle.records import (CHECKPOINT, CYCLE_SIZE, EVENT, HEADER, KIND_CHECKPOINT, KIND_CLOSE, KIND_CYCLE,
                                    KIND_EVENT, KIND_SUPERVISOR, KIND_TOPICS, KIND_TRUTH, LARGEST_RECORD,
                                    SHED_TEXT_BYTES, SUPERVISOR, TRUTH, pack_cycle_into, text)
from replay.vehicle.ring import SlotRing, slots_for

if TYPE_CHECKING:  # the writer process imports this module: keep it light
    from htv_hw.hal import Sample
    from htv_hw.sim.vehicle import SampleTruth
    from replay.vehicle.pipeline import PipelineOutput, PipelineState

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
    leave a log that replays cycle for cycle; never on a vehicle.  ``live`` = (host, port)
    makes the writer serve every message it writes over the Foxglove WebSocket protocol
    as well (:class:`replay.log.live.LiveServer`, on the writer's CPU time: the control thread
    does nothing more); the port it serves is :attr:`live_port`.

    Every error a caller can cause before the ride — a directory, an existing file
    without ``force``, an unwritable path, a disk that takes no header — raises
    :class:`~htv_ctrl.errors.ConfigError` here, before any motor is armed.  After that,
    nothing the recorder does raises into the caller: ``record_*`` are meant for the
    control thread (one producer) and never block.
    """

    def __init__(self, path, metadata: dict, queue_size: int = DEFAULT_QUEUE_SIZE, force: bool = False,
                 background: bool = True, lossless: bool = False, live: tuple[str, int] | None = None) -> None:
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
        self._checkpoint_layouts: dict[tuple, tuple[struct.Struct, bytes]] = {}  # by the state's types
        self._closed = False
        self._writer_gone = False
        # at least twice the largest record: one that must start past a padded end fits an empty ring
        slots = max(queue_size * slots_for(CYCLE_SIZE), 2 * slots_for(LARGEST_RECORD))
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
                [sys.executable, "-P", "-c", "import sys; from replay.log.writer import serve_writer; "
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
        setup = json.dumps({"metadata": records, "live": list(live) if live else None}).encode()
        try:
            self._proc.stdin.write(struct.pack("<I", len(setup)) + setup)
            self._proc.stdin.flush()
            ready = self._wait_ready()
        except (OSError, LogFormatError) as err:
            self._abort(created)
            raise ConfigError(f"cannot write ride log {self.path}: {err}") from None
        if ready.get("state") == "live failed":
            self._abort(created)
            raise ConfigError(ready.get("last_error"))
        if ready.get("state") != "ready":
            self._abort(created)
            raise ConfigError(f"cannot write ride log {self.path}: {ready.get('last_error') or 'writer failed'}")
        #: the port the live view is served on (None without ``live``)
        self.live_port: int | None = ready.get("live_port")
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
        at = self._claim(CYCLE_SIZE, KIND_CYCLE, t_ns, False)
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
            pack_cycle_into(
                self._ring.buffer, at, KIND_CYCLE, CYCLE_SIZE, self.drops, t_ns, self._cycles,
                timing.arrival_ns, timing.written_ns, timing.period_ns, timing.overrun,
                sample.t_ns, sample.seq, sample.gyro, sample.tilt, sample.pot, sample.battery, sample.status,
                samples_missed, late_periods, stop_request, samples_dropped, r.gyro.value, r.gyro.flags, r.tilt.value, r.tilt.flags, r.pot.value, r.pot.flags,
                r.battery.value, r.battery.flags,
                c.theta, c.omega, c.gyro_bias, c.nis, c.delta, c.delta_dot, ctl.accel, ctl.observer.torque,
                p.kp_hat, p.kd_hat, p.k_robust, c.s_pitch, y.kp_hat, y.kd_hat, y.k_robust, c.s_yaw,
                p.t, y.t, c.theta_ref, out.decision.engaged, c.steering, c.c_theta, c.c_delta, c.c_left, c.c_right, c.omega_left, c.omega_right,
                c.duty_left, c.duty_right, cmd.duty_left, cmd.duty_right, b.brake, b.flags_left, b.flags_right,
                cmd.seq, c.finite, sample.wheel_left, sample.wheel_right, r.wheel_left.value, r.wheel_left.flags,
                r.wheel_right.value, r.wheel_right.flags, out.decision.speed)
        except (struct.error, TypeError) as err:
            self._local_error(f"cycle {self._cycles} at t={t_ns} ns not recordable: {err}")
            return
        self._ring.publish()
        self._cycles += 1

    def record_truth(self, truth: SampleTruth) -> None:
        """Record a simulated sample's truth (``/htv/truth``, logged at ``truth.t_ns``), a
        diagnostic: for :attr:`htv_hw.sim.vehicle.SimVehicle.on_sample`.  Never blocks; a
        value that cannot be packed is counted in :attr:`errors`."""
        at = self._claim(TRUTH.size, KIND_TRUTH, truth[0], True)
        if at < 0:
            return
        try:
            TRUTH.pack_into(self._ring.buffer, at, KIND_TRUTH, TRUTH.size, self.drops, *truth)
        except (struct.error, TypeError) as err:
            self._local_error(f"truth at t={truth[0]!r} ns not recordable: {err}")
            return
        self._ring.publish()

    def record_checkpoint(self, t_ns: int, state: PipelineState, loop: cp.LoopState) -> None:
        """Record a checkpoint (``/htv/checkpoint``, :mod:`replay.vehicle.checkpoint`): ``state``, the
        pipeline state the next cycle recorded (:meth:`record_cycle`) starts from, and
        ``loop``, the ride loop's carried state; at ``t_ns`` [ns].  A diagnostic, shed
        first when the ring is full: the cycles hold everything a replay from cycle 0
        needs.  The state's layout is worked out once per combination of types, so a
        checkpoint costs the caller the walk over the state and one copy (see
        docs/log-format.md).  Never blocks; a state that cannot be packed is counted in
        :attr:`errors`."""
        values: list = []
        types: list = []
        cp.flat_values(state, values, types)
        key = tuple(types)
        packing = self._checkpoint_layouts.get(key)
        if packing is None:
            try:
                paths, codes = cp.layout(state)
            except cp.CheckpointMismatch as err:
                self._local_error(f"checkpoint at t={t_ns!r} ns not recordable: {err}")
                return
            packing = self._checkpoint_layouts[key] = (struct.Struct("<" + codes),
                                                       json.dumps([paths, codes]).encode())
        leaves, layout = packing
        size = CHECKPOINT.size + len(layout) + leaves.size
        at = self._claim(size, KIND_CHECKPOINT, t_ns, True)
        if at < 0:
            return
        previous_seq, best_ns, last_t_ns = loop
        known = int(previous_seq is not None) | int(best_ns is not None) << 1
        buffer, after = self._ring.buffer, at + CHECKPOINT.size
        try:
            CHECKPOINT.pack_into(buffer, at, KIND_CHECKPOINT, size, self.drops, t_ns, self._cycles,
                                  previous_seq or 0, best_ns or 0, last_t_ns, known, len(layout), leaves.size)
            buffer[after:after + len(layout)] = layout
            leaves.pack_into(buffer, after + len(layout), *values)
        except (struct.error, TypeError, ValueError) as err:
            self._local_error(f"checkpoint at t={t_ns!r} ns not recordable: {err}")
            return
        self._ring.publish()

    def record_event(self, t_ns: int, level: int, message: str, name: str, file: str = "", line: int = 0) -> None:
        """Record an event (Foxglove Log panel): ``level`` a :class:`~replay.format.LogLevel`
        (0–5), ``name`` the component that raised it (those of :data:`DIAGNOSTIC_SOURCES`
        make it a diagnostic), optionally the source ``file`` and ``line``; at ``t_ns``
        [ns].  Never blocks; a level outside 0–5 raises
        :class:`~htv_ctrl.errors.LogFormatError` (a programming error)."""
        if not 0 <= level <= 5:
            raise LogFormatError(f"event level must be 0..5 (foxglove.LogLevel), got {level!r}")
        texts = (text(message, "message"), text(name, "name"), text(file, "file"))
        try:
            head = EVENT.pack(KIND_EVENT, EVENT.size + sum(map(len, texts)), self.drops, t_ns, int(level),
                               max(int(line), 0), *map(len, texts))
        except (struct.error, TypeError, ValueError) as err:
            self._local_error(f"event at t={t_ns!r} ns not recordable: {err}")
            return
        self._put(head, texts, KIND_EVENT, t_ns, name in DIAGNOSTIC_SOURCES)

    def record_supervisor(self, t_ns: int, mode: str, reason: str, flags: int) -> None:
        """Record the supervisor's state (``mode``, ``reason``, ``flags`` bits) at ``t_ns``
        [ns].  Never blocks."""
        texts = (text(mode, "mode"), text(reason, "reason"))
        try:
            head = SUPERVISOR.pack(KIND_SUPERVISOR, SUPERVISOR.size + sum(map(len, texts)), self.drops, t_ns,
                                    int(flags), *map(len, texts))
        except (struct.error, TypeError, ValueError) as err:
            self._local_error(f"supervisor state at t={t_ns!r} ns not recordable: {err}")
            return
        self._put(head, texts, KIND_SUPERVISOR, t_ns, False)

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
        room only when ``lossless`` and the record can fit at all (a checkpoint larger than a
        tiny ring is shed)."""
        if self._closed:
            self._local_error("log writer unreachable: the recorder is closed")
            return -1
        if self._shedding:  # diagnostics were shed: say so in the log once there is room again
            self._report_shedding(t_ns, None)
        keep = self._keep_free if diagnostic else 0
        at = self._ring.claim(length, keep)
        if at < 0 and self.lossless and slots_for(length) + keep <= self._ring.slots:  # else room never comes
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
        needed = self._keep_free + slots_for(EVENT.size + SHED_TEXT_BYTES)
        while self._ring.free_slots() < needed:
            if deadline is None or self._proc.poll() is not None or time.monotonic() >= deadline:
                return
            time.sleep(WAIT_INTERVAL_S)
        shed, (first, last) = dict(self._shedding), self._shed_span
        self._shedding.clear()  # first: the event's own record comes through _claim
        counts = ", ".join(f"{n} {KIND_TOPICS[kind][0]}" for kind, n in sorted(shed.items()))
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
        return {topic: self._lost[kind] for kind, topics in KIND_TOPICS.items() for topic in topics}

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
        at = self._ring.claim(HEADER.size)
        if at < 0:
            at = self._wait_claim(HEADER.size, 0, deadline)
        if at >= 0:
            HEADER.pack_into(self._ring.buffer, at, KIND_CLOSE, HEADER.size, self.drops, 0)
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
    root = str(Path(__file__).resolve().parents[2])  # replay/vehicle/ → the checkout
    env["PYTHONPATH"] = os.pathsep.join([root, env["PYTHONPATH"]]) if env.get("PYTHONPATH") else root
    return env


