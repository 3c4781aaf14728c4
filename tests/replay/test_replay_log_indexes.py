"""Every log kind htv writes — a closed ride log, a recovered log, a what-if output — carries
the message indexes: each chunk index lists, for every channel with messages in that chunk,
the offset of a message index record that holds exactly that channel's messages (log time,
offset in the chunk).  The reference reader (``@mcap/core``'s McapIndexedReader, which
Foxglove uses) refuses a log whose chunk indexes lack them; where ``node`` and ``npm`` are
at hand, each kind is read through it too (``mcap_counts.js``, the packages installed once
into a cache directory outside the repository) and must give the Python readers' counts."""

import io
import json
import os
import shutil
import subprocess
import zlib
from collections import Counter
from pathlib import Path

import pytest
import zstandard
from mcap.reader import make_reader
from mcap.records import Message, MessageIndex
from mcap.stream_reader import StreamReader

from replay import format as lf
from replay.log import reader as logreader
from replay.log.reader import RideLog
from replay.log.recover import recover

from cli_runner import htv


def _record(data: bytes):
    """The first MCAP record of ``data`` (records without magic)."""
    return next(StreamReader(io.BytesIO(data), skip_magic=True, emit_chunks=True).records)


def _chunk_messages(chunk) -> dict[int, list[tuple[int, int]]]:
    """{channel id: [(log time, offset in the uncompressed chunk)]} of a chunk's message records."""
    assert chunk.compression == "zstd"
    data = zstandard.decompress(chunk.data, max_output_size=chunk.uncompressed_size)
    assert zlib.crc32(data) == chunk.uncompressed_crc
    found: dict[int, list[tuple[int, int]]] = {}
    pos = 0
    while pos < len(data):
        opcode, length = data[pos], int.from_bytes(data[pos + 1:pos + 9], "little")
        if opcode == 0x05:  # a message record
            message = _record(data[pos:pos + 9 + length])
            assert isinstance(message, Message)
            found.setdefault(message.channel_id, []).append((message.log_time, pos))
        pos += 9 + length
    return found


def index_problems(path) -> list[str]:
    """What is wrong with the message indexes of the MCAP file ``path`` (empty: nothing)."""
    data = path.read_bytes()
    summary = make_reader(io.BytesIO(data)).get_summary()
    assert summary is not None and summary.chunk_indexes, f"{path} has no chunk indexes"
    problems = []
    for n, index in enumerate(summary.chunk_indexes):
        chunk = _record(data[index.chunk_start_offset:index.chunk_start_offset + index.chunk_length])
        messages = _chunk_messages(chunk)
        if set(index.message_index_offsets) != set(messages):
            problems.append(f"chunk {n}: message indexes for channels {sorted(index.message_index_offsets)}, "
                            f"messages on {sorted(messages)}")
        start = index.chunk_start_offset + index.chunk_length
        for channel_id, offset in index.message_index_offsets.items():
            if not start <= offset < start + index.message_index_length:
                problems.append(f"chunk {n}: the message index of channel {channel_id} lies outside the chunk's")
                continue
            record = _record(data[offset:start + index.message_index_length])
            if not isinstance(record, MessageIndex) or record.channel_id != channel_id:
                problems.append(f"chunk {n}: the offset of channel {channel_id} points at {record!r}")
            elif sorted(record.records) != sorted(messages.get(channel_id, [])):
                problems.append(f"chunk {n}: the message index of channel {channel_id} does not list its messages")
    return problems


