"""`htv ride --out`: the recorded ride, its schemas, Ctrl-C, and the bad inputs before arming."""

import json
import math
import signal
import subprocess
import sys
import time

import jsonschema
import pytest

from htv_ctrl.config import ControllerConfig
from htv_hw.hal import open_hal
from replay import format as logformat
from replay.log.reader import RideLog
from replay.vehicle.excitation import ride_pipeline
from replay.vehicle.ride import RideLoop

from cli_runner import htv


@pytest.fixture(scope="module")
def ride_log(tmp_path_factory):
    path = tmp_path_factory.mktemp("ride") / "ride.mcap"
    proc = htv("ride", "--duration", "8", "--fast", "--out", str(path), "--json", "--stop-time", "0")
    assert proc.returncode == 3, proc.stderr  # no controlled stop: cut when the ride time is over
    return path, json.loads(proc.stdout)


def test_the_log_validates_against_its_schemas_and_matches_the_ride(ride_log):
    path, summary = ride_log
    log = RideLog.open(path)
    assert log.indexed and log.truncated_at is None
    validators = {spec.topic: jsonschema.validators.validator_for(spec.schema)(spec.schema)
                  for spec in logformat.CHANNELS}
    for topic in logformat.REQUIRED_TOPICS:
        for _, message in log.messages(topic):
            validators[topic].validate(message)
    assert log.counts["/htv/sample"] == summary["cycles"] == 1600
    assert summary["log"]["drops"] == 0 and summary["log"]["errors"] == 0


def test_a_first_order_filter_ride_keeps_nis_as_null_in_every_estimate_and_replays_exactly(tmp_path):
    # the first-order filters have no innovation: nis is NaN on every cycle
    path = tmp_path / "lpf.mcap"
    proc = htv("ride", "--duration", "3", "--fast", "--seed", "1", "--rider", "60", "--filter", "lpf",
               "--out", str(path), "--stop-time", "0")
    assert proc.returncode == 3, proc.stderr
    log = RideLog.open(path)
    estimates = 0
    for topic in logformat.REQUIRED_TOPICS:
        schema = json.loads(log.channels[topic].schema_data)     # the log's own schema, as a generic reader takes it
        validator = jsonschema.validators.validator_for(schema)(schema)
        for _, message in log.raw_messages((topic,)):
            raw = json.loads(message.data)
            validator.validate(raw)
            if topic == logformat.TOPIC_ESTIMATE:
                assert "nis" in raw and raw["nis"] is None
                assert {"field": "nis", "value": "NaN"} in raw["nonfinite"]
                estimates += 1
    assert estimates == log.counts[logformat.TOPIC_SAMPLE] > 500
    assert all(math.isnan(m["nis"]) for _, m in log.messages(logformat.TOPIC_ESTIMATE))
    check = htv("replay", str(path), "--check", "--json")
    assert check.returncode == 0, check.stdout + check.stderr
    report = json.loads(check.stdout)
    assert report["exact"] and report["mismatches"] == 0 and report["cycles"] == estimates


def test_a_simulated_ride_log_carries_the_truth_and_still_replays_exactly(tmp_path):
    path = tmp_path / "pushed.mcap"
    proc = htv("ride", "--duration", "10", "--fast", "--fault", "frames:drop=0.02@0", "--fault",
               "chassis:push=800@6", "--out", str(path), "--json")
    assert proc.returncode == 4, proc.stderr          # the push topples it: fallen
    log = RideLog.open(path)
    schema = logformat.CHANNEL_BY_TOPIC[logformat.TOPIC_TRUTH].schema
    validator = jsonschema.validators.validator_for(schema)(schema)
    truth = list(log.messages(logformat.TOPIC_TRUTH))
    for t_ns, message in truth:
        validator.validate(json.loads(logformat.encode_message(message)))
        assert message["t_ns"] + log.log_time_offset_ns == t_ns  # log time: the wall clock (htv.clock)
    period_ns = 5_000_000
    assert [m["t_ns"] for _, m in truth] == [period_ns * k for k in range(1, len(truth) + 1)]  # every sample
    samples = [m["t_ns"] for _, m in log.messages(logformat.TOPIC_SAMPLE)]
    assert len(samples) < len(truth) and set(samples) <= {m["t_ns"] for _, m in truth}  # dropped frames have truth
    pitch_before = max(abs(m["pitch"]) for _, m in truth if m["t"] < 6.0)
    pitch_after = max(abs(m["pitch"]) for _, m in truth if m["t"] >= 6.0)
    assert pitch_before < math.radians(5.0) < math.radians(10.0) < pitch_after   # the push tips it over
    assert any(m["bridge"] == 0 and m["duty_left"] != 0.0 for _, m in truth)      # it drove before
    check = htv("replay", str(path), "--check", "--json")
    assert check.returncode == 0, check.stdout + check.stderr
    assert json.loads(check.stdout)["mismatches"] == 0
    # the same ride again in this process: the logged truth is the simulator's, bit for bit
    again = []
    with open_hal("sim", rate_hz=200.0, paced=False, rider="85", scenario="lean-and-turn", seed=0,
                  faults=["frames:drop=0.02@0", "chassis:push=800@6"]) as hal:
        hal.vehicle.on_sample = again.append
        RideLoop(hal, ride_pipeline(ControllerConfig())).run(10.0)
    assert [m for _, m in truth] == [s._asdict() for s in again]


