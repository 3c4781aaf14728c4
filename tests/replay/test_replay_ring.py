"""The recorder's shared-memory ring: records come out as they went in across many laps,
a half-written entry is never taken, a full ring refuses without changing anything, and
the recorder sheds diagnostics before any replay input — and logs what it shed."""

import importlib.util
import os
import signal
import time
from pathlib import Path

import pytest

from htv_ctrl.config import ControllerConfig
from htv_hw.devices import DeviceSet
from htv_hw.sim.vehicle import SampleTruth
from htv_hw.hal import open_hal
from replay import format as lf
from replay.offline.engine import check
from replay.log.reader import RideLog
from replay.vehicle.pipeline import Pipeline
from replay.vehicle.recorder import Recorder
from replay.vehicle.ride import RideLoop
from replay.vehicle.ring import SLOT_BYTES, SlotRing, slots_for

_spec = importlib.util.spec_from_file_location("replay_log_recording",
                                               Path(__file__).with_name("test_replay_log_recorder.py"))
recording = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(recording)


@pytest.fixture
def ends():
    """A producer and a consumer of one 16-slot ring."""
    producer = SlotRing.create(16)
    consumer = SlotRing(os.dup(producer.fd), 16)
    yield producer, consumer
    producer.close()
    consumer.close()


def put(ring: SlotRing, record: bytes, keep_free: int = 0) -> bool:
    at = ring.claim(len(record), keep_free)
    if at < 0:
        return False
    ring.buffer[at:at + len(record)] = record
    ring.publish()
    return True


def test_records_come_out_in_order_across_many_laps(ends):
    producer, consumer = ends
    # 1 to 5 slots each, so entries keep meeting the end of the ring and padding wraps them
    records = [bytes([i % 251]) * (1 + (i * 37) % (4 * SLOT_BYTES)) for i in range(300)]
    taken, waiting = [], list(records)
    while waiting or len(taken) < len(records):
        while waiting and put(producer, waiting[0]):
            waiting.pop(0)
        for _ in range(3):  # the consumer lags: the ring runs full
            record = consumer.take()
            if record is not None:
                taken.append(record)
    assert taken == records
    assert producer.head > 300 * 4 // 2 and producer.peak > 12  # many laps, nearly full at times
    assert consumer.take() is None and not consumer.pending()


def test_a_full_ring_refuses_and_a_half_written_entry_is_not_taken(ends):
    producer, consumer = ends
    assert put(producer, b"a" * 100) and put(producer, b"b" * (3 * SLOT_BYTES))
    assert producer.free_slots() == 16 - slots_for(100) - slots_for(3 * SLOT_BYTES) == 11
    assert not put(producer, b"c" * 100, keep_free=11)      # would leave fewer than 11 free
    head = producer.head
    assert producer.claim(20 * SLOT_BYTES) == -1 and producer.head == head  # larger than the room: no change
    at = producer.claim(10)
    producer.buffer[at:at + 10] = b"0123456789"
    producer.publish()
    producer.buffer[at + 3] ^= 0xFF  # as if a byte were not yet visible to the consumer
    assert consumer.take() == b"a" * 100 and consumer.take() == b"b" * (3 * SLOT_BYTES)
    assert consumer.take() is None and consumer.pending()   # its CRC does not match: not taken
    producer.buffer[at + 3] ^= 0xFF
    assert consumer.take() == b"0123456789" and producer.free_slots() == 16


