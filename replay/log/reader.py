"""Reading ride logs: metadata, messages in order, counts, and where a broken file stops.

:meth:`RideLog.open` takes a closed (indexed) log from its MCAP summary without reading
the data, and a crashed (non-indexed) one by one pass over its records with the mcap
package's stream reader, up to the first record it cannot read.  Messages are read the
same way for both: in file order (the order the recorder got them), decoded with
:func:`replay.format.decode_message`, so floats are exactly the recorded ones.
:meth:`RideLog.read_channels` reads whole channels in one pass into lists, undecoded —
what a replay reads, without building a record per message.

A log that stops early — killed mid-write, cut short, corrupted — is read up to its last
good record and says so in :attr:`RideLog.truncated_at` (found at open for a crashed
file, while reading messages for damage inside a closed one).  What cannot be read at
all raises :class:`~htv_ctrl.errors.LogFormatError` with one line.
"""

from __future__ import annotations

import dataclasses
import io
import json
import os
import struct
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Iterator, NamedTuple

import lz4.frame
import numpy as np
import zstandard
from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.reader import SeekingReader
from mcap.records import Channel, Chunk, ChunkIndex, Message, Metadata, Schema
from mcap.stream_reader import StreamReader

from htv_ctrl.errors import LogFormatError
from htv_hw.sequence import SequenceTracker
from replay import format as lf

_MAGIC = b"\x89MCAP0\r\n"
_MESSAGE, _SCHEMA, _CHANNEL = int(Opcode.MESSAGE), int(Opcode.SCHEMA), int(Opcode.CHANNEL)
#: a record longer than this is taken as corruption, not read [bytes]
_RECORD_SIZE_LIMIT = 1 << 30


@dataclass(frozen=True, slots=True)
class Truncation:
    """Where a log stops being readable: ``offset`` [byte] of the first unreadable
    record, ``log_time_ns`` [ns] of the last message read before it (None if none), the
    ``reason``, and the log's ``offset_ns`` (log time − sample time, the ride's own
    clock, :attr:`RideLog.log_time_offset_ns`; set by :class:`RideLog`) [ns], so the text
    says the time on the ride's clock, not the wall clock log time is on."""

    offset: int
    log_time_ns: int | None
    reason: str
    offset_ns: int = 0

    def __str__(self) -> str:
        after = (f", after sample time {(self.log_time_ns - self.offset_ns) / 1e9:.3f} s"
                 if self.log_time_ns is not None else "")
        return f"unreadable from byte {self.offset}{after}: {self.reason}"


@dataclass(frozen=True, slots=True)
class ChannelInfo:
    """A channel as the file declares it, with its schema (what a copy needs)."""

    topic: str
    message_encoding: str
    schema_name: str
    schema_encoding: str
    schema_data: bytes
    metadata: dict[str, str] = field(default_factory=dict)


@dataclass(frozen=True, slots=True)
class LogMessage:
    """One decoded message: its ``topic``, ``log_time_ns`` [ns] and ``data``."""

    topic: str
    log_time_ns: int
    data: dict


def open_file(path: Path):
    """The ride log ``path`` opened for binary reading, its MCAP magic checked; raises
    :class:`~htv_ctrl.errors.LogFormatError` with one line when it cannot be."""
    try:
        f = open(path, "rb")
    except OSError as err:
        raise LogFormatError(f"cannot open ride log {path}: {err.strerror or err}") from None
    try:
        magic = f.read(len(_MAGIC))
    except OSError as err:  # a file that opens but cannot be read (/proc/self/mem, a failing disk)
        f.close()
        raise LogFormatError(f"cannot read ride log {path}: {err.strerror or err}") from None
    if magic != _MAGIC:
        f.close()
        what = "empty" if not magic else "not an MCAP file (bad magic bytes)"
        raise LogFormatError(f"ride log {path} is {what}")
    f.seek(0)
    return f


class RawMessage(NamedTuple):
    """An undecoded message record: as MCAP stores it."""

    channel_id: int
    sequence: int
    log_time: int
    publish_time: int
    data: bytes


class ChannelMessages(NamedTuple):
    """The undecoded messages of one channel, read whole (:meth:`RideLog.read_channels`):
    per message, in file order, its MCAP ``sequences`` [1], ``log_times`` [ns], JSON
    ``data`` and ``positions`` (a number that increases in file order across all the
    channels read in that pass, so messages of different channels can be set in order;
    not dense) [1]."""

    sequences: list[int]
    log_times: list[int]
    data: list[bytes]
    positions: list[int]


