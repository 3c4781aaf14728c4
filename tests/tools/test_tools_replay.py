"""`htv replay RIDE.mcap --check`: exact reruns of recorded rides, a changed log failing at
its cycle and field, and every bad input as one line with exit status 2."""

import json

import pytest

from replay import format as logformat

from cli_runner import htv
from log_rewrite import rewrite


def ride(path, *options, duration="5", status=3):
    """A recorded ride ending when its time is over (--stop-time 0: motors cut, exit status 3)."""
    proc = htv("ride", "--duration", duration, "--out", str(path), "--json", "--stop-time", "0", *options)
    assert proc.returncode == status, proc.stderr
    return json.loads(proc.stdout)


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    """(path, ride summary) of fast simulated rides: Kalman 85 kg, Kalman 60 kg, first-order filters."""
    d = tmp_path_factory.mktemp("replay")
    return {"kalman85": (d / "k85.mcap", ride(d / "k85.mcap", "--fast")),
            "kalman60": (d / "k60.mcap", ride(d / "k60.mcap", "--fast", "--rider", "60")),
            # the paper's first-order filters (they ride once the acceleration compensation is bounded)
            "lpf": (d / "lpf.mcap", ride(d / "lpf.mcap", "--fast", "--filter", "lpf"))}


@pytest.mark.parametrize("name", ["kalman85", "kalman60", "lpf"])
def test_check_passes_on_recorded_sim_rides(logs, name):
    path, summary = logs[name]
    proc = htv("replay", str(path), "--check")
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert f"{summary['cycles']} cycles compared" in proc.stdout
    assert "0 mismatches, largest difference 0" in proc.stdout


def test_check_json_prints_one_object(logs):
    path, summary = logs["kalman85"]
    proc = htv("replay", str(path), "--check", "--json")
    assert proc.returncode == 0, proc.stderr
    report = json.loads(proc.stdout)
    assert report["cycles"] == summary["cycles"] == 1000
    assert report["mismatches"] == 0 and report["max_abs_diff"] == 0.0 and report["first_mismatch"] is None
    assert report["timing"]["ride_s"] == pytest.approx(5.0)


def test_a_changed_logged_command_fails_naming_cycle_and_field(logs, tmp_path):
    path, _ = logs["kalman85"]
    changed = tmp_path / "changed.mcap"

    def change(topic, seq, data):
        if topic == logformat.TOPIC_COMMAND and seq == 345:
            message = logformat.decode_message(data)
            message["c_delta"] += 0.5
            return logformat.encode_message(message)
        return data

    rewrite(path, changed, message=change)
    proc = htv("replay", str(changed), "--check")
    assert proc.returncode == 1, proc.stdout + proc.stderr
    assert "MISMATCH at cycle 345" in proc.stdout and "field c_delta" in proc.stdout
    proc = htv("replay", str(changed), "--check", "--json")
    assert proc.returncode == 1
    report = json.loads(proc.stdout)
    assert report["mismatches"] == 1 and report["max_abs_diff"] == pytest.approx(0.5)
    assert report["first_mismatch"]["cycle"] == 345 and report["first_mismatch"]["field"] == "c_delta"


def bad(proc, *words):
    """Exit status 2, one line on stderr naming the problem, no traceback."""
    assert proc.returncode == 2, proc.stdout + proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in proc.stderr, proc.stderr
    for word in words:
        assert word in lines[0]
    return lines[0]


def test_a_newer_format_version_is_refused(logs, tmp_path):
    path, _ = logs["kalman85"]
    newer = tmp_path / "newer.mcap"
    rewrite(path, newer, metadata=lambda name, data: {**data, "format_version": str(logformat.FORMAT_VERSION + 1)}
            if name == logformat.META_FORMAT else data)
    bad(htv("replay", str(newer), "--check"), "newer", str(logformat.FORMAT_VERSION + 1))


def test_an_older_format_version_is_refused_by_replay_and_read_by_inspect(logs, tmp_path):
    path, _ = logs["kalman85"]
    older = tmp_path / "older.mcap"
    rewrite(path, older, metadata=lambda name, data: {**data, "format_version": "1"}
            if name == logformat.META_FORMAT else data)
    bad(htv("replay", str(older), "--check"), "version 1", "record the ride again")
    assert htv("inspect", str(older)).returncode == 0


def test_a_missing_channel_is_refused(logs, tmp_path):
    path, _ = logs["kalman85"]
    missing = tmp_path / "missing.mcap"
    rewrite(path, missing, drop_topic=logformat.TOPIC_COMMAND)
    bad(htv("replay", str(missing), "--check"), "lacks required channels", logformat.TOPIC_COMMAND)


def test_a_log_with_dropped_cycles_is_refused(logs, tmp_path):
    path, _ = logs["kalman85"]
    holed = tmp_path / "holed.mcap"
    rewrite(path, holed, message=lambda topic, seq, data: None if seq == 100 and topic != logformat.TOPIC_EVENTS
            and topic != logformat.TOPIC_SUPERVISOR else data)
    bad(htv("replay", str(holed), "--check"), "lacks /htv/sample messages of cycles 100–100")


def test_not_an_mcap_file_and_a_missing_file_are_refused(tmp_path):
    text = tmp_path / "notes.mcap"
    text.write_text("not a log\n")
    bad(htv("replay", str(text), "--check"), "not an MCAP file")
    bad(htv("replay", str(tmp_path / "absent.mcap"), "--check"), "cannot open")


@pytest.fixture(scope="module")
def paced_log(tmp_path_factory):
    """A ride recorded in real time, so the writer closes a chunk every 0.25 s."""
    path = tmp_path_factory.mktemp("paced") / "paced.mcap"
    ride(path, duration="3")
    return path


def test_a_truncated_log_replays_up_to_where_it_stops(paced_log, tmp_path):
    data = paced_log.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[:len(data) // 2])
    proc = htv("replay", str(cut), "--check", "--json")
    line = bad(proc, "stops early", "cut short by the end of the file")
    report = json.loads(proc.stdout)
    assert 0 < report["cycles"] < 600 and report["mismatches"] == 0
    assert report["truncated_at"]["offset"] > 0
    assert f"replayed up to cycle {report['cycles']}" in line


def test_a_corrupted_log_replays_up_to_the_damage(paced_log, tmp_path):
    data = bytearray(paced_log.read_bytes())
    middle = len(data) // 2
    data[middle:middle + 64] = bytes(64)
    broken = tmp_path / "broken.mcap"
    broken.write_bytes(bytes(data))
    proc = htv("replay", str(broken), "--check")
    bad(proc, "stops early", "damaged")
    assert "0 mismatches" in proc.stdout


def test_replay_without_check_says_what_is_missing(logs):
    path, _ = logs["kalman85"]
    bad(htv("replay", str(path)), "--check")
