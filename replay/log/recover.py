"""Rebuild a crashed or damaged ride log into a complete, indexed one (``htv log recover``).

Every message :class:`~replay.log.reader.RideLog` can read is copied byte for byte, with
its log time, publish time and sequence number, together with every schema, channel and
metadata record, into a new MCAP file written by the ``mcap`` package's writer (zstd
chunks, the indexes of :data:`replay.format.INDEX_TYPES`, statistics, summary).  The
read does not stop at damage: it carries on at the next chunk that passes its CRC, so
every intact chunk before and after a damaged region is kept.  A metadata record
:data:`META_RECOVERY` says where the source first stopped being readable, and one record
:data:`META_GAP` per unreadable region (:class:`Gap`) says which bytes and which time span
were lost and why.  A complete log can be rewritten too: the copy is then simply a
re-indexed one.
"""

from __future__ import annotations

import json
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

from mcap.writer import CompressionType, Writer

from htv_ctrl.errors import ConfigError, LogFormatError
from replay import format as lf
from replay.log.reader import RideLog, Truncation

#: the metadata record a recovered file carries: source, messages, stopped_at, gaps (their number)
META_RECOVERY = "htv.recovery"
#: the prefix of the metadata records listing the gaps of a recovered file, "htv.recovery.gap.0", ….1, …;
#: each has one key "json": :meth:`Gap.to_dict`
META_GAP = "htv.recovery.gap."


@dataclass(frozen=True)
class Gap:
    """One unreadable region of the source: bytes ``offset`` to ``end_offset`` [byte]
    (``end_offset`` is where reading resumed, or the file's size when nothing after it
    could be read), the ``cause``, and the time span lost between the last message read
    before it and the first one after (None where there is none): in log time
    (``before_log_ns``, ``after_log_ns``) [ns] and in sample time, the microcontroller
    clock the samples carry (``before_sample_ns``, ``after_sample_ns``: log time − the
    log's ``log_time_offset_ns``) [ns]."""

    offset: int
    end_offset: int
    cause: str
    before_log_ns: int | None
    after_log_ns: int | None
    before_sample_ns: int | None
    after_sample_ns: int | None

    def to_dict(self) -> dict:
        return {"offset": self.offset, "end_offset": self.end_offset, "cause": self.cause,
                "before_log_ns": self.before_log_ns, "after_log_ns": self.after_log_ns,
                "before_sample_ns": self.before_sample_ns, "after_sample_ns": self.after_sample_ns}

    def __str__(self) -> str:
        def at(ns):
            return "the start" if ns is None else f"sample time {ns / 1e9:.3f} s"
        span = f"{at(self.before_sample_ns)} to " + \
            ("the end" if self.after_sample_ns is None else at(self.after_sample_ns))
        return f"bytes {self.offset}-{self.end_offset} lost ({span}): {self.cause}"


@dataclass(frozen=True)
class RecoveryReport:
    """What :func:`recover` saved: ``messages`` in total and per topic (``counts``),
    ``stopped_at`` (where the source first became unreadable; None when it was complete),
    the last log time saved ``last_log_time_ns`` [ns] (None without messages) and the
    unreadable regions, ``gaps`` (:class:`Gap`, in file order)."""

    source: Path
    target: Path
    messages: int
    counts: dict[str, int]
    stopped_at: Truncation | None
    last_log_time_ns: int | None
    gaps: list[Gap]


def _check_target(source: Path, target: Path, force: bool) -> None:
    if target.is_dir():
        raise ConfigError(f"recovered log {target} is a directory")
    if target.exists():
        if target.resolve() == source.resolve():
            raise ConfigError(f"recovered log {target} is the broken log itself: write to another file")
        if not force:
            raise ConfigError(f"recovered log {target} already exists (use --force to overwrite it)")
    if not target.parent.is_dir():
        raise ConfigError(f"cannot create recovered log {target}: no directory {target.parent}")