_RECORD_HEAD = struct.Struct("<BQ")     # opcode, length
_MESSAGE_HEAD = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time
#: a message record's head up to its log time: opcode, length, channel id, sequence, log time
_MESSAGE_RECORD_HEAD = struct.Struct("<BQHIQ")


def _chunk_data(chunk: Chunk) -> bytes:
    """The chunk's records, decompressed and checked against its CRC."""
    if chunk.compression == "zstd":
        data = zstandard.decompress(chunk.data, max_output_size=chunk.uncompressed_size)
    elif chunk.compression == "lz4":
        data = lz4.frame.decompress(chunk.data)
    elif chunk.compression == "":
        data = chunk.data
    else:
        raise LogFormatError(f"unsupported chunk compression {chunk.compression!r}")
    if chunk.uncompressed_crc and zlib.crc32(data) != chunk.uncompressed_crc:
        raise LogFormatError("chunk CRC mismatch")
    return data


class _SkippedRecord:
    """A record :class:`_RecordReader` passed over unread."""

    __slots__ = ()


_SKIPPED = _SkippedRecord()


class _RecordReader(StreamReader):
    """mcap's stream reader that passes over message index records unread: a scan finds
    the messages in the chunks themselves, and building one tuple per index entry would
    cost a long log's scan a twentieth of its time."""

    def _read_record(self, opcode: int, length: int):
        if opcode == Opcode.MESSAGE_INDEX:
            self._stream.read(length)
            return _SKIPPED
        if opcode == 0:  # reserved by MCAP: zeroed bytes, not a record to pass over
            raise LogFormatError("the bytes are zeroed")
        return super()._read_record(opcode, length)


#: a chunk record's head: opcode, length, message start and end time, uncompressed size and CRC, compression length
_CHUNK_HEAD = struct.Struct("<BQQQQII")


def _next_chunk(f, start: int) -> int | None:
    """The offset [byte] of the first chunk record at or after ``start`` that parses and
    passes its CRC (a CRC of 0, "not computed", does not count), or None: where a scan
    picks up again after damage."""
    f.seek(start)
    buf = f.read()
    at = 0
    while True:
        at = buf.find(b"\x06", at)
        if at < 0 or at + _CHUNK_HEAD.size > len(buf):
            return None
        _, length, _, _, _, crc, name = _CHUNK_HEAD.unpack_from(buf, at)
        end, records_at = at + 9 + length, at + _CHUNK_HEAD.size + name + 8
        # the records' length field follows the compression name: it must close the record exactly
        if crc and name <= 4 and records_at <= end <= len(buf) and \
                struct.unpack_from("<Q", buf, records_at - 8)[0] == end - records_at:
            try:
                _chunk_data(Chunk.read(ReadDataStream(io.BytesIO(buf[at + 9:end]))))
                return start + at
            except Exception:  # a byte 0x06 that is no intact chunk
                pass
        at += 1


