"""``htv inspect`` and ``htv log recover`` through the real command line (subprocesses)."""

import importlib.util
import io
import json
import re
import subprocess
import sys
from pathlib import Path

import pytest
from mcap.reader import make_reader

from replay import format as lf
from replay.log.reader import RideLog

REPO = Path(__file__).resolve().parents[2]
_spec = importlib.util.spec_from_file_location(
    "replay_log_recording", REPO / "tests" / "replay" / "test_replay_log_recorder.py")
recording = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(recording)


def htv(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "tools.cli", *map(str, args)], capture_output=True, text=True,
                          cwd=REPO)


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    folder = tmp_path_factory.mktemp("cli")
    recording.record_log(folder / "ride.mcap", 1000)
    data = (folder / "ride.mcap").read_bytes()
    last = make_reader(io.BytesIO(data)).get_summary().chunk_indexes[-1]
    (folder / "broken.mcap").write_bytes(data[:last.chunk_start_offset + last.chunk_length // 2])
    return folder


def test_inspect_prints_the_summary(logs):
    done = htv("inspect", logs / "ride.mcap")
    assert done.returncode == 0, done.stderr
    out = done.stdout
    assert f"htv ride log format {lf.FORMAT_VERSION}" in out and "duration 5.000 s" in out
    assert re.search(r"/htv/sample +1000 +200\.0 Hz", out)
    assert "0 gaps > 1.5 periods" in out and "deadline overruns: 10" in out and "recorder drops: 0" in out
    assert "WARNING supervisor: tilt sensor disconnected" in out and "running (armed)" in out
    assert "configuration (TOML):" in out and "rate_hz = 200.0" in out


def test_inspect_json_has_the_promised_keys(logs):
    done = htv("inspect", logs / "ride.mcap", "--json")
    assert done.returncode == 0, done.stderr
    summary = json.loads(done.stdout)
    assert summary["duration_s"] == pytest.approx(5.0) and summary["format_version"] == lf.FORMAT_VERSION
    assert summary["channels"][lf.TOPIC_SAMPLE] == 1000 and summary["channels"][lf.TOPIC_EVENTS] == 1
    assert summary["overruns"] == 10 and summary["drops"] == 0 and len(summary["events"]) == 1
    assert summary["config"]["rate_hz"] == 200.0 and summary["truncated_at"] is None


def test_inspect_says_where_a_broken_log_stops(logs):
    done = htv("inspect", logs / "broken.mcap")
    assert done.returncode == 0, done.stderr
    assert "NOT COMPLETE: unreadable from byte" in done.stdout and "htv log recover" in done.stdout
    # on the samples' clock (the ride's seconds), not the log time (the wall clock since 1970)
    after = float(done.stdout.split(", after sample time ")[1].split(" s:")[0])
    assert 0.0 < after < 600.0
    summary = json.loads(htv("inspect", logs / "broken.mcap", "--json").stdout)["truncated_at"]
    assert summary["sample_time_ns"] == round(after * 1e9) and f"after sample time {after:.3f} s" in summary["text"]


def test_log_recover_writes_an_indexed_copy_and_reports_it(logs, tmp_path):
    fixed = tmp_path / "fixed.mcap"
    done = htv("log", "recover", logs / "broken.mcap", fixed)
    assert done.returncode == 0, done.stderr
    broken = RideLog.open(logs / "broken.mcap")
    assert f"saved {sum(broken.counts.values())} messages into {fixed}" in done.stdout
    assert f"stopped being readable at byte {broken.truncated_at.offset}" in done.stdout
    # on the samples' clock (the ride's seconds), not the log time (the wall clock since 1970)
    after = float(done.stdout.split("(after sample time ")[1].split(" s)")[0])
    assert 0.0 < after < 600.0
    assert RideLog.open(fixed).indexed


@pytest.mark.parametrize("case", ["missing", "not_mcap", "exists", "no_action"])
def test_bad_input_is_one_line_and_exit_2_without_traceback(logs, tmp_path, case):
    (tmp_path / "notes.txt").write_text("not a log\n")
    (tmp_path / "taken.mcap").write_bytes(b"keep")
    args = {"missing": ("inspect", tmp_path / "gone.mcap"),
            "not_mcap": ("inspect", tmp_path / "notes.txt"),
            "exists": ("log", "recover", logs / "broken.mcap", tmp_path / "taken.mcap"),
            "no_action": ("log",)}[case]
    done = htv(*args)
    assert done.returncode == 2
    assert "Traceback" not in done.stderr and len(done.stderr.strip().splitlines()) == 1
    assert {"missing": "No such file", "not_mcap": "not an MCAP file", "exists": "already exists (use --force",
            "no_action": "required"}[case] in done.stderr