def recover(source, target, force: bool = False) -> RecoveryReport:
    """Copy every readable message of ride log ``source`` into a complete, indexed MCAP
    file ``target`` (written to a temporary file beside it, then renamed into place).
    Raises :class:`~htv_ctrl.errors.ConfigError` for a bad ``target`` (existing without
    ``force``, a directory, the source itself) and
    :class:`~htv_ctrl.errors.LogFormatError` for a source that is no readable ride log."""
    source, target = Path(source), Path(target)
    log = RideLog.open(source)
    _check_target(source, target, force)
    try:
        fd, temporary = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".part", dir=target.parent)
    except OSError as err:
        raise ConfigError(f"cannot create recovered log {target}: {err.strerror or err}") from None
    counts = {topic: 0 for topic in log.channels}
    last = None
    try:
        with os.fdopen(fd, "wb") as out:
            writer = Writer(out, compression=CompressionType.ZSTD, index_types=lf.INDEX_TYPES)
            writer.start(profile=lf.PROFILE, library=f"htv {lf.software_version()['htv']} (recover)")
            channel_ids = {}
            for topic, info in log.channels.items():
                schema_id = writer.register_schema(info.schema_name, info.schema_encoding, info.schema_data)
                channel_ids[topic] = writer.register_channel(topic, info.message_encoding, schema_id,
                                                             info.metadata)
            for name, record in log.metadata.items():
                writer.add_metadata(name, record)
            damage: list = []
            afters: list[int | None] = []  # the first log time read after each region of damage
            for topic, message in log.raw_messages(damage=damage):
                afters += [message.log_time] * (len(damage) - len(afters))
                writer.add_message(channel_ids[topic], message.log_time, message.data, message.publish_time,
                                   message.sequence)
                counts[topic] += 1
                last = message.log_time
            afters += [None] * (len(damage) - len(afters))
            gaps = [_gap(broken, end, after, log.log_time_offset_ns) for (broken, end), after in zip(damage, afters)]
            writer.add_metadata(META_RECOVERY, {
                "source": str(source), "messages": str(sum(counts.values())),
                "stopped_at": str(log.truncated_at) if log.truncated_at else "the source was complete",
                "gaps": str(len(gaps))})
            for number, gap in enumerate(gaps):
                writer.add_metadata(f"{META_GAP}{number}", {"json": json.dumps(gap.to_dict())})
            writer.finish()
            out.flush()
            os.fsync(out.fileno())
        os.replace(temporary, target)
    except BaseException as err:
        Path(temporary).unlink(missing_ok=True)
        if isinstance(err, OSError):
            raise ConfigError(f"cannot write recovered log {target}: {err.strerror or err}") from None
        raise
    return RecoveryReport(source, target, sum(counts.values()), counts, log.truncated_at, last, gaps)


def recovery_gaps(log: RideLog) -> list[Gap]:
    """The gaps a recovered log ``log`` records (its :data:`META_GAP` records, in file
    order); [] for a log that was never recovered or lost nothing.  Raises
    :class:`~htv_ctrl.errors.LogFormatError` for a record that is not a gap."""
    gaps = []
    for number in range(len(log.metadata)):
        record = log.metadata.get(f"{META_GAP}{number}")
        if record is None:
            break
        try:
            gaps.append(Gap(**json.loads(record["json"])))
        except (KeyError, TypeError, ValueError) as err:
            raise LogFormatError(f"ride log {log.path}: its {META_GAP}{number} metadata record is invalid: "
                                 f"{err}") from None
    return gaps


def _gap(broken: Truncation, end_offset: int, after_log_ns: int | None, offset_ns: int) -> Gap:
    """The :class:`Gap` of a region of damage starting at ``broken`` and ending at
    ``end_offset`` [byte], with the log time after it; ``offset_ns`` is log time − sample time [ns]."""
    before = broken.log_time_ns
    return Gap(broken.offset, end_offset, broken.reason, before, after_log_ns,
               None if before is None else before - offset_ns,
               None if after_log_ns is None else after_log_ns - offset_ns)
