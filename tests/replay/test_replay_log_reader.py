"""Reading ride logs that are complete, cut short, corrupted, foreign or too new; recover()."""

import importlib.util
import io
from pathlib import Path

import pytest
from mcap.reader import make_reader
from mcap.writer import Writer

from htv_ctrl.config import ControllerConfig
from htv_ctrl.errors import ConfigError, LogFormatError
from htv_hw.devices import DeviceSet
from replay import format as lf
from replay.log.reader import RideLog
from replay.log.recover import META_RECOVERY, recover

_spec = importlib.util.spec_from_file_location("replay_log_recording",
                                               Path(__file__).with_name("test_replay_log_recorder.py"))
recording = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(recording)


@pytest.fixture(scope="module")
def log_bytes(tmp_path_factory):
    path = tmp_path_factory.mktemp("reader") / "ride.mcap"
    recording.record_log(path, 1200)  # more than one chunk (the writer closes one per 1 MB or 0.25 s)
    return path.read_bytes()


def _middle_of_last_chunk(data: bytes) -> int:
    """A byte offset inside the file's last chunk."""
    chunks = make_reader(io.BytesIO(data)).get_summary().chunk_indexes
    assert len(chunks) >= 2
    return chunks[-1].chunk_start_offset + chunks[-1].chunk_length // 2


def _write(tmp_path, data: bytes, name="cut.mcap") -> Path:
    path = tmp_path / name
    path.write_bytes(data)
    return path


def test_a_log_cut_short_reads_up_to_its_last_whole_chunk_and_says_where(tmp_path, log_bytes):
    full = RideLog.open(_write(tmp_path, log_bytes, "full.mcap"))
    all_samples = list(full.messages(lf.TOPIC_SAMPLE))
    log = RideLog.open(_write(tmp_path, log_bytes[:_middle_of_last_chunk(log_bytes)]))
    assert not log.indexed and log.truncated_at is not None
    assert "cut short by the end of the file" in log.truncated_at.reason
    samples = list(log.messages(lf.TOPIC_SAMPLE))
    assert 0 < len(samples) < len(all_samples) and samples == all_samples[:len(samples)]
    assert log.truncated_at.log_time_ns >= samples[-1][0]
    assert log.counts[lf.TOPIC_SAMPLE] == len(samples)
    assert log.controller_config() == full.controller_config()


def test_a_closed_log_missing_only_its_last_bytes_keeps_every_message(tmp_path, log_bytes):
    log = RideLog.open(_write(tmp_path, log_bytes[:-3]))
    assert not log.indexed and log.counts[lf.TOPIC_SAMPLE] == 1200


def test_corruption_inside_a_closed_log_stops_reading_there(tmp_path, log_bytes):
    damaged = bytearray(log_bytes)
    damaged[_middle_of_last_chunk(log_bytes)] ^= 0xFF
    log = RideLog.open(_write(tmp_path, bytes(damaged)))
    assert log.indexed and log.truncated_at is None  # the summary is intact
    samples = list(log.messages(lf.TOPIC_SAMPLE))
    assert 0 < len(samples) < 1200
    assert "damaged" in log.truncated_at.reason and log.truncated_at.offset < _middle_of_last_chunk(log_bytes)


@pytest.mark.parametrize("data, words", [
    (b"", "is empty"),
    (b"time,theta\n0,0.1\n", "is not an MCAP file"),
    (b"\x89MCAP0\r\n", "no htv.format metadata"),
])
def test_what_is_no_mcap_ride_log_at_all_is_one_line(tmp_path, data, words):
    with pytest.raises(LogFormatError, match=words) as err:
        RideLog.open(_write(tmp_path, data))
    assert "\n" not in str(err.value)


def test_a_missing_file_is_one_line(tmp_path):
    with pytest.raises(LogFormatError, match="No such file"):
        RideLog.open(tmp_path / "nothing.mcap")


def _hand_made_log(path: Path, format_version: int, topics) -> Path:
    records = lf.metadata_records(ControllerConfig(), DeviceSet(), {})
    records[lf.META_FORMAT]["format_version"] = str(format_version)
    with open(path, "wb") as f:
        writer = Writer(f)
        writer.start(profile=lf.PROFILE)
        for spec in lf.CHANNELS:
            if spec.topic in topics:
                schema_id = writer.register_schema(spec.schema_name, lf.SCHEMA_ENCODING, spec.schema_bytes())
                writer.register_channel(spec.topic, lf.MESSAGE_ENCODING, schema_id)
        for name, record in records.items():
            writer.add_metadata(name, record)
        writer.finish()
    return path


def test_a_newer_format_version_names_both_versions(tmp_path):
    path = _hand_made_log(tmp_path / "new.mcap", lf.FORMAT_VERSION + 1, lf.REQUIRED_TOPICS)
    with pytest.raises(LogFormatError) as err:
        RideLog.open(path)
    assert f"version {lf.FORMAT_VERSION + 1}" in str(err.value) and f"version {lf.FORMAT_VERSION} " in str(err.value)


def test_missing_channels_are_named(tmp_path):
    path = _hand_made_log(tmp_path / "few.mcap", lf.FORMAT_VERSION, (lf.TOPIC_SAMPLE, lf.TOPIC_EVENTS))
    with pytest.raises(LogFormatError) as err:
        RideLog.open(path)
    assert "lacks required channels" in str(err.value)
    assert lf.TOPIC_COMMAND in str(err.value) and lf.TOPIC_SAMPLE not in str(err.value)


def test_recover_rebuilds_a_cut_log_into_a_complete_indexed_copy(tmp_path, log_bytes):
    broken = _write(tmp_path, log_bytes[:_middle_of_last_chunk(log_bytes)])
    source = RideLog.open(broken)
    report = recover(broken, tmp_path / "fixed.mcap")
    fixed = RideLog.open(tmp_path / "fixed.mcap")
    assert fixed.indexed and fixed.truncated_at is None
    assert report.messages == sum(source.counts.values()) and report.counts == fixed.counts == source.counts
    assert report.stopped_at == source.truncated_at
    for topic in lf.REQUIRED_TOPICS:
        assert list(fixed.messages(topic)) == list(source.messages(topic))
    assert fixed.config == source.config and fixed.devices == source.devices and fixed.scenario == source.scenario
    assert fixed.metadata[META_RECOVERY]["source"] == str(broken)


def test_recover_refuses_an_existing_target_without_force_and_its_own_source(tmp_path, log_bytes):
    broken = _write(tmp_path, log_bytes[:_middle_of_last_chunk(log_bytes)])
    target = _write(tmp_path, b"keep me", "fixed.mcap")
    with pytest.raises(ConfigError, match="already exists"):
        recover(broken, target)
    assert target.read_bytes() == b"keep me"
    with pytest.raises(ConfigError, match="the broken log itself"):
        recover(broken, broken, force=True)
    recover(broken, target, force=True)
    assert RideLog.open(target).indexed
    assert [p.name for p in tmp_path.iterdir() if p.name.endswith(".part")] == []
