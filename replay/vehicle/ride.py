"""The real-time ride loop: a HAL, the pipeline, the paper's step order, deadlines, the log.

Each cycle: read a Sample (Step 1; the HAL's ``read`` blocks until it arrives, so the
loop runs at the vehicle's sample rate — Step 6) → compute the command (Steps 2–4, the
pipeline's ``output``) → write it to the HAL → adapt (Step 5, ``advance``) → log (the
recorder only queues; it never blocks).  The paper's timing rule is checked on every
cycle: the time from the sample's arrival to the PWM command being written must stay
within 10 % of the sample period; cycles beyond it are overruns, counted and logged.

The pipeline's inputs besides each sample are counted here and logged with it, so a
replay reproduces every decision: ``samples_missed`` (the GAP count of the sequence
rule, :mod:`htv_hw.sequence`; a duplicated or late sample is dropped before the pipeline,
counted and logged as an event), ``late_periods`` (how stale the sample is, from its
microcontroller timestamp against the host's arrival clock: :class:`Lateness`) and
``stop_request`` (:class:`~htv_ctrl.supervisor.StopRequest`).  The host clock is otherwise
read only to measure the loop itself (latency, deadline overruns).

How a ride ends (the summary's ``stop``, :data:`STOPS`): when the requested time is over
(``RIDE_END``) or on :meth:`RideLoop.stop` (Ctrl-C / SIGTERM: ``OPERATOR``) the loop keeps
riding, passing the request to the pipeline every cycle, until the supervisor has brought
the vehicle to rest and disarmed (its decision not engaged, mode DISARMED: ``completed`` /
``operator``) or until ``stop_timeout_s`` of samples have passed (``cut``); a ride whose
time is over with the motors never engaged — the supervisor never found the vehicle
upright and still — is ``never armed``, not ``completed`` (a fault, with the last pitch
estimate: nothing was ridden); a second
:meth:`RideLoop.stop` cuts at once (``cut``).  A fall (``fallen``), a lost sample stream
or a failed link (``link lost``) and, with ``disarm_on_log_error``, an unwritable log or
one that lost a replay input (``log error``) end it at once.  The motors are stopped (zero duty, brake, disarmed) in
every case before the caller closes the log.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Callable

from htv_ctrl.errors import ConfigError, DeviceFault, TransportError
from htv_ctrl.supervisor import Fault, Mode, StopRequest
from htv_hw.hal import Hal, Sample, Status
from htv_hw.sequence import SequenceTracker, Step
from replay.vehicle.checkpoint import LoopState
from replay.vehicle.pipeline import Pipeline, PipelineOutput, PipelineState
from replay.vehicle.recorder import CycleTiming, Recorder

DEADLINE_FRACTION = 0.1  # §4.3: control output within 10 % of the sampling interval
#: how long a controlled stop may take before the loop cuts the motors [s of samples]
DEFAULT_STOP_TIMEOUT_S = 15.0
#: how often the recorder gets the pipeline's whole state (/htv/checkpoint), besides cycle 0 [s of samples]
DEFAULT_CHECKPOINT_INTERVAL_S = 1.0
#: the largest rate mismatch of the microcontroller's clock against the host's that
#: :class:`Lateness` follows without reading it as lateness: 100 ppm (crystals are 20–50 ppm)
CLOCK_DRIFT_PPM = 100
#: how a ride ended (the summary's ``stop``): a controlled stop completed after the ride
#: time / after an operator's stop, the motors cut (stop not complete in time, or a second
#: stop request), a fall, a lost sample stream or link, an unwritable log (--on-log-error disarm),
#: the supervisor's own stop: its safety shutdown (or the device's fallback) brought the
#: vehicle to rest and disarmed it before the ride time was over, and a ride time over with
#: the motors never engaged
STOPS = ("completed", "operator", "cut", "fallen", "link lost", "log error", "shutdown", "never armed")
_DROPPED_AS = {Step.DUPLICATE: "a duplicate of", Step.LATE: "behind"}
_FALLBACK = int(Status.FALLBACK)
#: modes from which DISARMED means the supervisor stopped the vehicle at rest
_STOPPING = frozenset((Mode.SAFETY_SHUTDOWN, Mode.DEVICE_FALLBACK))


class Lateness:
    """How many sample periods late each sample arrives, from the microcontroller's
    timestamps ``t_ns`` against the host's arrival clock.

    The offset arrival − t_ns of a sample is the link's fixed latency plus how late this
    one is; the smallest offset seen so far is the fixed latency, so
    ``late_periods = ⌊(offset − smallest) / T⌋`` (T the sample period [ns]).  A stalled
    stream's burst arrives with offsets the stall larger: its samples read as late, by
    fewer periods one after the other, until the stream is live again (0).  The smallest
    offset may rise by :data:`CLOCK_DRIFT_PPM` of the elapsed device time, so a device
    clock slower than the host's is not read as ever more lateness; a timestamp that goes
    backwards (a restarted microcontroller) starts the measurement again."""

    __slots__ = ("period_ns", "_best_ns", "_last_t_ns")

    def __init__(self, period_ns: int) -> None:
        self.period_ns = period_ns
        self._best_ns: int | None = None
        self._last_t_ns = 0

    def late_periods(self, t_ns: int, arrival_ns: int) -> int:
        """Periods the sample stamped ``t_ns`` [ns, device clock] that arrived at
        ``arrival_ns`` [ns, host clock] is late (≥ 0)."""
        offset = arrival_ns - t_ns
        if self._best_ns is None or t_ns < self._last_t_ns:
            best = offset
        else:
            best = min(self._best_ns + (t_ns - self._last_t_ns) * CLOCK_DRIFT_PPM // 1_000_000, offset)
        self._best_ns, self._last_t_ns = best, t_ns
        return (offset - best) // self.period_ns

    def carried(self) -> tuple[int | None, int]:
        """What the measurement carries to the next sample: the smallest offset so far
        [ns] (None before the first sample) and the last timestamp [ns]."""
        return self._best_ns, self._last_t_ns

    def resume(self, best_ns: int | None, last_t_ns: int) -> None:
        """Go on from what :meth:`carried` gave (a replay restarting at a checkpoint)."""
        self._best_ns, self._last_t_ns = best_ns, last_t_ns


def percentile_us(sorted_ns: list[int], q: float) -> float:
    """The ``q``-quantile (0..1) of sorted nanosecond values, in microseconds."""
    if not sorted_ns:
        return 0.0
    return sorted_ns[min(len(sorted_ns) - 1, int(q * len(sorted_ns)))] / 1000.0


@dataclass
class RideStats:
    """Running statistics of a ride, from the controller's own estimates (so they are
    the same on every backend): pitch θ̂ and the handlebar yaw error δ; and the loop's
    latencies [ns]."""

    cycles: int = 0
    max_abs_pitch: float = 0.0
    sum_sq_pitch: float = 0.0
    sum_sq_yaw: float = 0.0
    overruns: int = 0
    samples_missed: int = 0
    max_late_periods: int = 0
    stop_cycles: int = 0     # cycles ridden with a stop request
    latencies_ns: list[int] = field(default_factory=list)
    record_ns: list[int] = field(default_factory=list)   # the recorder's cost on this thread
    faults: list[str] = field(default_factory=list)
    events: int = 0          # supervisor events (overruns are counted apart)
    mode: str = ""
    stopped_early: bool = False
    stop: str = ""           # how the ride ended: one of STOPS

    def add(self, out: PipelineOutput, latency_ns: int, overrun: bool) -> None:
        """Account one cycle."""
        self.cycles += 1
        theta = out.cycle.theta
        if math.isfinite(theta):
            self.max_abs_pitch = max(self.max_abs_pitch, abs(theta))
            self.sum_sq_pitch += theta * theta
        self.sum_sq_yaw += out.cycle.delta * out.cycle.delta
        self.latencies_ns.append(latency_ns)
        self.overruns += overrun

    def summary(self, hal: Hal, sequence: SequenceTracker, rate_hz: float, recorder: Recorder | None) -> dict:
        """The ride summary (degrees and microseconds where a person reads them);
        ``sequence`` the loop's own count of the samples it received."""
        n = max(self.cycles, 1)
        lat = sorted(self.latencies_ns)
        return {
            "cycles": self.cycles,
            "duration_s": self.cycles / rate_hz,
            "max_abs_pitch_deg": math.degrees(self.max_abs_pitch),
            "rms_pitch_deg": math.degrees(math.sqrt(self.sum_sq_pitch / n)),
            "yaw_rms_error_deg": math.degrees(math.sqrt(self.sum_sq_yaw / n)),
            "frames_ok": hal.stats.frames_ok,
            "frames_bad": hal.stats.frames_bad,
            "frames_lost": hal.stats.frames_lost,
            "resyncs": hal.stats.resyncs,
            "samples_missed": self.samples_missed,
            "samples_duplicated": sequence.stats.duplicates,
            "samples_late": sequence.stats.late,
            "sequence_restarts": sequence.stats.restarts,
            "max_late_periods": self.max_late_periods,
            "deadline_us": DEADLINE_FRACTION * 1e6 / rate_hz,
            "latency_us": {"p50": percentile_us(lat, 0.5), "p99": percentile_us(lat, 0.99),
                           "p999": percentile_us(lat, 0.999), "max": lat[-1] / 1000.0 if lat else 0.0},
            "overruns": self.overruns,
            "recorder_us": {"mean": sum(self.record_ns) / len(self.record_ns) / 1000.0 if self.record_ns else 0.0,
                            "p99": percentile_us(sorted(self.record_ns), 0.99)},
            "drops": recorder.drops if recorder is not None else 0,
            "log_errors": recorder.errors if recorder is not None else 0,
            "events": self.events,
            "final_mode": self.mode,
            "stopped_early": self.stopped_early,
            "stop": self.stop,
            "stop_cycles": self.stop_cycles,
            "faults": list(self.faults),
        }


