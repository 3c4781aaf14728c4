"""`htv replay --check` on edited real logs: each edit the issue lists is found and named,
in one line (tests/log_rewrite.py rewrites a recorded log message by message)."""

from __future__ import annotations

import json

import pytest

from htv_ctrl.config import ControllerConfig
from htv_ctrl.errors import LogFormatError
from htv_hw.hal import Status, open_hal
from replay.offline import engine
from replay import format as lf
from replay.log.reader import RideLog
from replay.vehicle.pipeline import Pipeline
from replay.vehicle.recorder import Recorder
from replay.vehicle.ride import RideLoop

from cli_runner import htv
from log_rewrite import rewrite

RATE = 200.0
EDITED = 400  # the cycle edited (2 s; the tilt sensor disconnected at 1 s is marked failed by then)


@pytest.fixture(scope="module")
def source(tmp_path_factory):
    """A 3 s recorded sim ride whose tilt sensor is disconnected at 1 s."""
    path = tmp_path_factory.mktemp("integrity") / "ride.mcap"
    config = ControllerConfig()
    pipeline = Pipeline(config)
    with open_hal("sim", rate_hz=RATE, paced=False, rider="85", scenario="lean-and-turn", seed=3,
                  faults=["tilt:disconnect@1"]) as hal, \
            Recorder(path, {"config": config, "devices": pipeline.devices, "scenario": {"backend": "sim"}},
                     background=False) as recorder:
        RideLoop(hal, pipeline, recorder, read_timeout_s=1.0, stop_timeout_s=0.0).run(3.0)
    assert engine.check(RideLog.open(path)).exact
    return path


def edited(source, tmp_path, topic, cycle, change, crc=False):
    """``source`` with the ``topic`` message of ``cycle`` changed by ``change(message dict)``;
    with ``crc`` a sample's checksum made to match the change (so the other checks are seen)."""
    target = tmp_path / "edited.mcap"

    def message(t, seq, data):
        if t != topic or seq != cycle:
            return data
        m = lf.decode_message(data)
        change(m)
        if crc:
            m["crc"] = lf.sample_checksum(m)
        return lf.encode_message(m)
    rewrite(source, target, message)
    return RideLog.open(target)


def test_a_count_added_on_a_sensor_already_marked_failed_is_found(source, tmp_path):
    ride = engine.load_ride(RideLog.open(source))
    assert ride.values["measurements.tilt.flags"][EDITED] != 0            # the tilt reading is flagged

    def plus_one(m):
        m["tilt"] += 1
    report = engine.check(edited(source, tmp_path, lf.TOPIC_SAMPLE, EDITED, plus_one))
    # the count reads NaN either way (a disconnected tilt sensor): nothing recomputed differs, the checksum does
    assert report.mismatches == 0 and not report.exact
    assert [(f.cycle, f.kind) for f in report.findings] == [(EDITED, "checksum")]
    assert report.findings[0].text == (f"cycle {EDITED}: the sample message does not match its checksum (crc): "
                                       "changed after it was recorded")


def test_a_changed_measurement_value_is_a_mismatch(source, tmp_path):
    def change(m):
        m["gyro"]["value"] += 1e-9
    report = engine.check(edited(source, tmp_path, lf.TOPIC_MEASUREMENTS, EDITED, change))
    assert (report.first_mismatch.cycle, report.first_mismatch.field) == (EDITED, "measurements.gyro.value")
    assert report.mismatches == 1


@pytest.mark.parametrize("status,found", [
    (int(Status.ARMED | Status.WATCHDOG_TRIPPED), "is ARMED and WATCHDOG_TRIPPED at once"),
    (0x81, "has reserved bits 0x80 set"),
])
def test_an_implausible_sample_status_is_found(source, tmp_path, status, found):
    def change(m):
        m["status"] = status
    report = engine.check(edited(source, tmp_path, lf.TOPIC_SAMPLE, EDITED, change, crc=True))
    assert not report.exact
    assert [(f.cycle, f.kind) for f in report.findings] == [(EDITED, "status")]
    assert found in report.findings[0].text and "\n" not in report.findings[0].text


def with_sample_field(source, tmp_path, field, value):
    """The check of ``source`` with the sample of cycle EDITED's ``field`` set to
    ``value(logged ride)`` (its checksum made to match)."""
    ride = engine.load_ride(RideLog.open(source))

    def change(m):
        m[field] = value(ride)
    return engine.check(edited(source, tmp_path, lf.TOPIC_SAMPLE, EDITED, change, crc=True))