class _Scan:
    """One pass over a file's records: yields its messages and collects schemas,
    channels and metadata; stops at the first unreadable record and keeps the
    :class:`Truncation`.

    The mcap stream reader reads the file's records; chunks are taken whole
    (``emit_chunks``), checked against their CRC, and their message records walked here
    with two ``struct`` calls each — five times faster than building every record,
    which a replay of a long log needs.  Messages on channels outside ``wanted`` are
    skipped without copying.

    With ``resync`` the scan does not stop at damage: it picks up again at the next chunk
    that passes its CRC (:func:`_next_chunk`) and lists every unreadable region in
    :attr:`damage` as (:class:`Truncation` where it starts, the offset where reading
    resumed — the file's size when nothing after it could be read) [byte]."""

    def __init__(self, f, resync: bool = False) -> None:
        self.f = f
        self.resync = resync
        self.schemas: dict[int, Schema] = {}
        self.channels: dict[int, Channel] = {}
        self.metadata: dict[str, dict[str, str]] = {}
        self.truncation: Truncation | None = None
        self.damage: list[tuple[Truncation, int]] = []
        self.last_time: int | None = None

    def _records(self) -> Iterator[tuple[object, bytes | None]]:
        """(record, its records decompressed for a chunk, else None) of each readable
        record, in file order, up to the first unreadable one (:attr:`truncation`) — or,
        with :attr:`resync`, past it (:attr:`damage`)."""
        self.f.seek(0)
        start: int | None = len(_MAGIC)  # where the records to read begin: after the magic, then after damage
        while start is not None:
            if start == len(_MAGIC):
                records = _RecordReader(self.f, emit_chunks=True, record_size_limit=_RECORD_SIZE_LIMIT).records
            else:
                self.f.seek(start)
                records = _RecordReader(self.f, skip_magic=True, emit_chunks=True,
                                        record_size_limit=_RECORD_SIZE_LIMIT).records
            good, start = start, None
            while True:
                try:
                    record = next(records)
                    data = _chunk_data(record) if isinstance(record, Chunk) else None
                except StopIteration:
                    break
                except Exception as err:  # anything a damaged file makes the parser raise
                    broken = Truncation(good, self.last_time, self._failure(good, err))
                    self.truncation = self.truncation or broken
                    if self.resync:
                        start = _next_chunk(self.f, good + 1)
                        self.damage.append((broken, os.fstat(self.f.fileno()).st_size if start is None else start))
                    break
                good = self.f.tell()
                yield record, data

    def messages(self, wanted: set[int] | None = None) -> Iterator[RawMessage]:
        for record, data in self._records():
            if data is not None:
                yield from self._chunk_messages(data, wanted)
            elif isinstance(record, Message):
                self.last_time = record.log_time
                if wanted is None or record.channel_id in wanted:
                    yield RawMessage(record.channel_id, record.sequence, record.log_time, record.publish_time,
                                     record.data)
            else:
                self._take(record)

    def gather(self, channels: dict[int, ChannelMessages]) -> None:
        """Append every message on the channels of ``channels`` (channel id → the lists
        to fill) to its lists, in file order; one pass, no record built per message."""
        sinks = {cid: (c.sequences.append, c.log_times.append, c.data.append, c.positions.append)
                 for cid, c in channels.items()}
        position = 0
        for record, data in self._records():
            if data is not None:
                position = self._gather_chunk(data, sinks, position)
            elif isinstance(record, Message):
                self.last_time = record.log_time
                sink = sinks.get(record.channel_id)
                if sink is not None:
                    for append, value in zip(sink, (record.sequence, record.log_time, record.data, position)):
                        append(value)
                    position += 1
            else:
                self._take(record)

    def _gather_chunk(self, data: bytes, sinks: dict, position: int) -> int:
        """:meth:`gather` for the records of one chunk; the next position."""
        pos, end = 0, len(data)
        head = _MESSAGE_RECORD_HEAD.unpack_from
        while pos < end:
            try:
                opcode, length, channel_id, sequence, log_time = head(data, pos)
            except struct.error:  # shorter than a message head: not a message
                opcode, length = _RECORD_HEAD.unpack_from(data, pos)
            body, pos = pos + 9, pos + 9 + length
            if opcode == _MESSAGE:
                self.last_time = log_time
                sink = sinks.get(channel_id)
                if sink is not None:
                    add_sequence, add_time, add_data, add_position = sink
                    add_sequence(sequence)
                    add_time(log_time)
                    add_data(data[body + 22:pos])
                    add_position(position)
                    position += 1
            elif opcode in (_SCHEMA, _CHANNEL):
                self._take_bytes(opcode, data[body:pos])
        return position

    def _chunk_messages(self, data: bytes, wanted: set[int] | None) -> Iterator[RawMessage]:
        pos, end = 0, len(data)
        while pos < end:
            opcode, length = _RECORD_HEAD.unpack_from(data, pos)
            body, pos = pos + 9, pos + 9 + length
            if opcode == _MESSAGE:
                channel_id, sequence, log_time, publish_time = _MESSAGE_HEAD.unpack_from(data, body)
                self.last_time = log_time
                if wanted is None or channel_id in wanted:
                    yield RawMessage(channel_id, sequence, log_time, publish_time, data[body + 22:pos])
            elif opcode in (_SCHEMA, _CHANNEL):
                self._take_bytes(opcode, data[body:pos])

    def _take_bytes(self, opcode: int, body: bytes) -> None:
        """A schema or channel record inside a chunk, from its body."""
        stream = ReadDataStream(io.BytesIO(body))
        self._take(Schema.read(stream) if opcode == _SCHEMA else Channel.read(stream))

    def _take(self, record) -> None:
        if isinstance(record, Channel):
            self.channels[record.id] = record
        elif isinstance(record, Schema):
            self.schemas[record.id] = record
        elif isinstance(record, Metadata):
            self.metadata[record.name] = dict(record.metadata)

    def _failure(self, offset: int, err: Exception) -> str:
        """Why the record at ``offset`` could not be read, in words."""
        size = os.fstat(self.f.fileno()).st_size
        if offset >= size:
            return "the file ends there without a footer (the recorder did not close it)"
        header = os.pread(self.f.fileno(), 9, offset)
        if len(header) == 9:
            opcode, length = struct.unpack("<BQ", header)
            try:
                name = Opcode(opcode).name.lower().replace("_", " ")
            except ValueError:
                name = f"unknown (opcode 0x{opcode:02x})"
            if offset + 9 + length <= size:
                return f"{name} record damaged: {err or type(err).__name__}"
            return (f"the last record ({name}, {length} bytes) is cut short by the end of the file "
                    "(the recorder did not close it)")
        return "the last record is cut short by the end of the file (the recorder did not close it)"


