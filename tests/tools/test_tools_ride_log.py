"""`htv ride --out`: the recorded ride, its schemas, Ctrl-C, and the bad inputs before arming."""

import json
import signal
import subprocess
import sys
import time

import jsonschema
import pytest

from replay import logformat
from replay.logreader import RideLog

from cli_runner import htv


@pytest.fixture(scope="module")
def ride_log(tmp_path_factory):
    path = tmp_path_factory.mktemp("ride") / "ride.mcap"
    proc = htv("ride", "--duration", "8", "--fast", "--out", str(path), "--json")
    assert proc.returncode == 0, proc.stderr
    return path, json.loads(proc.stdout)


def test_the_log_validates_against_its_schemas_and_matches_the_ride(ride_log):
    path, summary = ride_log
    log = RideLog.open(path)
    assert log.indexed and log.truncated_at is None
    validators = {spec.topic: jsonschema.Draft202012Validator(json.loads(spec.schema_bytes()))
                  for spec in logformat.CHANNELS}
    for topic in logformat.REQUIRED_TOPICS:
        for _, message in log.messages(topic):
            validators[topic].validate(message)
    assert log.counts["/htv/sample"] == summary["cycles"] == 1600
    assert summary["log"]["drops"] == 0 and summary["log"]["errors"] == 0


def test_inspect_summarises_the_log(ride_log):
    path, summary = ride_log
    proc = htv("inspect", str(path), "--json")
    assert proc.returncode == 0, proc.stderr
    info = json.loads(proc.stdout)
    assert info["duration_s"] == pytest.approx(8.0, abs=0.01)
    assert info["channels"]["/htv/command"] == 1600 and info["format_version"] == logformat.FORMAT_VERSION
    assert info["drops"] == 0 and isinstance(info["events"], list) and "overruns" in info


def test_sigint_stops_the_motors_then_closes_the_log(tmp_path):
    path = tmp_path / "interrupted.mcap"
    proc = subprocess.Popen([sys.executable, "-m", "tools.cli", "ride", "--duration", "60", "--out", str(path),
                             "--json"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    time.sleep(3.0)
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=30)
    assert proc.returncode == 0, err
    summary = json.loads(out)
    assert summary["stopped_early"] and 100 < summary["cycles"] < 12000
    log = RideLog.open(path)
    assert log.indexed and log.counts["/htv/sample"] == summary["cycles"]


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
