"""The recorder: real pipeline cycles in, a real MCAP file out, read back exactly.

The samples are made with the device adapters' own ``counts()`` from a gentle synthetic
sway; every PipelineOutput comes from running the real :class:`replay.vehicle.pipeline.Pipeline`.
The recorders here run their writer at normal priority (``background=False``): the machine
running the tests may be saturated by other jobs, and a SCHED_IDLE writer would then lag
and the tests would measure the machine; one test checks the default.
The helpers at the top (:func:`synthetic_samples`, :func:`record_log`,
:func:`record_forever`) are loaded by path by the reader and CLI tests and by the SIGKILL
test's child process.
"""

import dataclasses
import json
import math
import os
import resource
import signal
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import jsonschema
import pytest
from mcap.reader import make_reader

from htv_ctrl.config import ControllerConfig
from htv_ctrl.errors import ConfigError
from htv_hw.devices import DeviceSet
from htv_hw.devices.calibration import Calibration
from htv_hw.hal import Sample, Status
from replay import format as lf
from replay.log.reader import RideLog, summarize
from replay.vehicle.pipeline import Pipeline
from replay.vehicle.recorder import CycleTiming, Recorder

REPO = Path(__file__).resolve().parents[2]
CYCLE_TOPICS = (lf.TOPIC_SAMPLE, lf.TOPIC_MEASUREMENTS, lf.TOPIC_ESTIMATE, lf.TOPIC_REGULATOR, lf.TOPIC_COMMAND,
                lf.TOPIC_TIMING)


# -- helpers (also used by test_replay_log_reader.py, test_tools_log_cli.py, the SIGKILL child) --
def calibrated_devices() -> DeviceSet:
    base = DeviceSet()
    return dataclasses.replace(base, gyro=dataclasses.replace(base.gyro, calibration=Calibration(0.0123, 1.04)))


def synthetic_samples(pipeline: Pipeline, n: int, start_ns: int = 0):
    """``n`` samples of a sway θ = 0.04 sin(2π·0.7 t) with yaw error and battery; counts
    from the adapters.  Every 50th has no battery measurement and no encoder counters (NaN
    values in the log), one has a disconnected tilt sensor (code 0); the encoder counters
    wrap both ways."""
    period_ns = round(1e9 / pipeline.config.rate_hz)
    for i in range(n):
        t = i * period_ns / 1e9
        w = 2 * math.pi * 0.7
        battery = -1 if i % 50 == 49 else pipeline.battery.counts(24.5 - 0.01 * t)
        tilt = 0 if i == n // 2 else pipeline.tilt.counts(0.04 * math.sin(w * t))
        wheels = (-1, -1) if i % 50 == 49 else ((65500 + 37 * i) % 65536, (40 - 23 * i) % 65536)  # wrapping
        yield Sample(start_ns + i * period_ns, i & 0xFFFF, pipeline.gyro.counts(0.04 * w * math.cos(w * t)), tilt,
                     pipeline.pot.counts(0.02 * math.sin(2 * math.pi * 0.3 * t)), battery, int(Status.ARMED), *wheels)


def timing_of(i: int, sample: Sample, period_ns: int) -> CycleTiming:
    """A deterministic loop timing for cycle ``i`` (arrival 1 µs after the sample time)."""
    arrival = sample.t_ns + 1_000
    return CycleTiming(arrival, arrival + 40_000 + (i % 7) * 1_000, period_ns if i else 0, i % 97 == 96)


def loop_inputs(i: int) -> tuple[int, int, int]:
    """The late_periods, stop_request and samples_dropped recorded with cycle ``i``."""
    return i % 4, i % 3, i % 2


def record_cycles(recorder: Recorder, pipeline: Pipeline, samples, missed: dict[int, int] | None = None) -> list:
    """Run the pipeline over ``samples``, recording each cycle; ``missed`` gives the
    samples_missed of some cycles (by index).  (sample, out, state, timing, missed) per cycle."""
    period_ns = round(1e9 / pipeline.config.rate_hz)
    cycles, state = [], None
    for i, sample in enumerate(samples):
        if state is None:
            state = pipeline.initial_state(sample)
        samples_missed = (missed or {}).get(i, 0)
        late, stop, dropped = loop_inputs(i)
        out = pipeline.output(state, sample, samples_missed, late, stop)
        state = pipeline.advance(state, out)
        timing = timing_of(i, sample, period_ns)
        recorder.record_cycle(sample.t_ns, sample, out, timing, state, samples_missed, late, stop, dropped)
        cycles.append((sample, out, state, timing, samples_missed))
    return cycles