#: one entry of a message index record: log time [ns], offset of the message in its chunk [byte]
_INDEX_ENTRY = np.dtype([("log_time", "<u8"), ("offset", "<u8")])
_INDEX_HEAD = struct.Struct("<BQHI")  # opcode, length, channel id, length of the entries
_MESSAGE_INDEX = int(Opcode.MESSAGE_INDEX)
#: bytes of a message record before its data: opcode, length, channel id, sequence, log and publish time
_MESSAGE_DATA_AT = 9 + _MESSAGE_HEAD.size


class _IndexUnusable(Exception):
    """The summary's indexes cannot serve this read (missing, inconsistent or damaged)."""


def _indexed_read(f, chunk_indexes: list[ChunkIndex], wanted: dict[int, int]) -> dict[int, ChannelMessages]:
    """Every message of the channels ``wanted`` (channel id → the message count the
    statistics give it) from the chunks whose message indexes list them: the other
    channels' messages are not walked, and chunks without any of them not even read.
    Positions are chunk ordinal · 2³² + offset in the chunk.  Raises
    :class:`_IndexUnusable` when a chunk lacks message indexes, an index does not match
    its chunk, a chunk fails its CRC or the counts differ from the statistics — the
    caller then scans the file, which says where it is damaged."""
    if not chunk_indexes:
        raise _IndexUnusable("no chunk indexes")
    out = {cid: ChannelMessages([], [], [], []) for cid in wanted}
    fd = f.fileno()
    field = np.arange(1, _MESSAGE_DATA_AT - 8)  # a message record's bytes after its opcode, up to its publish time
    for ordinal, index in enumerate(sorted(chunk_indexes, key=lambda c: c.chunk_start_offset)):
        if not index.message_index_offsets:
            raise _IndexUnusable("a chunk index without message indexes")
        listed = [(cid, offset) for cid, offset in index.message_index_offsets.items() if cid in wanted]
        if not listed:
            continue
        try:
            record = os.pread(fd, index.chunk_length, index.chunk_start_offset)
            if len(record) != index.chunk_length or record[0] != int(Opcode.CHUNK):
                raise _IndexUnusable("a chunk index points at no chunk")
            data = _chunk_data(Chunk.read(ReadDataStream(io.BytesIO(record[9:]))))
            indexes_at = index.chunk_start_offset + index.chunk_length
            indexes = os.pread(fd, index.message_index_length, indexes_at)
        except (LogFormatError, struct.error, ValueError, OSError, zstandard.ZstdError, RuntimeError) as err:
            raise _IndexUnusable(f"chunk {ordinal}: {err}") from None
        chunk = np.frombuffer(data, dtype=np.uint8)
        for cid, offset in listed:
            at = offset - indexes_at
            try:
                opcode, _, channel_id, size = _INDEX_HEAD.unpack_from(indexes, at)
            except struct.error:
                raise _IndexUnusable(f"chunk {ordinal}: a message index offset past its records") from None
            entries = np.frombuffer(indexes, dtype=_INDEX_ENTRY, count=size // 16, offset=at + _INDEX_HEAD.size) \
                if opcode == _MESSAGE_INDEX and channel_id == cid and size % 16 == 0 \
                and at + _INDEX_HEAD.size + size <= len(indexes) else None
            if entries is None:
                raise _IndexUnusable(f"chunk {ordinal}: the message index of channel {cid} is not one")
            offsets = np.sort(entries["offset"]).astype(np.int64)
            if offsets.size and (offsets[0] < 0 or offsets[-1] + _MESSAGE_DATA_AT > len(data)):
                raise _IndexUnusable(f"chunk {ordinal}: a message offset outside the chunk")
            heads = chunk[offsets[:, None] + field]  # per message: length, channel id, sequence, log time
            lengths = np.ascontiguousarray(heads[:, 0:8]).view("<u8").ravel().astype(np.int64)
            ends = offsets + 9 + lengths
            if (chunk[offsets] != _MESSAGE).any() or (ends > len(data)).any() or \
                    (np.ascontiguousarray(heads[:, 8:10]).view("<u2").ravel() != cid).any():
                raise _IndexUnusable(f"chunk {ordinal}: the message index of channel {cid} points at other records")
            messages = out[cid]
            messages.sequences.extend(np.ascontiguousarray(heads[:, 10:14]).view("<u4").ravel().tolist())
            messages.log_times.extend(np.ascontiguousarray(heads[:, 14:22]).view("<u8").ravel().tolist())
            messages.data.extend([data[a:b] for a, b in zip((offsets + _MESSAGE_DATA_AT).tolist(), ends.tolist())])
            messages.positions.extend(((ordinal << 32) + offsets).tolist())
    for cid, count in wanted.items():
        if len(out[cid].data) != count:
            raise _IndexUnusable(f"channel {cid}: {len(out[cid].data)} messages indexed, {count} counted")
    return out


class RideLog:
    """A ride log opened for reading (see the module docstring).

    Attributes: ``path``; ``format_version`` [1]; ``version`` ({"htv", "git"} of the
    recording software); ``config`` (ControllerConfig.to_dict() form) and ``config_toml``;
    ``devices`` (DeviceSet.to_dict() form); ``scenario`` (the caller's description);
    ``recorder`` (the recorder's closing record: drops, write_errors, messages, ending;
    None when it never closed); ``start_utc`` (the recording start, ISO 8601 UTC; None
    for a log without :data:`~replay.format.META_CLOCK`) and ``log_time_offset_ns``
    (log time − microcontroller timestamp [ns]; 0 without it: log time is then the
    microcontroller clock); ``metadata`` (every metadata record by name);
    ``channels`` (topic → :class:`ChannelInfo`); ``counts`` (topic → messages);
    ``start_ns``/``end_ns`` (first and last log time [ns], None without messages);
    ``indexed`` (the file has its MCAP summary: it was closed); ``truncated_at``
    (:class:`Truncation` or None).
    """

    def __init__(self, path: Path, metadata: dict, channels: dict[int, ChannelInfo], counts: dict[str, int],
                 start_ns: int | None, end_ns: int | None, indexed: bool, truncated_at: Truncation | None) -> None:
        self.path = path
        self.metadata = metadata
        self.channels = {info.topic: info for info in channels.values()}
        self._topic_of = {cid: info.topic for cid, info in channels.items()}
        self.counts = {info.topic: counts.get(info.topic, 0) for info in channels.values()}
        self.start_ns = start_ns
        self.end_ns = end_ns
        self.indexed = indexed
        self.truncated_at = truncated_at
        self._chunk_indexes: list[ChunkIndex] = []   # a closed log's, for reading by its message indexes
        self._channel_counts: dict[int, int] = {}
        self._check()

    # -- opening -------------------------------------------------------------------------
    @classmethod
    def open(cls, path) -> "RideLog":
        """Open ``path``.  Raises :class:`~htv_ctrl.errors.LogFormatError` (one line) for
        a missing or non-MCAP file, a newer format version, missing channels or missing
        metadata."""
        path = Path(path)
        with open_file(path) as f:
            opened = cls._from_summary(path, f)
            if opened is not None:
                return opened
            scan = _Scan(f)
            counts: dict[str, int] = {}
            start = end = None
            for message in scan.messages():
                channel = scan.channels.get(message.channel_id)
                if channel is None:
                    scan.truncation = Truncation(f.tell(), scan.last_time,
                                                 f"message on undeclared channel {message.channel_id}")
                    break
                counts[channel.topic] = counts.get(channel.topic, 0) + 1
                start = message.log_time if start is None else min(start, message.log_time)
                end = message.log_time if end is None else max(end, message.log_time)
            channels = {cid: _channel_info(ch, scan.schemas) for cid, ch in scan.channels.items()}
            return cls(path, scan.metadata, channels, counts, start, end, False, scan.truncation)

    @classmethod
    def _from_summary(cls, path: Path, f) -> "RideLog | None":
        """The log from its MCAP summary, or None when the file has no usable summary."""
        try:
            reader = SeekingReader(f, validate_crcs=True, record_size_limit=_RECORD_SIZE_LIMIT)
            summary = reader.get_summary()
            if summary is None or summary.statistics is None:
                return None
            metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        except Exception:  # no footer or a damaged summary: read the file as a crashed one
            return None
        stats = summary.statistics
        channels = {cid: _channel_info(ch, summary.schemas) for cid, ch in summary.channels.items()}
        counts = {summary.channels[cid].topic: n for cid, n in stats.channel_message_counts.items()
                  if cid in summary.channels}
        has = stats.message_count > 0
        log = cls(path, metadata, channels, counts, stats.message_start_time if has else None,
                  stats.message_end_time if has else None, True, None)
        log._chunk_indexes = list(summary.chunk_indexes)
        log._channel_counts = dict(stats.channel_message_counts)
        return log

    def _check(self) -> None:
        """Format version, required channels and metadata, parsed into attributes."""
        where = f"ride log {self.path}"
        broken = f" ({self.truncated_at})" if self.truncated_at else ""
        fmt = self.metadata.get(lf.META_FORMAT)
        if fmt is None:
            raise LogFormatError(f"{where} is not an htv ride log: no {lf.META_FORMAT} metadata record{broken}")
        try:
            self.format_version = int(fmt["format_version"])
        except (KeyError, ValueError):
            raise LogFormatError(f"{where} has no readable format_version in {lf.META_FORMAT}") from None
        if self.format_version > lf.FORMAT_VERSION:
            raise LogFormatError(f"{where} has log format version {self.format_version}, newer than the "
                                 f"version {lf.FORMAT_VERSION} this htv reads: upgrade htv")
        missing = [topic for topic in lf.REQUIRED_TOPICS if topic not in self.channels]
        if missing:
            raise LogFormatError(f"{where} lacks required channels: {', '.join(missing)}{broken}")
        for topic in lf.REQUIRED_TOPICS:
            if self.channels[topic].message_encoding != lf.MESSAGE_ENCODING:
                raise LogFormatError(f"{where}: channel {topic} has message encoding "
                                     f"{self.channels[topic].message_encoding!r}, expected {lf.MESSAGE_ENCODING!r}")
        self.version = {"htv": fmt.get("htv", "unknown"), "git": fmt.get("git", "")}
        self.config = self._json_record(lf.META_CONFIG)
        self.config_toml = self.metadata[lf.META_CONFIG].get("toml", "")
        self.devices = self._json_record(lf.META_DEVICES)
        self.scenario = self._json_record(lf.META_SCENARIO)
        self.recorder = self.metadata.get(lf.META_RECORDER)
        try:
            self.log_time_offset_ns = lf.log_time_offset(self.metadata)
        except LogFormatError as err:
            raise LogFormatError(f"{where}: {err}") from None
        self._stopped(self.truncated_at)
        self.start_utc = self.metadata.get(lf.META_CLOCK, {}).get("start_utc")

    def _stopped(self, truncation: Truncation | None) -> None:
        """Set :attr:`truncated_at` to ``truncation`` on this log's clock (its ``offset_ns``)."""
        self.truncated_at = None if truncation is None else \
            dataclasses.replace(truncation, offset_ns=self.log_time_offset_ns)

    def _json_record(self, name: str) -> dict:
        record = self.metadata.get(name)
        if record is None or "json" not in record:
            raise LogFormatError(f"ride log {self.path} lacks its {name} metadata record")
        try:
            value = json.loads(record["json"])
        except ValueError as err:
            raise LogFormatError(f"ride log {self.path}: metadata {name} is not valid JSON: {err}") from None
        if not isinstance(value, dict):
            raise LogFormatError(f"ride log {self.path}: metadata {name} is not a JSON object")
        return value

    # -- the configuration as objects ----------------------------------------------------
    def controller_config(self):
        """The logged :class:`~htv_ctrl.config.ControllerConfig` (keys added since the log
        was written take their legacy values: the behaviour of that time)."""
        from htv_ctrl.config import ControllerConfig

        return ControllerConfig.from_dict(self.config, legacy=True)

    def device_set(self):
        """The logged :class:`~htv_hw.devices.DeviceSet` (legacy values as above)."""
        from htv_hw.devices import DeviceSet

        return DeviceSet.from_dict(self.devices, legacy=True)

    # -- messages ------------------------------------------------------------------------
    def raw_messages(self, topics: Iterable[str] | None = None,
                     damage: list | None = None) -> Iterator[tuple[str, RawMessage]]:
        """(topic, :class:`RawMessage`) in file order, undecoded; on the topics given (all
        by default).  Stops at the first unreadable record and sets :attr:`truncated_at`
        — unless a list ``damage`` is given: the read then carries on at the next chunk
        that passes its CRC, and each unreadable region is appended to ``damage`` as it
        is met, as (:class:`Truncation`, offset where reading resumed [byte])."""
        topic_of = self._topic_of
        ids = None if topics is None else self._channel_ids(topics)
        with open_file(self.path) as f:
            scan = _Scan(f, resync=damage is not None)
            if damage is not None:
                scan.damage = damage
            for message in scan.messages(ids):
                topic = topic_of.get(message.channel_id)
                if topic is None:
                    scan.truncation = Truncation(f.tell(), scan.last_time,
                                                 f"message on undeclared channel {message.channel_id}")
                    break
                yield topic, message
            if scan.truncation is not None and self.truncated_at is None:
                self._stopped(scan.truncation)

    def read_channels(self, topics: Iterable[str]) -> dict[str, ChannelMessages]:
        """{topic: :class:`ChannelMessages`}: every message on ``topics``, undecoded, read
        in one pass — what a replay reads whole, at a fraction of the cost per message of
        :meth:`raw_messages`.  A closed log with message indexes is read by them: only
        these channels' messages are touched (:func:`_indexed_read`).  Otherwise, and
        when the indexes do not serve, one scan of the file, which stops at the first
        unreadable record and sets :attr:`truncated_at`, as :meth:`raw_messages` does."""
        ids = self._channel_ids(topics)
        with open_file(self.path) as f:
            try:
                if self.truncated_at is not None:
                    raise _IndexUnusable("the file is damaged")
                channels = _indexed_read(f, self._chunk_indexes,
                                         {cid: self._channel_counts.get(cid, 0) for cid in ids})
            except _IndexUnusable:
                channels = {cid: ChannelMessages([], [], [], []) for cid in ids}
                scan = _Scan(f)
                scan.gather(channels)
                if scan.truncation is not None and self.truncated_at is None:
                    self._stopped(scan.truncation)
        return {self._topic_of[cid]: messages for cid, messages in channels.items()}

    def _channel_ids(self, topics: Iterable[str]) -> set[int]:
        """The channel ids of ``topics``; raises LogFormatError for a topic the log lacks."""
        wanted = set(topics)
        unknown = wanted - self.channels.keys()
        if unknown:
            raise LogFormatError(f"ride log {self.path} has no channel {', '.join(sorted(unknown))}")
        return {cid for cid, topic in self._topic_of.items() if topic in wanted}

    def iter_messages(self, topics: Iterable[str] | None = None) -> Iterator[LogMessage]:
        """Decoded messages on ``topics`` (all by default), in file order."""
        for topic, message in self.raw_messages(topics):
            try:
                data = lf.decode_message(message.data)
            except LogFormatError as err:  # inside a chunk whose CRC held: not written by htv
                raise LogFormatError(f"ride log {self.path}: the message on {topic} at log time "
                                     f"{message.log_time} ns: {err}") from None
            yield LogMessage(topic, message.log_time, data)

    def messages(self, topic: str) -> Iterator[tuple[int, dict]]:
        """(log time [ns], decoded message) of one topic, in order."""
        for message in self.iter_messages((topic,)):
            yield message.log_time_ns, message.data

    @property
    def duration_s(self) -> float:
        """Last minus first log time [s] (0 without messages)."""
        return 0.0 if self.start_ns is None else (self.end_ns - self.start_ns) / 1e9


def _channel_info(channel: Channel, schemas: dict[int, Schema]) -> ChannelInfo:
    schema = schemas.get(channel.schema_id)
    return ChannelInfo(channel.topic, channel.message_encoding, schema.name if schema else "",
                       schema.encoding if schema else "", bytes(schema.data) if schema else b"",
                       dict(channel.metadata))


# -- the summary `htv inspect` prints -----------------------------------------------------
def summarize(log: RideLog) -> dict:
    """What is in a ride log, in one dict: duration [s] (last minus first log time, plus
    one sample period: the time the samples stand for), messages and rates [Hz] per
    channel, gaps of the raw sample stream (sequence numbers by :mod:`htv_hw.sequence`:
    missing ones, restarts, any logged sample the rule would have dropped; the samples the
    ride loop dropped; the largest lateness), events, supervisor states, deadline
    overruns, drops and write errors, the embedded configuration, and whether the file
    was closed or where it stops.  Reads the sample, timing, event and supervisor
    channels once."""
    period_s = 1.0 / float(log.config.get("rate_hz", 200.0))
    start = log.start_ns or 0
    previous_t = None
    largest_gap_ns = 0
    gaps = dropped = max_late = 0
    sequence = SequenceTracker()  # the logged samples are those the ride loop accepted
    overruns = 0
    worst_latency_ns = 0
    timing_drops = 0
    events, supervisor = [], []
    topics = (lf.TOPIC_SAMPLE, lf.TOPIC_TIMING, lf.TOPIC_EVENTS, lf.TOPIC_SUPERVISOR)
    for message in log.iter_messages(topics):
        d = message.data
        if message.topic == lf.TOPIC_SAMPLE:
            if previous_t is not None:
                gap = d["t_ns"] - previous_t
                largest_gap_ns = max(largest_gap_ns, gap)
                gaps += gap > 1.5 * period_s * 1e9
            sequence.step(d["seq"])
            dropped += d.get("samples_dropped", 0)
            max_late = max(max_late, d.get("late_periods", 0))
            previous_t = d["t_ns"]
        elif message.topic == lf.TOPIC_TIMING:
            overruns += d["overrun"]
            worst_latency_ns = max(worst_latency_ns, d["latency_ns"])
            timing_drops = max(timing_drops, d["recorder_drops"])
        elif message.topic == lf.TOPIC_EVENTS:
            events.append({"t_s": (message.log_time_ns - start) / 1e9, "level": lf.LogLevel(d["level"]).name,
                           "name": d["name"], "message": d["message"]})
        else:
            supervisor.append({"t_s": (message.log_time_ns - start) / 1e9, "mode": d["mode"],
                               "reason": d["reason"], "flags": d["flags"]})
    duration = log.duration_s + (period_s if log.counts.get(lf.TOPIC_SAMPLE) else 0.0)
    recorder = log.recorder or {}
    return {
        "path": str(log.path),
        "format_version": log.format_version,
        "software": log.version,
        "start_utc": log.start_utc,
        "closed": log.indexed,
        "ending": recorder.get("ending", "not closed: the recorder stopped without finishing the file"),
        "truncated_at": None if log.truncated_at is None else {
            "offset": log.truncated_at.offset, "log_time_ns": log.truncated_at.log_time_ns,
            "sample_time_ns": None if log.truncated_at.log_time_ns is None else
            log.truncated_at.log_time_ns - log.truncated_at.offset_ns,
            "reason": log.truncated_at.reason, "text": str(log.truncated_at)},
        "duration_s": duration,
        "channels": dict(log.counts),
        "rates_hz": {topic: (n / duration if duration > 0 else None) for topic, n in log.counts.items()},
        "gaps": {"sample_period_s": period_s, "largest_s": largest_gap_ns / 1e9,
                 "over_1_5_periods": int(gaps), "missing_seq": sequence.stats.frames_lost,
                 "sequence_restarts": sequence.stats.restarts,
                 "out_of_sequence": sequence.stats.duplicates + sequence.stats.late,
                 "samples_dropped": int(dropped), "max_late_periods": int(max_late)},
        "events": events,
        "supervisor": supervisor,
        "overruns": int(overruns),
        "worst_latency_us": worst_latency_ns / 1e3,
        "drops": max(int(recorder.get("drops", 0)), timing_drops),
        "write_errors": int(recorder["write_errors"]) if "write_errors" in recorder else None,
        "config": log.config,
        "devices": log.devices,
        "scenario": log.scenario,
    }