def test_a_changed_sample_timestamp_is_found_at_its_cycle_and_the_next(source, tmp_path):
    report = with_sample_field(source, tmp_path, "t_ns", lambda ride: ride.samples[EDITED].t_ns + 1_000_000)
    assert [(f.cycle, f.kind) for f in report.findings] == [(EDITED, "timestamp"), (EDITED + 1, "timestamp")]
    assert "is 6000000 ns after the previous sample's, not the 5000000 ns of its sequence step" in \
        report.findings[0].text


def test_a_sample_timestamp_not_increasing_is_found(source, tmp_path):
    report = with_sample_field(source, tmp_path, "t_ns", lambda ride: ride.samples[EDITED - 1].t_ns)
    assert f"cycle {EDITED}: sample t_ns {EDITED * 5_000_000} is not after the previous sample's" in \
        report.findings[0].text


def test_a_logged_sequence_number_the_loop_would_have_dropped_is_found(source, tmp_path):
    report = with_sample_field(source, tmp_path, "seq", lambda ride: ride.samples[EDITED - 1].seq)
    assert any(f.kind == "sequence" and f.cycle == EDITED and "repeats the last accepted one" in f.text
               for f in report.findings)


def test_a_samples_missed_that_the_sequence_numbers_do_not_give_is_a_mismatch(source, tmp_path):
    def missed(m):
        m["samples_missed"] = 1
    report = engine.check(edited(source, tmp_path, lf.TOPIC_SAMPLE, EDITED, missed, crc=True))
    first = report.first_by_field["sample.samples_missed"]
    assert (first.cycle, first.logged, first.recomputed) == (EDITED, 1, 0)


def test_a_duplicated_message_is_named_with_its_cycle_and_log_times(source, tmp_path):
    target = tmp_path / "duplicated.mcap"
    times = {}

    def twice(topic, seq, log_time, data):
        if topic == lf.TOPIC_SAMPLE and seq == EDITED:
            times["t"] = log_time
            return [(seq, log_time, data), (seq, log_time, data)]
        return [(seq, log_time, data)]
    rewrite(source, target, expand=twice)
    with pytest.raises(LogFormatError) as err:
        engine.load_ride(RideLog.open(target))
    text = str(err.value)
    assert (f"the {lf.TOPIC_SAMPLE} message of cycle {EDITED} at log time {times['t']} ns comes again after "
            f"cycle {EDITED} (a duplicated message; the first at log time {times['t']} ns)") in text
    assert "lacks" not in text and "\n" not in text


def test_two_messages_out_of_order_are_named_as_such(source, tmp_path):
    target = tmp_path / "reordered.mcap"
    held, times = [], {}

    def swap(topic, seq, log_time, data):
        if topic == lf.TOPIC_SAMPLE and seq == EDITED:
            held.append((seq, log_time, data))
            return []
        if topic == lf.TOPIC_SAMPLE and seq == EDITED + 1:
            times.update(first=log_time, second=held[0][1])
            return [(seq, log_time, data), held.pop()]
        return [(seq, log_time, data)]
    rewrite(source, target, expand=swap)
    with pytest.raises(LogFormatError) as err:
        engine.load_ride(RideLog.open(target))
    assert (f"the {lf.TOPIC_SAMPLE} message of cycle {EDITED + 1} at log time {times['first']} ns comes before "
            f"the one of cycle {EDITED} at log time {times['second']} ns (messages out of order)") in str(err.value)


def test_htv_replay_check_prints_each_finding_in_one_line_and_exits_1(source, tmp_path):
    def change(m):
        m["status"] = 0x80
    path = edited(source, tmp_path, lf.TOPIC_SAMPLE, EDITED, change, crc=True).path
    proc = htv("replay", str(path), "--check")
    assert proc.returncode == 1, proc.stdout + proc.stderr
    lines = [line for line in proc.stdout.splitlines() if line.startswith("INTEGRITY")]
    assert lines == [f"INTEGRITY (status) cycle {EDITED}: sample status 0x80 has reserved bits 0x80 set"]
    proc = htv("replay", str(path), "--check", "--json")
    assert json.loads(proc.stdout)["findings"][0]["kind"] == "status" and proc.returncode == 1


def test_a_late_periods_that_the_arrival_times_do_not_give_is_a_mismatch(source, tmp_path):
    report = with_sample_field(source, tmp_path, "late_periods", lambda ride: ride.late_periods[EDITED] + 3)
    first = report.first_by_field["sample.late_periods"]
    assert first.cycle == EDITED and first.logged == first.recomputed + 3


def test_a_changed_arrival_time_is_found_in_the_late_periods(source, tmp_path):
    def later(m):
        m["arrival_ns"] += 50_000_000  # 10 periods
    report = engine.check(edited(source, tmp_path, lf.TOPIC_TIMING, EDITED, later))
    first = report.first_by_field["sample.late_periods"]
    assert first.cycle == EDITED and first.recomputed >= first.logged + 9  # 10 periods, less any lateness logged