@pytest.fixture(scope="module")
def recovered(sim_ride_log, tmp_path_factory):
    """A recovered log: the simulated ride cut in half (a crashed file), then recovered."""
    where = tmp_path_factory.mktemp("indexes")
    cut = where / "cut.mcap"
    data = sim_ride_log.read_bytes()
    cut.write_bytes(data[:len(data) // 2])
    report = recover(cut, where / "fixed.mcap")
    assert report.stopped_at is not None and report.messages > 0
    return report.target


@pytest.fixture(scope="module")
def whatif_output(sim_ride_log, tmp_path_factory):
    out = tmp_path_factory.mktemp("indexes") / "whatif.mcap"
    proc = htv("replay", str(sim_ride_log), "--filter", "lpf", "--out", str(out))
    assert proc.returncode == 0, proc.stderr
    return out


@pytest.fixture(scope="module")
def logs(sim_ride_log, recovered, whatif_output):
    return {"closed ride log": sim_ride_log, "recovered log": recovered, "what-if output": whatif_output}


KINDS = ["closed ride log", "recovered log", "what-if output"]


@pytest.mark.parametrize("kind", KINDS)
def test_every_chunk_index_lists_the_message_indexes_of_its_channels(kind, logs):
    assert index_problems(logs[kind]) == []


@pytest.fixture(scope="module")
def unindexed(sim_ride_log, tmp_path_factory):
    """The simulated ride rewritten without message indexes (as logs were before they had them)."""
    from mcap.writer import IndexType, Writer

    bare = tmp_path_factory.mktemp("indexes") / "bare.mcap"
    with open(sim_ride_log, "rb") as f, open(bare, "wb") as out:
        reader = make_reader(f)
        writer = Writer(out, index_types=IndexType.CHUNK | IndexType.METADATA)
        writer.start(profile="htv")
        ids: dict[int, int] = {}
        for schema, channel, message in reader.iter_messages(log_time_order=False):  # file order
            if channel.id not in ids:
                schema_id = writer.register_schema(schema.name, schema.encoding, schema.data)
                ids[channel.id] = writer.register_channel(channel.topic, channel.message_encoding, schema_id)
            writer.add_message(ids[channel.id], message.log_time, message.data, message.publish_time,
                               message.sequence)
        for record in reader.iter_metadata():
            writer.add_metadata(record.name, dict(record.metadata))
        writer.finish()
    return bare


def test_the_check_finds_a_chunk_index_without_message_indexes(unindexed):
    assert index_problems(unindexed)


# -- through the reference TypeScript reader ---------------------------------------------
#: the npm packages mcap_counts.js needs, pinned
NODE_PACKAGES = ("@mcap/core@2.2.2", "@mcap/nodejs@1.0.2", "@foxglove/wasm-zstd@1.0.1")
_SCRIPT = Path(__file__).with_name("mcap_counts.js")
_NPM_TIMEOUT_S = 120


def _node_environment(directory: Path) -> dict:
    return {**os.environ, "NODE_PATH": str(directory / "node_modules")}


def _node_ready(directory: Path) -> bool:
    """The packages of :data:`NODE_PACKAGES` load in node from ``directory``."""
    names = [spec.rsplit("@", 1)[0] for spec in NODE_PACKAGES]
    check = ";".join(f"require({json.dumps(name)})" for name in names)
    done = subprocess.run(["node", "-e", check], env=_node_environment(directory), capture_output=True, timeout=60)
    return done.returncode == 0


@pytest.fixture(scope="session")
def mcap_reader_js():
    """The directory whose node_modules holds :data:`NODE_PACKAGES` (installed there once,
    under the user's cache directory, never in the repository); the test skips, saying why,
    without node, npm or the packages."""
    for tool in ("node", "npm"):
        if shutil.which(tool) is None:
            pytest.skip(f"the reference-reader test needs {tool}, which is not on PATH")
    cache = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    directory = cache / "htv-node"
    try:
        if _node_ready(directory):
            return directory
        directory.mkdir(parents=True, exist_ok=True)
        done = subprocess.run(["npm", "install", "--prefix", str(directory), "--no-audit", "--no-fund", "--no-save",
                               "--fetch-retries=1", "--fetch-timeout=20000", "--fetch-retry-maxtimeout=10000",
                               *NODE_PACKAGES], capture_output=True, text=True, timeout=_NPM_TIMEOUT_S)
    except subprocess.TimeoutExpired as err:
        pytest.skip(f"the reference-reader test could not install {' '.join(NODE_PACKAGES)}: "
                    f"{err.cmd[0]} took more than {err.timeout:g} s")
    except OSError as err:
        pytest.skip(f"the reference-reader test could not install {' '.join(NODE_PACKAGES)} into {directory}: {err}")
    if done.returncode != 0 or not _node_ready(directory):
        lines = done.stderr.strip().splitlines() or ["the packages do not load"]
        reason = next((line for line in lines if "reason:" in line), lines[0])  # npm: the request that failed
        pytest.skip(f"the reference-reader test could not install {' '.join(NODE_PACKAGES)}: {reason}")
    return directory


def _js_counts(directory: Path, path: Path) -> subprocess.CompletedProcess:
    return subprocess.run(["node", str(_SCRIPT), str(path)], env=_node_environment(directory), capture_output=True,
                          text=True, timeout=120)


def _python_counts(path: Path) -> dict[str, int]:
    """Messages per topic as the mcap Python library's reader reads them."""
    with open(path, "rb") as f:
        return dict(Counter(channel.topic for _, channel, _ in make_reader(f).iter_messages()))


@pytest.mark.parametrize("kind", KINDS)
def test_the_reference_reader_reads_every_message_of_every_log_kind(kind, logs, mcap_reader_js):
    path = logs[kind]
    done = _js_counts(mcap_reader_js, path)
    assert done.returncode == 0, done.stderr
    counts = json.loads(done.stdout)
    assert counts == _python_counts(path)
    if kind != "what-if output":  # a ride log: RideLog's counts (from the statistics) and its scan's agree
        log = RideLog.open(path)
        assert counts == {topic: n for topic, n in log.counts.items() if n}
        assert counts == dict(Counter(topic for topic, _ in log.raw_messages()))


def test_the_reference_reader_refuses_a_log_without_message_indexes(unindexed, mcap_reader_js):
    """What the test above guards against: the reader's error on the logs before the indexes."""
    done = _js_counts(mcap_reader_js, unindexed)
    assert done.returncode == 1 and "chunk index without message indexes" in done.stderr


# -- reading by the message indexes ------------------------------------------------------
_SOME = (lf.TOPIC_SAMPLE, lf.TOPIC_COMMAND, lf.TOPIC_SUPERVISOR, lf.TOPIC_EVENTS)


def _file_order(channels) -> list[tuple[str, int]]:
    """(topic, index in its channel) of every message read, in the order of their positions."""
    return [(topic, k) for _, topic, k in sorted((position, topic, k) for topic, messages in channels.items()
                                                 for k, position in enumerate(messages.positions))]


def test_a_closed_log_is_read_by_its_message_indexes_as_a_scan_reads_it(sim_ride_log, unindexed, monkeypatch):
    scanned = RideLog.open(unindexed).read_channels(_SOME)  # no message indexes: the scan
    assert scanned[lf.TOPIC_SAMPLE].data

    def no_scan(*_):
        raise AssertionError("a closed log with message indexes was scanned")

    monkeypatch.setattr(logreader._Scan, "gather", no_scan)
    log = RideLog.open(sim_ride_log)
    indexed = log.read_channels(_SOME)
    for topic in _SOME:
        assert indexed[topic].data == scanned[topic].data
        assert indexed[topic].sequences == scanned[topic].sequences
        assert indexed[topic].log_times == scanned[topic].log_times
    assert _file_order(indexed) == _file_order(scanned)
    assert log.truncated_at is None


def test_a_damaged_chunk_of_a_closed_log_is_read_up_to_it_as_a_scan_does(sim_ride_log, tmp_path):
    data = bytearray(sim_ride_log.read_bytes())
    last = make_reader(io.BytesIO(bytes(data))).get_summary().chunk_indexes[-1]
    data[last.chunk_start_offset + last.chunk_length // 2] ^= 0xFF
    damaged = tmp_path / "damaged.mcap"
    damaged.write_bytes(bytes(data))
    log = RideLog.open(damaged)
    assert log.indexed and log.truncated_at is None
    samples = log.read_channels((lf.TOPIC_SAMPLE,))[lf.TOPIC_SAMPLE]
    whole = RideLog.open(sim_ride_log).read_channels((lf.TOPIC_SAMPLE,))[lf.TOPIC_SAMPLE]
    assert 0 < len(samples.data) < len(whole.data) and samples.data == whole.data[:len(samples.data)]
    assert log.truncated_at is not None and log.truncated_at.offset == last.chunk_start_offset
