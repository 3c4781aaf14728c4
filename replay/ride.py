"""The real-time ride loop: a HAL, the pipeline, the paper's step order, deadlines, the log.

Each cycle: read a Sample (Step 1; the HAL's ``read`` blocks until it arrives, so the
loop runs at the vehicle's sample rate — Step 6) → compute the command (Steps 2–4, the
pipeline's ``output``) → write it to the HAL → adapt (Step 5, ``advance``) → log (the
recorder only queues; it never blocks).  The paper's timing rule is checked on every
cycle: the time from the sample's arrival to the PWM command being written must stay
within 10 % of the sample period; cycles beyond it are overruns, counted and logged.

The loop reads the host clock only to measure itself; nothing it measures goes back
into the pipeline, whose inputs are the samples and ``samples_missed`` (counted from
the samples' sequence numbers) — so a replay reproduces every decision.

The ride ends after the requested time, on :meth:`RideLoop.stop` (Ctrl-C / SIGTERM), when
the supervisor declares a fall, or when the sample stream stops (no sample within the
read timeout) or the link fails; the motors are stopped in every case before the
caller closes the log.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Callable

from htv_ctrl.errors import ConfigError, DeviceFault, TransportError
from htv_ctrl.supervisor import Mode
from htv_hw.hal import Hal, PwmCommand, Sample
from replay.pipeline import Pipeline, PipelineOutput, PipelineState
from replay.recorder import CycleTiming, Recorder

DEADLINE_FRACTION = 0.1  # §4.3: control output within 10 % of the sampling interval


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
    latencies_ns: list[int] = field(default_factory=list)
    record_ns: list[int] = field(default_factory=list)   # the recorder's cost on this thread
    faults: list[str] = field(default_factory=list)
    events: int = 0          # supervisor events (overruns are counted apart)
    mode: str = ""
    stopped_early: bool = False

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

    def summary(self, hal: Hal, rate_hz: float, recorder: Recorder | None) -> dict:
        """The ride summary (degrees and microseconds where a person reads them)."""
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
            "faults": list(self.faults),
        }


class RideLoop:
    """Ride ``hal`` with ``pipeline``; optionally log to ``recorder`` and report a status
    line (``status(text)``) every ``status_interval_s`` of wall time.

    ``disarm_on_log_error``: end the ride (motors stopped) when the log cannot be
    written; by default a write failure is an event and the ride goes on.
    ``read_timeout_s``: when no sample arrives for this long the ride ends as a lost
    stream (default 0.5 s); the motors are stopped long before, after the supervisor's
    ``stream_lost_periods`` (see :meth:`_await_sample`).  ``first_read_timeout_s``: how
    long to wait for the very first sample, before anything is armed (default
    ``read_timeout_s``; longer lets the host start before the device)."""

    def __init__(self, hal: Hal, pipeline: Pipeline, recorder: Recorder | None = None,
                 status: Callable[[str], None] | None = None, status_interval_s: float = 1.0,
                 read_timeout_s: float | None = None,
                 on_cycle: Callable[[int, PipelineOutput], None] | None = None,
                 disarm_on_log_error: bool = False, first_read_timeout_s: float | None = None) -> None:
        rate = pipeline.config.rate_hz
        if abs(hal.rate_hz - rate) > 1e-9 * rate:
            raise ConfigError(f"the backend samples at {hal.rate_hz:g} Hz but the controller is configured for "
                              f"{rate:g} Hz (rate_hz)")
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
        self.deadline_ns = int(DEADLINE_FRACTION * 1e9 / rate)
        self.stats = RideStats()
        self._stop_requested = False

    def stop(self) -> None:
        """End the ride after the current cycle (safe to call from a signal handler)."""
        self._stop_requested = True

    def _event(self, t_ns: int, level: int, message: str, name: str) -> None:
        if self.recorder is not None:
            self.recorder.record_event(t_ns, level, message, name)

    def _log_decision(self, t_ns: int, out: PipelineOutput, previous_mode) -> None:
        decision = out.decision
        self.stats.events += len(decision.events)
        for event in decision.events:
            self._event(t_ns, int(event.level), event.message, event.name)
        if decision.mode != previous_mode and self.recorder is not None:
            self.recorder.record_supervisor(t_ns, decision.mode.name, decision.events[-1].message
                                            if decision.events else "", out.supervisor_state.faults)

    def _await_sample(self, last: Sample):
        """The next sample.  When none comes for ``stream_lost_periods`` the motors get
        zero duty with brake at once (a loop-level action, logged as an event; the
        pipeline sees the gap in the next sample's sequence number, so a replay decides
        the same); the wait goes on until ``read_timeout_s``, then the link counts as
        lost (TransportError)."""
        try:
            return self.hal.read(self._lost_after_s)
        except TransportError as err:
            first_error = err
        self.hal.write(PwmCommand(last.seq, 0.0, 0.0, True))
        self._event(last.t_ns, 4, f"sample stream lost: no sample for {self._lost_after_s * 1000:.0f} ms "
                                  "after this one; zero duty with brake", "loop")
        deadline = time.monotonic() + self.read_timeout_s
        while time.monotonic() < deadline and not self._stop_requested:
            try:
                return self.hal.read(min(self._lost_after_s, max(deadline - time.monotonic(), 1e-3)))
            except TransportError as err:
                first_error = err
        raise TransportError(f"sample stream lost: no sample for {self.read_timeout_s:g} s after sequence number "
                             f"{last.seq} (the backend: {first_error})")

    def _status_line(self, started_ns: int, now_ns: int, worst_ns: int, out: PipelineOutput) -> str:
        s = self.stats
        elapsed = (now_ns - started_ns) / 1e9
        worst = worst_ns / 1000.0
        drops = self.recorder.drops if self.recorder is not None else 0
        return (f"t {elapsed:7.1f} s  loop {s.cycles / max(elapsed, 1e-9):6.1f} Hz  worst {worst:7.1f} us  "
                f"overruns {s.overruns}  faults {len(s.faults)}  drops {drops}  {out.decision.mode.name}")

    def run(self, duration_s: float) -> dict:
        """Ride for ``duration_s`` seconds of samples (or until stopped); the summary."""
        hal, pipeline, stats = self.hal, self.pipeline, self.stats
        rate = pipeline.config.rate_hz
        cycles = int(round(duration_s * rate))
        clock = time.perf_counter_ns
        try:
            sample = hal.read(self.first_read_timeout_s)   # the first sample may take its time
            arrival = clock()
            started = last_status = arrival
            previous_arrival = 0
            state: PipelineState = pipeline.initial_state(sample)
            previous_seq = sample.seq - 1
            mode = None
            worst = 0
            hal.arm()
            while stats.cycles < cycles and not self._stop_requested:
                missed = (sample.seq - previous_seq - 1) & 0xFFFF
                stats.samples_missed += missed
                out = pipeline.output(state, sample, missed)
                hal.write(out.command)
                written = clock()
                state = pipeline.advance(state, out)
                latency = written - arrival
                overrun = latency > self.deadline_ns
                stats.add(out, latency, overrun)
                worst = max(worst, latency)
                timing = CycleTiming(arrival, written, arrival - previous_arrival if previous_arrival else 0,
                                     overrun)
                if self.recorder is not None:
                    before = clock()
                    self.recorder.record_cycle(sample.t_ns, sample, out, timing, state, missed)
                    stats.record_ns.append(clock() - before)
                if out.decision.events or out.decision.mode != mode:
                    self._log_decision(sample.t_ns, out, mode)
                    mode = out.decision.mode
                if overrun:
                    self._event(sample.t_ns, 3, f"deadline overrun: {latency / 1000:.0f} us > "
                                                f"{self.deadline_ns / 1000:.0f} us", "loop")
                if self.on_cycle is not None:
                    self.on_cycle(sample.t_ns, out)
                if mode == Mode.FALLEN:
                    stats.faults.append(f"fallen: |pitch| {math.degrees(abs(out.cycle.theta)):.1f} deg at cycle "
                                        f"{stats.cycles}")
                    break
                if written - last_status >= self.status_interval_ns:
                    if self.status is not None:
                        self.status(self._status_line(started, written, worst, out))
                    last_status, worst = written, 0
                    if self.disarm_on_log_error and self.recorder is not None and self.recorder.errors:
                        stats.faults.append(f"log write failed: {self.recorder.last_error}")
                        break
                if stats.cycles < cycles and not self._stop_requested:
                    previous_seq, previous_arrival = sample.seq, arrival
                    sample = self._await_sample(sample)
                    arrival = clock()
            stats.mode = mode.name if mode is not None else ""
        except (TransportError, DeviceFault) as err:
            stats.faults.append(f"{type(err).__name__}: {err}")
        finally:
            hal.safe_stop()
        stats.stopped_early = self._stop_requested
        return stats.summary(hal, rate, self.recorder)


def ride(hal: Hal, pipeline: Pipeline, duration_s: float,
         on_cycle: Callable[[int, PipelineOutput], None] | None = None,
         read_timeout_s: float | None = None, recorder: Recorder | None = None) -> dict:
    """Ride ``hal`` with ``pipeline`` for ``duration_s`` seconds of samples; returns the
    summary (see :class:`RideLoop`)."""
    return RideLoop(hal, pipeline, recorder, read_timeout_s=read_timeout_s, on_cycle=on_cycle).run(duration_s)