def test_inspect_summarises_the_log(ride_log):
    path, summary = ride_log
    proc = htv("inspect", str(path), "--json")
    assert proc.returncode == 0, proc.stderr
    info = json.loads(proc.stdout)
    assert info["duration_s"] == pytest.approx(8.0, abs=0.01)
    assert info["channels"]["/htv/command"] == 1600 and info["format_version"] == logformat.FORMAT_VERSION
    assert info["drops"] == 0 and isinstance(info["events"], list) and "overruns" in info
    gaps = info["gaps"]
    assert (gaps["missing_seq"], gaps["sequence_restarts"], gaps["out_of_sequence"], gaps["samples_dropped"]) == \
        (0, 0, 0, 0) and gaps["max_late_periods"] == summary["max_late_periods"]
    text = htv("inspect", str(path)).stdout
    assert "0 missing sequence numbers, 0 restarts, 0 dropped by the ride loop (duplicates, late)" in text


def interrupted_ride(path, signals, *args):
    """A real-time ride sent ``signals`` (SIGINT / SIGTERM) 3 s in, 0.1 s apart; (exit status, summary, log)."""
    proc = subprocess.Popen([sys.executable, "-m", "tools.cli", "ride", "--duration", "60", "--out", str(path),
                             "--json", *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    time.sleep(3.0)
    for sig in signals:
        proc.send_signal(sig)
        time.sleep(0.1)
    out, err = proc.communicate(timeout=60)
    assert err == "" or proc.returncode, err
    return proc.returncode, json.loads(out), RideLog.open(path)


def loop_events(log):
    return [m["message"] for _, m in log.messages("/htv/events") if m["name"] == "loop"]


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_a_signal_asks_for_a_controlled_stop_within_the_stop_time_then_closes_the_log(tmp_path, sig):
    # the supervisor of this code does not answer the stop request yet: the stop runs its
    # whole --stop-time (1 s = 200 cycles), the request logged on every one, then cuts
    status, summary, log = interrupted_ride(tmp_path / "interrupted.mcap", [sig], "--stop-time", "1")
    assert summary["stopped_early"] and 100 < summary["cycles"] < 12000
    assert log.indexed and log.counts["/htv/sample"] == summary["cycles"]
    requests = [m["stop_request"] for _, m in log.messages("/htv/sample")]
    assert requests.count(2) == summary["stop_cycles"] == 200 and requests[-200:] == [2] * 200
    events = loop_events(log)
    assert any(e.startswith("ride end requested: operator stop") for e in events)
    assert any(e.startswith("controlled stop cut short: not at rest and disarmed after 1 s") for e in events)
    assert (summary["stop"], status) == ("cut", 3)


def test_a_second_sigint_cuts_at_once(tmp_path):
    status, summary, log = interrupted_ride(tmp_path / "cut.mcap", [signal.SIGINT, signal.SIGINT])
    assert (summary["stop"], status) == ("cut", 3)
    assert 0 < summary["stop_cycles"] < 200   # 0.1 s between the two signals, not the 15 s stop time
    assert any(e.startswith("controlled stop cut short: a second stop request") for e in loop_events(log))


def test_a_ride_that_ends_at_rest_and_disarmed_is_a_completed_stop_with_status_0(tmp_path):
    # the README's ride: standing still for the ride time, then the controlled stop brings the
    # vehicle to rest and disarms it
    path = tmp_path / "rest.mcap"
    proc = htv("ride", "--duration", "20", "--fast", "--json", "--out", str(path))
    assert proc.returncode == 0, proc.stderr
    summary = json.loads(proc.stdout)
    assert (summary["stop"], summary["final_mode"]) == ("completed", "DISARMED")
    log = RideLog.open(path)
    modes = [m["mode"] for _, m in log.messages("/htv/supervisor")]
    assert "RUNNING" in modes and modes[-1] != "RUNNING"
    assert any(e.startswith("controlled stop complete: at rest and disarmed") for e in loop_events(log))


def test_a_ride_that_never_armed_is_no_completed_stop(tmp_path):
    # the tilt sensor disconnected from the start: the supervisor never arms (status 8, never armed)
    path = tmp_path / "never.mcap"
    proc = htv("ride", "--duration", "2", "--fast", "--json", "--fault", "tilt:disconnect@0", "--out", str(path))
    assert proc.returncode == 8, proc.stderr
    summary = json.loads(proc.stdout)
    assert (summary["stop"], summary["final_mode"]) == ("never armed", "DISARMED")
    assert "RUNNING" not in [m["mode"] for _, m in RideLog.open(path).messages("/htv/supervisor")]


def test_help_lists_the_exit_statuses():
    out = htv("ride", "--help").stdout
    for line in ("0  completed", "0  operator", "3  cut", "4  fallen", "5  link lost", "6  log error", "8  never armed"):
        assert line in out


@pytest.mark.parametrize("out,extra,message", [
    ("/nonexistent-dir/ride.mcap", (), "--out /nonexistent-dir/ride.mcap: no directory /nonexistent-dir"),
    ("/dev/full", ("--force",), "/dev/full"),
    ("EXISTING", (), "already exists (use --force to overwrite it)"),
])
def test_bad_output_is_refused_before_arming(tmp_path, out, extra, message):
    if out == "EXISTING":
        existing = tmp_path / "ride.mcap"
        existing.write_bytes(b"keep me")
        out = str(existing)
    proc = htv("ride", "--duration", "2", "--fast", "--out", out, *extra, "--json")
    assert proc.returncode == 2 and message in proc.stderr and "Traceback" not in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1
    assert proc.stdout == ""  # no ride happened
    if "already exists" in message:
        assert (tmp_path / "ride.mcap").read_bytes() == b"keep me"