class RideLoop:
    """Ride ``hal`` with ``pipeline``; optionally log to ``recorder`` and report a status
    line (``status(text)``) every ``status_interval_s`` of wall time.

    ``disarm_on_log_error``: end the ride (motors stopped) when the log cannot be
    written or has lost a replay input (the recorder's ring full: :attr:`Recorder.drops`;
    shed diagnostics do not count); by default either is an event and the ride goes on.
    ``read_timeout_s``: when no sample arrives for this long the ride ends as a lost
    stream (default 0.5 s); the motors are stopped long before, after the supervisor's
    ``stream_lost_periods`` (see :meth:`_await_sample`).  ``stop_timeout_s``: the longest
    controlled stop [s of samples] before the motors are cut (module docstring).
    ``first_read_timeout_s``: how long to wait for the very first sample, before anything
    is armed (default ``read_timeout_s``; longer lets the host start before the device).
    ``checkpoint_interval_s``: with a recorder, the pipeline's whole state goes into the
    log at cycle 0 and every this many seconds of samples (:meth:`Recorder.record_checkpoint`),
    so a replay can restart after a gap in a recovered log."""

    def __init__(self, hal: Hal, pipeline: Pipeline, recorder: Recorder | None = None,
                 status: Callable[[str], None] | None = None, status_interval_s: float = 1.0,
                 read_timeout_s: float | None = None,
                 on_cycle: Callable[[int, PipelineOutput], None] | None = None,
                 disarm_on_log_error: bool = False, stop_timeout_s: float = DEFAULT_STOP_TIMEOUT_S,
                 first_read_timeout_s: float | None = None,
                 checkpoint_interval_s: float = DEFAULT_CHECKPOINT_INTERVAL_S) -> None:
        rate = pipeline.config.rate_hz
        if abs(hal.rate_hz - rate) > 1e-9 * rate:
            raise ConfigError(f"the backend samples at {hal.rate_hz:g} Hz but the controller is configured for "
                              f"{rate:g} Hz (rate_hz)")
        if not (math.isfinite(stop_timeout_s) and stop_timeout_s >= 0.0):
            raise ConfigError(f"the stop time must be a finite number of seconds >= 0, got {stop_timeout_s!r}")
        if not (math.isfinite(checkpoint_interval_s) and checkpoint_interval_s > 0.0):
            raise ConfigError(f"the checkpoint interval must be a finite number of seconds > 0, got "
                              f"{checkpoint_interval_s!r}")
        self.hal = hal
        self.pipeline = pipeline
        self.recorder = recorder
        self.status = status
        self.status_interval_ns = int(status_interval_s * 1e9)
        self.read_timeout_s = read_timeout_s if read_timeout_s is not None else 0.5
        self.first_read_timeout_s = first_read_timeout_s if first_read_timeout_s is not None else self.read_timeout_s
        self._lost_after_s = pipeline.config.supervisor.stream_lost_periods / rate
        self.on_cycle = on_cycle
        self.disarm_on_log_error = disarm_on_log_error
        self.stop_timeout_s = stop_timeout_s
        #: cycles from one checkpoint to the next [1]
        self.checkpoint_every = max(1, round(checkpoint_interval_s * rate))
        self.deadline_ns = int(DEADLINE_FRACTION * 1e9 / rate)
        self.stats = RideStats()
        self.sequence = SequenceTracker()
        self.lateness = Lateness(round(1e9 / rate))
        self._stop_calls = 0

    def stop(self) -> None:
        """Ask for a controlled stop; called again, cut the motors at once (safe to call
        from a signal handler: it only counts)."""
        self._stop_calls += 1

    def _event(self, t_ns: int, level: int, message: str, name: str) -> None:
        if self.recorder is not None:
            self.recorder.record_event(t_ns, level, message, name)

    def _never_armed(self, duration_s: float, out: PipelineOutput) -> str:
        """Why a ride's time ran out with the motors never engaged: the arming rule and the
        last estimate (a never-armed ride is a fault, not a completed ride)."""
        c = self.pipeline.config.supervisor
        faults = Fault(out.supervisor_state.faults)
        return (f"never armed: not upright and still (|pitch| < {math.degrees(c.arm_pitch):g} deg, |pitch rate| < "
                f"{math.degrees(c.arm_rate):g} deg/s, no fault) for {c.arm_s:g} s in the ride's {duration_s:g} s; "
                f"at the end pitch {math.degrees(out.cycle.theta):.1f} deg, pitch rate "
                f"{math.degrees(out.cycle.omega):.1f} deg/s" + (f", faults {faults.name}" if faults else ""))

    def _log_decision(self, t_ns: int, out: PipelineOutput, previous_mode) -> None:
        decision = out.decision
        self.stats.events += len(decision.events)
        for event in decision.events:
            self._event(t_ns, int(event.level), event.message, event.name)
        if decision.mode != previous_mode and self.recorder is not None:
            self.recorder.record_supervisor(t_ns, decision.mode.name, decision.events[-1].message
                                            if decision.events else "", out.supervisor_state.faults)

    def _await_sample(self, last: Sample):
        """The next sample.  When none comes for ``stream_lost_periods`` the loop logs an
        event and goes on waiting, writing nothing: the microcontroller's command
        watchdog hands the motors to its fallback law (docs/protocol.md), which keeps the
        rider upright and brings the vehicle to rest — a brake from the host would drop
        them.  The pipeline sees the gap in the next sample's sequence number, so a replay
        decides the same; after ``read_timeout_s`` the link counts as lost (TransportError)."""
        try:
            return self.hal.read(self._lost_after_s)
        except TransportError as err:
            first_error = err
        self._event(last.t_ns, 4, f"sample stream lost: no sample for {self._lost_after_s * 1000:.0f} ms "
                                  "after this one; the device's watchdog and fallback have the motors", "loop")
        deadline = time.monotonic() + self.read_timeout_s
        while time.monotonic() < deadline and self._stop_calls < 2:
            try:
                return self.hal.read(min(self._lost_after_s, max(deadline - time.monotonic(), 1e-3)))
            except TransportError as err:
                first_error = err
        raise TransportError(f"sample stream lost: no sample for {self.read_timeout_s:g} s after sequence number "
                             f"{last.seq} (the backend: {first_error})")

    def _next_sample(self, last: Sample, clock: Callable[[], int]) -> tuple[Sample, int, int, int]:
        """The next sample the sequence rule accepts, its arrival [ns, host clock], the
        samples missed before it and the samples dropped (duplicates, late ones) while
        waiting for it, each dropped one logged as an event."""
        dropped = 0
        while True:
            sample = self._await_sample(last)
            arrival = clock()
            previous = self.sequence.last
            c = self.sequence.step(sample.seq)
            if c.accepted:
                if c.step is Step.RESTART:
                    self._event(sample.t_ns, 3, f"sample sequence restarted: {previous} -> {sample.seq} "
                                                "(the device's counter); no samples counted missing", "loop")
                return sample, arrival, c.missed, dropped
            dropped += 1
            self._event(sample.t_ns, 3, f"sample seq {sample.seq} dropped: {_DROPPED_AS[c.step]} the last "
                                        f"accepted one ({previous})", "loop")

    def _status_line(self, started_ns: int, now_ns: int, worst_ns: int, out: PipelineOutput) -> str:
        s = self.stats
        elapsed = (now_ns - started_ns) / 1e9
        worst = worst_ns / 1000.0
        drops = self.recorder.drops if self.recorder is not None else 0
        return (f"t {elapsed:7.1f} s  loop {s.cycles / max(elapsed, 1e-9):6.1f} Hz  worst {worst:7.1f} us  "
                f"overruns {s.overruns}  faults {len(s.faults)}  drops {drops}  {out.decision.mode.name}")

    def _stop_request(self, request: StopRequest, ride_over: bool, t_ns: int) -> StopRequest:
        """This cycle's stop request: an operator's stop (:meth:`stop`) outranks the end
        of the ride time; each new request is logged as an event."""
        wanted = (StopRequest.OPERATOR if self._stop_calls else StopRequest.RIDE_END if ride_over
                  else StopRequest.NONE)
        if wanted > request:
            why = "operator stop (Ctrl-C / SIGTERM)" if wanted == StopRequest.OPERATOR else "ride time over"
            self._event(t_ns, 2, f"ride end requested: {why}; controlled stop, at most "
                                 f"{self.stop_timeout_s:g} s", "loop")
            return wanted
        return request

    def run(self, duration_s: float) -> dict:
        """Ride for ``duration_s`` seconds of samples (or until stopped), then stop under
        control (module docstring); the summary."""
        hal, pipeline, stats = self.hal, self.pipeline, self.stats
        rate = pipeline.config.rate_hz
        cycles = int(round(duration_s * rate))
        stop_limit = int(round(self.stop_timeout_s * rate))
        clock = hal.clock_ns            # the link's clock: wall time, or a simulation's own
        request = StopRequest.NONE
        stop = ""
        try:
            sample = hal.read(self.first_read_timeout_s)   # the first sample may take its time
            arrival = clock()
            self.sequence.step(sample.seq)
            started = last_status = arrival
            previous_arrival = 0
            state: PipelineState = pipeline.initial_state(sample)
            missed = dropped = 0
            previous_seq = None  # the previous cycle's sample's, for a checkpoint
            mode = None
            worst = 0
            armed_once = False
            hal.arm()
            while True:
                request = self._stop_request(request, stats.cycles >= cycles, sample.t_ns)
                if request:
                    if self._stop_calls >= 2:
                        self._event(sample.t_ns, 4, "controlled stop cut short: a second stop request; "
                                                    "motors off with brake", "loop")
                        stop = "cut"
                        break
                    if stats.stop_cycles >= stop_limit:
                        self._event(sample.t_ns, 4, f"controlled stop cut short: not at rest and disarmed after "
                                                    f"{self.stop_timeout_s:g} s; motors off with brake", "loop")
                        stop = "cut"
                        break
                    stats.stop_cycles += 1
                stats.samples_missed += missed
                checkpoint = self.recorder is not None and stats.cycles % self.checkpoint_every == 0
                if checkpoint:  # what this cycle starts from; recorded after the command is written
                    before, carried = state, LoopState(previous_seq, *self.lateness.carried())
                late = self.lateness.late_periods(sample.t_ns, arrival)
                stats.max_late_periods = max(stats.max_late_periods, late)
                out = pipeline.output(state, sample, missed, late, request)
                hal.write(out.command)
                written = clock()
                state = pipeline.advance(state, out)
                latency = written - arrival
                overrun = latency > self.deadline_ns
                stats.add(out, latency, overrun)
                armed_once = armed_once or out.decision.engaged
                worst = max(worst, latency)
                timing = CycleTiming(arrival, written, arrival - previous_arrival if previous_arrival else 0,
                                     overrun)
                if self.recorder is not None:
                    started_ns = time.perf_counter_ns()   # the recorder's real cost on this thread
                    if checkpoint:
                        self.recorder.record_checkpoint(sample.t_ns, before, carried)
                    self.recorder.record_cycle(sample.t_ns, sample, out, timing, state, missed, late, request,
                                               dropped)
                    stats.record_ns.append(time.perf_counter_ns() - started_ns)
                previous_mode = mode
                if out.decision.events or out.decision.mode != mode:
                    self._log_decision(sample.t_ns, out, mode)
                    mode = out.decision.mode
                if mode == Mode.RUNNING and previous_mode == Mode.ARMING and sample.status & _FALLBACK:
                    hal.arm()   # the handover: the device gives the motors back on ARM, then a command
                    self._event(sample.t_ns, 2, "taking the motors back from the device's fallback (ARM)", "loop")
                if overrun:
                    self._event(sample.t_ns, 3, f"deadline overrun: {latency / 1000:.0f} us > "
                                                f"{self.deadline_ns / 1000:.0f} us", "loop")
                if self.on_cycle is not None:
                    self.on_cycle(sample.t_ns, out)
                if mode == Mode.FALLEN:
                    stats.faults.append(f"fallen: |pitch| {math.degrees(abs(out.cycle.theta)):.1f} deg at cycle "
                                        f"{stats.cycles}")
                    stop = "fallen"
                    break
                at_rest = mode == Mode.DISARMED and not out.decision.engaged
                if at_rest and previous_mode in _STOPPING and not request:
                    # the supervisor's shutdown (or the device's fallback) ended the ride at rest
                    self._event(sample.t_ns, 2, "ride over: the supervisor brought the vehicle to rest and "
                                                "disarmed", "loop")
                    stop = "shutdown"
                    break
                if at_rest and (request or stats.cycles >= cycles) and not armed_once and \
                        request != StopRequest.OPERATOR:
                    why = self._never_armed(duration_s, out)
                    self._event(sample.t_ns, 4, why, "loop")
                    stats.faults.append(why)
                    stop = "never armed"
                    break
                if at_rest and (request or stats.cycles >= cycles):
                    # a vehicle at rest and disarmed when the ride time is over needs no stop cycles
                    self._event(sample.t_ns, 2, f"controlled stop complete: at rest and disarmed after "
                                                f"{stats.stop_cycles / rate:g} s", "loop")
                    stop = "operator" if request == StopRequest.OPERATOR else "completed"
                    break
                if written - last_status >= self.status_interval_ns:
                    if self.status is not None:
                        self.status(self._status_line(started, written, worst, out))
                    last_status, worst = written, 0
                    if self.disarm_on_log_error and self.recorder is not None and (
                            self.recorder.errors or self.recorder.drops):
                        stats.faults.append(f"log write failed: {self.recorder.last_error}" if self.recorder.errors
                                            else f"log incomplete: {self.recorder.drops} replay records dropped "
                                                 "(the recorder's ring was full)")
                        stop = "log error"
                        break
                previous_arrival, previous_seq = arrival, sample.seq
                sample, arrival, missed, dropped = self._next_sample(sample, clock)
            stats.mode = mode.name if mode is not None else ""
        except (TransportError, DeviceFault) as err:
            stats.faults.append(f"{type(err).__name__}: {err}")
            stop = "link lost"
        finally:
            hal.safe_stop()
        stats.stopped_early = self._stop_calls > 0
        stats.stop = stop
        return stats.summary(hal, self.sequence, rate, self.recorder)


def ride(hal: Hal, pipeline: Pipeline, duration_s: float,
         on_cycle: Callable[[int, PipelineOutput], None] | None = None,
         read_timeout_s: float | None = None, recorder: Recorder | None = None,
         stop_timeout_s: float = DEFAULT_STOP_TIMEOUT_S) -> dict:
    """Ride ``hal`` with ``pipeline`` for ``duration_s`` seconds of samples, then stop
    under control; returns the summary (see :class:`RideLoop`)."""
    return RideLoop(hal, pipeline, recorder, read_timeout_s=read_timeout_s, on_cycle=on_cycle,
                    stop_timeout_s=stop_timeout_s).run(duration_s)