def test_a_full_ring_sheds_diagnostics_first_then_drops_inputs_and_logs_both(tmp_path):
    config, devices = ControllerConfig(), DeviceSet()
    pipeline = Pipeline(config, devices)
    path = tmp_path / "full.mcap"
    recorder = Recorder(path, recording.metadata(config, devices), queue_size=64, background=False)
    slots = recorder.queue_bytes // SLOT_BYTES
    samples = list(recording.synthetic_samples(pipeline, 200))
    os.kill(recorder.writer_pid, signal.SIGSTOP)  # a writer that takes nothing
    first_drop = None
    try:
        for i, sample in enumerate(samples[:120]):
            recording.record_cycles(recorder, pipeline, [sample])
            recorder.record_truth(SampleTruth(sample.t_ns, *[0.0] * 6, False, False, 0, *[0.0] * 4))
            recorder.record_event(sample.t_ns, lf.LogLevel.WARNING, "deadline overrun", "loop")
            recorder.record_supervisor(sample.t_ns, "running", "armed", 1)
            if recorder.drops and first_drop is None:
                first_drop = dict(recorder.drops_by_channel)
    finally:
        os.kill(recorder.writer_pid, signal.SIGCONT)
    lost = recorder.drops_by_channel
    # diagnostics stopped at three quarters of the ring; the inputs used the rest, then were dropped
    assert first_drop is not None and first_drop[lf.TOPIC_TRUTH] > 0 and first_drop[lf.TOPIC_EVENTS] > 0
    assert 0 < lost[lf.TOPIC_SAMPLE] < 120 and recorder.drops == lost[lf.TOPIC_SAMPLE] + lost[lf.TOPIC_SUPERVISOR]
    assert lost[lf.TOPIC_TRUTH] > lost[lf.TOPIC_SAMPLE] and recorder.ring_peak == 1.0
    deadline = time.monotonic() + 20
    while recorder._ring.free_slots() < slots and time.monotonic() < deadline:  # the writer empties the ring
        time.sleep(0.01)
    recording.record_cycles(recorder, pipeline, samples[120:121])  # space is back: the shedding is reported
    recorder.close()
    log = RideLog.open(path)
    assert log.counts[lf.TOPIC_SAMPLE] == 121 - lost[lf.TOPIC_SAMPLE]
    assert log.counts[lf.TOPIC_TRUTH] == 120 - lost[lf.TOPIC_TRUTH]
    events = [m["message"] for _, m in log.messages(lf.TOPIC_EVENTS) if m["name"] == "recorder"]
    shed = [e for e in events if e.startswith("recorder ring full: shed ")]
    assert shed == [f"recorder ring full: shed {lost[lf.TOPIC_EVENTS]} /htv/events, {lost[lf.TOPIC_TRUTH]} "
                    f"/htv/truth messages (diagnostics; the replay inputs kept the room) from t = "
                    f"{shed[0].split('from t = ')[1]}"]
    assert any(e.startswith("recorder queue full: ") and e.endswith(f"({recorder.drops} in total)") for e in events)


def test_a_ride_with_its_writer_stopped_throughout_loses_nothing_and_replays_exactly(tmp_path):
    """4000 cycles and their truth (2.3 MB of records) while the writer is stopped: more
    than a pipe could hold (1 MB at most), and nothing may wait for the writer."""
    path = tmp_path / "stalled.mcap"
    config = ControllerConfig()
    pipeline = Pipeline(config)
    with open_hal("sim", rate_hz=config.rate_hz, paced=False, rider="85", scenario="lean-and-turn", seed=1) as hal:
        recorder = Recorder(path, {"config": config, "devices": pipeline.devices, "scenario": {"backend": "sim"}},
                            background=False)  # not lossless: a full ring would drop, never wait
        hal.vehicle.on_sample = recorder.record_truth
        os.kill(recorder.writer_pid, signal.SIGSTOP)
        try:
            summary = RideLoop(hal, pipeline, recorder, stop_timeout_s=0.0).run(20.0)
        finally:
            os.kill(recorder.writer_pid, signal.SIGCONT)
            recorder.close()
    assert summary["cycles"] == 4000 and recorder.drops == 0 and recorder.errors == 0
    assert not any(recorder.drops_by_channel.values())
    log = RideLog.open(path)
    assert log.counts[lf.TOPIC_SAMPLE] == log.counts[lf.TOPIC_COMMAND] == 4000
    assert log.counts[lf.TOPIC_TRUTH] >= 4000
    report = check(log)
    assert report.exact and report.cycles == 4000


def test_with_disarm_on_log_error_a_dropped_replay_input_ends_the_ride_but_shed_diagnostics_do_not(tmp_path):
    config = ControllerConfig()
    pipeline = Pipeline(config)
    with open_hal("sim", rate_hz=config.rate_hz, paced=False, rider="85", scenario="stand", seed=1) as hal:
        recorder = Recorder(tmp_path / "small.mcap", {"config": config, "devices": pipeline.devices,
                                                      "scenario": {"backend": "sim"}}, queue_size=16,
                            background=False)  # 64 slots: about 14 cycles with their truth
        hal.vehicle.on_sample = recorder.record_truth
        os.kill(recorder.writer_pid, signal.SIGSTOP)
        try:
            summary = RideLoop(hal, pipeline, recorder, status_interval_s=0.0, disarm_on_log_error=True,
                               stop_timeout_s=0.0).run(20.0)
        finally:
            os.kill(recorder.writer_pid, signal.SIGCONT)
            recorder.close()
    lost = recorder.drops_by_channel
    assert summary["stop"] == "log error" and recorder.errors == 0
    assert summary["faults"] == [f"log incomplete: {recorder.drops} replay records dropped (the recorder's ring "
                                 "was full)"]
    assert lost[lf.TOPIC_TRUTH] > 0 and recorder.drops == lost[lf.TOPIC_SAMPLE] + lost[lf.TOPIC_SUPERVISOR] > 0
    assert summary["cycles"] < 100  # it ended at the first dropped input, not after the ride time