def metadata(config: ControllerConfig, devices: DeviceSet) -> dict:
    return {"config": config, "devices": devices, "scenario": {"backend": "synthetic", "cycles": "test"}}


def record_log(path, n: int = 400, config: ControllerConfig | None = None):
    """A closed log of ``n`` cycles with a supervisor state and an event; (config, devices, cycles)."""
    config = config or ControllerConfig()
    devices = calibrated_devices()
    pipeline = Pipeline(config, devices)
    with Recorder(path, metadata(config, devices), background=False) as recorder:
        recorder.record_supervisor(0, "arming", "waiting for upright and still", 0)
        cycles = record_cycles(recorder, pipeline, synthetic_samples(pipeline, n), {n // 4: 3})
        recorder.record_supervisor(cycles[10][0].t_ns, "running", "armed", 1)
        recorder.record_event(cycles[20][0].t_ns, lf.LogLevel.WARNING, "tilt sensor disconnected", "supervisor",
                              "htv_ctrl/supervisor.py", 42)
    return config, devices, cycles


def record_forever(path) -> None:
    """Record in real time at 200 Hz (log time = time.monotonic_ns()) until killed."""
    config, devices = ControllerConfig(), calibrated_devices()
    pipeline = Pipeline(config, devices)
    recorder = Recorder(path, metadata(config, devices), background=False)
    period_ns = round(1e9 / config.rate_hz)
    state = None
    i = 0
    while True:
        now = time.monotonic_ns()
        (sample,) = synthetic_samples(pipeline, 1)
        sample = sample._replace(t_ns=now, seq=i & 0xFFFF)
        if state is None:
            state = pipeline.initial_state(sample)
        out = pipeline.output(state, sample)
        state = pipeline.advance(state, out)
        recorder.record_cycle(now, sample, out, timing_of(i, sample, period_ns), state)
        if i == 0:
            print("recording", flush=True)
        i += 1
        time.sleep(max(0.0, (now + period_ns - time.monotonic_ns()) / 1e9))


# -- what a cycle must look like in the log (the spec, written independently of the recorder) --
def expected_messages(sample, out, state, timing, missed, cycle: int) -> dict:
    r, c, b = out.readings, out.cycle, out.bridge
    p, y = state.controller.pitch, state.controller.yaw
    late, stop, dropped = loop_inputs(cycle)
    logged_sample = {"t_ns": sample.t_ns, "seq": sample.seq, "gyro": sample.gyro, "tilt": sample.tilt,
                     "pot": sample.pot, "battery": sample.battery, "status": sample.status, "samples_missed": missed,
                     "late_periods": late, "stop_request": stop, "samples_dropped": dropped,
                     "wheel_left": sample.wheel_left, "wheel_right": sample.wheel_right}
    return {
        lf.TOPIC_SAMPLE: {**logged_sample, "crc": lf.sample_checksum(logged_sample)},
        lf.TOPIC_MEASUREMENTS: {name: {"value": getattr(r, name).value, "flags": getattr(r, name).flags}
                                for name in ("gyro", "tilt", "pot", "battery", "wheel_left", "wheel_right")},
        lf.TOPIC_ESTIMATE: {"theta": c.theta, "omega": c.omega, "gyro_bias": c.gyro_bias, "nis": c.nis,
                            "delta": c.delta, "delta_dot": c.delta_dot,
                            "accel_compensation": state.controller.accel,
                            "observer_torque": state.controller.observer.torque, "speed": out.decision.speed},
        lf.TOPIC_REGULATOR: {"pitch": {"kp_hat": p.kp_hat, "kd_hat": p.kd_hat, "k_robust": p.k_robust, "s": c.s_pitch,
                                       "t": p.t},
                             "yaw": {"kp_hat": y.kp_hat, "kd_hat": y.kd_hat, "k_robust": y.k_robust, "s": c.s_yaw,
                                     "t": y.t},
                             "theta_ref": c.theta_ref, "engaged": out.decision.engaged, "steering": c.steering},
        lf.TOPIC_COMMAND: {"c_theta": c.c_theta, "c_delta": c.c_delta, "c_left": c.c_left, "c_right": c.c_right,
                           "omega_left": c.omega_left, "omega_right": c.omega_right,
                           "duty_left_requested": c.duty_left, "duty_right_requested": c.duty_right,
                           "duty_left": out.command.duty_left, "duty_right": out.command.duty_right,
                           "brake": out.command.brake, "flags_left": b.flags_left, "flags_right": b.flags_right,
                           "seq": out.command.seq, "finite": c.finite},
        lf.TOPIC_TIMING: {"cycle": cycle, "arrival_ns": timing.arrival_ns, "written_ns": timing.written_ns,
                          "latency_ns": timing.latency_ns, "period_ns": timing.period_ns,
                          "overrun": timing.overrun, "recorder_drops": 0},
    }


def bit_exact(a, b) -> bool:
    """Equal, with floats compared by their IEEE-754 bits (so NaN == NaN of the same sign)."""
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(bit_exact(a[k], b[k]) for k in a)
    if isinstance(a, float) or isinstance(b, float):
        return type(a) is type(b) and struct.pack("<d", a) == struct.pack("<d", b)
    return type(a) is type(b) and a == b


# -- the tests ------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    path = tmp_path_factory.mktemp("rec") / "ride.mcap"
    config = ControllerConfig().with_settings(["filter.kind=kalman", "pitch.omega_n=6"])
    config, devices, cycles = record_log(path, 400, config)
    return path, config, devices, cycles


def test_every_message_validates_against_its_channel_schema(recorded):
    path = recorded[0]
    validators, counted = {}, 0
    with open(path, "rb") as f:
        reader = make_reader(f)
        for schema, channel, message in reader.iter_messages():
            assert schema.encoding == "jsonschema" and channel.message_encoding == "json"
            if channel.topic not in validators:
                data = json.loads(schema.data)
                validators[channel.topic] = jsonschema.validators.validator_for(data)(data)
            validators[channel.topic].validate(json.loads(message.data))
            counted += 1
    assert set(validators) == set(lf.REQUIRED_TOPICS)
    assert counted == 400 * len(CYCLE_TOPICS) + 3


def test_every_cycle_reads_back_bit_exact_including_nan(recorded):
    path, _, _, cycles = recorded
    log = RideLog.open(path)
    for topic in CYCLE_TOPICS:
        got = list(log.messages(topic))
        assert len(got) == len(cycles)
        for i, ((t_ns, data), cycle) in enumerate(zip(got, cycles)):
            assert t_ns == cycle[0].t_ns + log.log_time_offset_ns
            assert bit_exact(data, expected_messages(*cycle, i)[topic]), (topic, i, data)
    nan_battery = [d for _, d in log.messages(lf.TOPIC_MEASUREMENTS) if math.isnan(d["battery"]["value"])]
    assert len(nan_battery) == 8 and all(d["battery"]["flags"] == 8 for d in nan_battery)
    assert log.truncated_at is None


def test_metadata_makes_the_log_self_describing(recorded):
    path, config, devices, _ = recorded
    log = RideLog.open(path)
    assert ControllerConfig.from_dict(log.config) == config
    assert log.controller_config() == config and ControllerConfig.from_toml(log.config_toml) == config
    assert DeviceSet.from_dict(log.devices) == devices and log.device_set() == devices
    assert log.scenario == {"backend": "synthetic", "cycles": "test"}
    assert log.format_version == lf.FORMAT_VERSION
    assert log.version["htv"] and "git" in log.version
    assert log.recorder == {"drops": "0", "write_errors": "0", "messages": str(400 * 6 + 3), "ending": "closed"}


def test_counts_and_times_come_from_the_index(recorded):
    path, _, _, cycles = recorded
    log = RideLog.open(path)
    assert log.indexed
    assert log.counts == {**{t: 400 for t in CYCLE_TOPICS}, lf.TOPIC_SUPERVISOR: 2, lf.TOPIC_EVENTS: 1}
    offset = log.log_time_offset_ns
    assert (log.start_ns, log.end_ns) == (offset, offset + cycles[-1][0].t_ns)


def test_log_times_are_the_wall_clock_from_the_recording_start(recorded):
    """The first message's log time is the recording start (UTC, in htv.clock); every log
    time is its sample's timestamp plus one offset; the payloads keep the timestamps."""
    from datetime import datetime, timedelta, timezone

    path, _, _, cycles = recorded
    log = RideLog.open(path)
    start = datetime.strptime(log.start_utc, "%Y-%m-%dT%H:%M:%S.%f%z")
    now = datetime.now(timezone.utc)
    assert now - timedelta(hours=1) < start <= now
    assert log.start_ns == log.log_time_offset_ns + cycles[0][0].t_ns
    assert abs(log.start_ns / 1e9 - start.timestamp()) < 1e-6
    for t_ns, sample in log.messages(lf.TOPIC_SAMPLE):
        assert t_ns - sample["t_ns"] == log.log_time_offset_ns


def test_events_and_supervisor_states_read_back(recorded):
    path, _, _, cycles = recorded
    log = RideLog.open(path)
    (event,) = [d for _, d in log.messages(lf.TOPIC_EVENTS)]
    t = cycles[20][0].t_ns
    assert event == {"timestamp": {"sec": t // 10**9, "nsec": t % 10**9}, "level": 3,
                     "message": "tilt sensor disconnected", "name": "supervisor",
                     "file": "htv_ctrl/supervisor.py", "line": 42}
    states = list(log.messages(lf.TOPIC_SUPERVISOR))
    offset = log.log_time_offset_ns
    assert states == [(offset, {"mode": "arming", "reason": "waiting for upright and still", "flags": 0}),
                      (offset + cycles[10][0].t_ns, {"mode": "running", "reason": "armed", "flags": 1})]
    summary = summarize(log)
    assert summary["overruns"] == 4 and summary["drops"] == 0 and summary["gaps"]["over_1_5_periods"] == 0


def test_long_texts_are_cut_visibly_not_silently(tmp_path):
    config, devices = ControllerConfig(), DeviceSet()
    with Recorder(tmp_path / "t.mcap", metadata(config, devices), background=False) as recorder:
        recorder.record_event(5, lf.LogLevel.INFO, "θ" * 5000, "n")
    ((_, event),) = RideLog.open(tmp_path / "t.mcap").messages(lf.TOPIC_EVENTS)
    assert event["message"].startswith("θθθ") and event["message"].endswith("…[cut]")
    assert len(event["message"].encode()) <= 3000


def test_close_is_idempotent_and_later_records_are_counted_not_raised(tmp_path):
    config, devices = ControllerConfig(), DeviceSet()
    pipeline = Pipeline(config, devices)
    recorder = Recorder(tmp_path / "c.mcap", metadata(config, devices), background=False)
    record_cycles(recorder, pipeline, synthetic_samples(pipeline, 5))
    recorder.close()
    recorder.close()
    assert recorder.errors == 0 and recorder.messages_written == 30
    record_cycles(recorder, pipeline, synthetic_samples(pipeline, 2))
    recorder.record_event(0, 2, "late", "test")
    assert recorder.errors == 3 and "unreachable" in recorder.last_error
    assert RideLog.open(tmp_path / "c.mcap").counts[lf.TOPIC_SAMPLE] == 5


def test_a_full_queue_drops_counted_and_logged_and_never_blocks(tmp_path):
    config, devices = ControllerConfig(), DeviceSet()
    pipeline = Pipeline(config, devices)
    recorder = Recorder(tmp_path / "q.mcap", metadata(config, devices), queue_size=1, background=False)
    assert recorder.queue_bytes < 200 * 400  # the pipe cannot hold the 200 cycles below
    samples = list(synthetic_samples(pipeline, 210))
    os.kill(recorder.writer_pid, signal.SIGSTOP)  # a writer that cannot keep up at all
    try:
        loop = threading.Thread(target=record_cycles, args=(recorder, pipeline, samples[:200]))
        loop.start()
        loop.join(timeout=20)
        assert not loop.is_alive(), "the control thread blocked on a full queue"
    finally:
        os.kill(recorder.writer_pid, signal.SIGCONT)
    assert 0 < recorder.drops < 200
    time.sleep(0.3)  # the writer empties the queue
    record_cycles(recorder, Pipeline(config, devices), samples[200:])
    recorder.close()
    dropped = recorder.drops
    log = RideLog.open(tmp_path / "q.mcap")
    assert log.counts[lf.TOPIC_SAMPLE] + dropped == 210
    events = [d["message"] for _, d in log.messages(lf.TOPIC_EVENTS)]
    assert events and all(e.startswith("recorder queue full: ") for e in events)
    assert events[-1].endswith(f"({dropped} in total)")
    assert sum(int(e.split()[3]) for e in events) == dropped
    assert summarize(log)["drops"] == dropped and log.recorder["drops"] == str(dropped)


def test_write_errors_are_counted_raised_as_an_event_and_the_ride_goes_on(tmp_path):
    path = tmp_path / "full.mcap"
    config, devices = ControllerConfig(), DeviceSet()
    pipeline = Pipeline(config, devices)
    recorder = Recorder(path, metadata(config, devices), background=False)
    limit = path.stat().st_size + 2_000  # the "disk" fills after 2 kB more
    soft, hard = resource.prlimit(recorder.writer_pid, resource.RLIMIT_FSIZE)
    resource.prlimit(recorder.writer_pid, resource.RLIMIT_FSIZE, (limit, hard))
    samples = synthetic_samples(pipeline, 100_000)
    cycles = []
    deadline = time.monotonic() + 10
    while recorder.errors == 0 and time.monotonic() < deadline:
        cycles += record_cycles(recorder, pipeline, [next(samples) for _ in range(20)])
        time.sleep(0.02)
    assert recorder.errors > 0 and "File too large" in recorder.last_error
    assert path.stat().st_size <= limit
    resource.prlimit(recorder.writer_pid, resource.RLIMIT_FSIZE, (soft, hard))  # space is back
    record_cycles(recorder, pipeline, [next(samples) for _ in range(20)])
    recorder.close()
    log = RideLog.open(path)  # space came back: nothing was lost, the failure is in the log
    assert log.indexed and log.counts[lf.TOPIC_SAMPLE] == len(cycles) + 20
    events = [d for _, d in log.messages(lf.TOPIC_EVENTS)]
    assert events and events[0]["level"] == lf.LogLevel.ERROR and "log write failed" in events[0]["message"]
    assert int(log.recorder["write_errors"]) == recorder.errors > 0


@pytest.mark.parametrize("case", ["directory", "exists", "no_dir", "dev_full"])
def test_bad_output_paths_fail_at_construction_with_one_line(tmp_path, case):
    target = {"directory": tmp_path, "exists": tmp_path / "old.mcap", "no_dir": tmp_path / "no" / "such.mcap",
              "dev_full": Path("/dev/full")}[case]
    if case == "exists":
        target.write_bytes(b"an earlier ride")
    with pytest.raises(ConfigError) as err:
        Recorder(target, metadata(ControllerConfig(), DeviceSet()), force=case == "dev_full")
    message = str(err.value)
    assert "\n" not in message and str(target) in message
    assert {"directory": "is a directory", "exists": "already exists (use --force", "no_dir": "No such file",
            "dev_full": "No space left on device"}[case] in message
    if case == "exists":
        assert target.read_bytes() == b"an earlier ride"


def test_the_writer_imports_this_checkout_wherever_the_ride_starts(tmp_path, monkeypatch):
    # a replay/ package in the working directory (another checkout, a user's folder) must not be
    # what the writer process imports
    decoy = tmp_path / "elsewhere" / "replay"
    decoy.mkdir(parents=True)
    (decoy / "__init__.py").write_text("")
    (decoy / "recorder.py").write_text("raise ImportError('the decoy replay package was imported')\n")
    monkeypatch.chdir(decoy.parent)
    record_log(tmp_path / "log.mcap", n=50)
    assert RideLog.open(tmp_path / "log.mcap").counts[lf.TOPIC_SAMPLE] == 50


def test_force_overwrites_an_existing_log(tmp_path):
    target = tmp_path / "old.mcap"
    target.write_bytes(b"an earlier ride")
    Recorder(target, metadata(ControllerConfig(), DeviceSet()), force=True, background=False).close()
    assert RideLog.open(target).counts[lf.TOPIC_SAMPLE] == 0


def test_by_default_the_writer_only_takes_cpu_time_nothing_else_wants(tmp_path):
    config, devices = ControllerConfig(), DeviceSet()
    pipeline = Pipeline(config, devices)
    with Recorder(tmp_path / "idle.mcap", metadata(config, devices)) as recorder:
        deadline = time.monotonic() + 10  # the writer switches right after it reports ready
        while os.sched_getscheduler(recorder.writer_pid) != os.SCHED_IDLE and time.monotonic() < deadline:
            time.sleep(0.01)
        assert os.sched_getscheduler(recorder.writer_pid) == os.SCHED_IDLE
        cycles = record_cycles(recorder, pipeline, synthetic_samples(pipeline, 50))
    assert [d for _, d in RideLog.open(tmp_path / "idle.mcap").messages(lf.TOPIC_SAMPLE)] == [
        expected_messages(*cycle, i)[lf.TOPIC_SAMPLE] for i, cycle in enumerate(cycles)]


@pytest.mark.parametrize("meta, queue_size, words", [
    ({"config": ControllerConfig(), "devices": DeviceSet()}, 16, "missing scenario"),
    ({"config": ControllerConfig(), "devices": DeviceSet(), "scenario": {"x": {1, 2}}}, 16, "scenario"),
    ({"config": ControllerConfig(), "devices": DeviceSet(), "scenario": {}}, 0, "queue_size"),
])
def test_bad_metadata_or_queue_size_is_a_config_error_before_any_file(tmp_path, meta, queue_size, words):
    with pytest.raises(ConfigError, match=words):
        Recorder(tmp_path / "m.mcap", meta, queue_size=queue_size)
    assert not (tmp_path / "m.mcap").exists()


def test_sigkill_leaves_every_message_older_than_one_second_readable_and_recoverable(tmp_path):
    path, fixed = tmp_path / "killed.mcap", tmp_path / "fixed.mcap"
    script = ("import importlib.util, sys; spec = importlib.util.spec_from_file_location('h', sys.argv[1]); "
              "h = importlib.util.module_from_spec(spec); spec.loader.exec_module(h); h.record_forever(sys.argv[2])")
    child = subprocess.Popen([sys.executable, "-c", script, __file__, str(path)], stdout=subprocess.PIPE,
                             start_new_session=True, cwd=REPO)
    try:
        assert child.stdout.readline() == b"recording\n"
        time.sleep(2.0)
        killed_ns = time.monotonic_ns()
        os.killpg(child.pid, signal.SIGKILL)  # the ride process and its writer: a crash
    finally:
        child.wait()
        child.stdout.close()
    log = RideLog.open(path)
    assert not log.indexed and log.truncated_at is not None
    samples = list(log.messages(lf.TOPIC_SAMPLE))
    assert [d["seq"] for _, d in samples] == list(range(len(samples)))  # nothing lost in between
    assert samples[-1][0] >= killed_ns - 1_000_000_000
    assert all(log.counts[t] == len(samples) for t in CYCLE_TOPICS)

    done = subprocess.run([sys.executable, "-m", "tools.cli", "log", "recover", str(path), str(fixed)],
                          capture_output=True, text=True, cwd=REPO)
    assert done.returncode == 0, done.stderr
    assert f"saved {len(samples) * 6} messages" in done.stdout
    assert f"stopped being readable at byte {log.truncated_at.offset}" in done.stdout
    fixed_log = RideLog.open(fixed)
    assert fixed_log.indexed and fixed_log.truncated_at is None
    assert fixed_log.counts == log.counts
    assert list(fixed_log.messages(lf.TOPIC_SAMPLE)) == samples
    assert fixed_log.config == log.config and fixed_log.devices == log.devices
