"""Ride logs as arrays: :func:`load` gives every topic of a log as one numpy structured
array, one element per message in file order (docs/python-api.md).

Columns.  First ``log_time_ns`` (int64): the MCAP log time [ns] — the wall clock since
1970 in logs with an ``htv.clock`` record, the microcontroller clock in older ones
(``RideLog.log_time_offset_ns`` is the difference).  Then every leaf of the channel's
JSON Schema (:data:`replay.format.CHANNELS`), in schema order, nested objects
flattened with dots — ``pitch.kp_hat``, ``gyro.value``, ``timestamp.sec``: the paths the
log's ``nonfinite`` lists and the replay engine's field names use.  Dtypes by schema
type: number → float64 (non-finite values as recorded: NaN, ±inf), integer (and the
events' level, an enum of integers) → int64, boolean → bool, string → unicode as wide as
the longest value.  Arrays in a schema are no columns (``nonfinite`` is folded back into
the floats by decoding; Foxglove's lineage htv does not write).

Fields a log lacks.  A field no message of the channel has (an optional field added
after the log was recorded, or one htv never writes) is not a column; a float field
that some messages lack is NaN there; an integer, boolean or string field that some
messages lack is a :class:`~htv_ctrl.errors.LogFormatError` (htv never writes such a
log).  A channel without messages gives a zero-length array with every schema leaf.

Units are the schemas' (docs/log-format.md); nothing is converted.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator, Mapping
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from htv_ctrl.errors import LogFormatError
from replay import format as lf
from replay.log.reader import RideLog, Truncation

if TYPE_CHECKING:
    import pandas

__all__ = ["RideArrays", "load", "schema_fields"]

#: numpy dtype of each JSON Schema type that makes a column (strings: sized by their data)
_DTYPES = {"number": np.float64, "integer": np.int64, "boolean": np.bool_, "string": np.str_}
_MISSING = object()


def schema_fields(schema: dict) -> list[tuple[str, str]]:
    """(dotted name, JSON Schema type) of every leaf of the channel schema ``schema``
    that makes a column, in schema order (see the module docstring)."""
    fields: list[tuple[str, str]] = []

    def walk(obj: dict, prefix: str) -> None:
        for name, prop in obj["properties"].items():
            kind = prop.get("type")
            if kind == "object":
                walk(prop, f"{prefix}{name}.")
            elif kind in _DTYPES:
                fields.append((prefix + name, kind))
            elif kind is None and all(isinstance(choice.get("const"), int) for choice in prop.get("oneOf", [None])):
                fields.append((prefix + name, "integer"))  # an enum of integers (foxglove.LogLevel)

    walk(schema, "")
    return fields


def _values(messages: list[dict], name: str) -> list:
    """The value of the dotted field ``name`` in each of ``messages``, :data:`_MISSING`
    where a message lacks it."""
    *parents, key = name.split(".")
    level: list = messages
    for parent in parents:
        level = [m.get(parent) or {} for m in level]
    return [m.get(key, _MISSING) for m in level]


def _array(path: Path, topic: str, log_times: list[int], messages: list[dict]) -> np.ndarray:
    """The structured array of one channel's decoded ``messages``."""
    columns: dict[str, np.ndarray] = {"log_time_ns": np.asarray(log_times, dtype=np.int64)}
    for name, kind in schema_fields(lf.CHANNEL_BY_TOPIC[topic].schema):
        try:
            values = _values(messages, name)
        except AttributeError:  # a parent of the field that is no object
            raise LogFormatError(f"ride log {path}: a message on {topic} has a {name} inside no object") from None
        missing = sum(value is _MISSING for value in values)
        if messages and missing == len(messages):
            continue  # a field this log predates, or one htv never writes
        if missing and kind != "number":
            k = next(k for k, value in enumerate(values) if value is _MISSING)
            raise LogFormatError(f"ride log {path}: message {k} on {topic} lacks its {kind} field {name}")
        if missing:
            values = [np.nan if value is _MISSING else value for value in values]
        try:
            columns[name] = np.asarray(values, dtype=_DTYPES[kind])
        except (TypeError, ValueError, OverflowError):
            raise LogFormatError(f"ride log {path}: a message on {topic} has a {name} that is no {kind}") from None
    array = np.empty(len(messages), dtype=[(name, column.dtype) for name, column in columns.items()])
    for name, column in columns.items():
        array[name] = column
    return array


class RideArrays(Mapping[str, np.ndarray]):
    """The topics of a ride log as numpy structured arrays: ``arrays[topic]`` (a
    :class:`~collections.abc.Mapping` from topic to array, in the log's channel order);
    :attr:`log` is the :class:`~replay.log.reader.RideLog` read (metadata, configuration,
    message counts, ``log_time_offset_ns``); :attr:`truncated_at` says where a damaged
    log stopped being readable (None when it was read whole)."""

    def __init__(self, log: RideLog, arrays: dict[str, np.ndarray]) -> None:
        self.log = log
        self._arrays = arrays

    def __getitem__(self, topic: str) -> np.ndarray:
        return self._arrays[topic]

    def __iter__(self) -> Iterator[str]:
        return iter(self._arrays)

    def __len__(self) -> int:
        return len(self._arrays)

    @property
    def truncated_at(self) -> Truncation | None:
        """Where the log stops being readable (:class:`~replay.log.reader.Truncation`), or None."""
        return self.log.truncated_at

    def frame(self, topic: str) -> "pandas.DataFrame":
        """``topic``'s array as a pandas DataFrame: the same columns and dtypes (strings
        in pandas' string dtype: ``object`` before pandas 3, ``str`` from it), a default
        RangeIndex.  Needs pandas (the optional extra
        ``htv[pandas]``); raises ImportError saying so without it."""
        try:
            import pandas
        except ImportError:
            raise ImportError("replay.RideArrays.frame needs pandas: pip install 'htv[pandas]'") from None
        return pandas.DataFrame(self._arrays[topic])

    def __repr__(self) -> str:
        sizes = ", ".join(f"{topic}: {len(array)}" for topic, array in self._arrays.items())
        return f"RideArrays({str(self.log.path)!r}, {{{sizes}}})"


def load(path: str | Path, topics: str | Iterable[str] | None = None) -> RideArrays:
    """The ride log at ``path`` as arrays (:class:`RideArrays`; columns and dtypes in the
    module docstring): every channel the log format defines (:data:`replay.format.CHANNELS`),
    or only ``topics`` (one topic name or several) — read by the log's message indexes,
    so only those channels' messages are read and decoded.

    Raises :class:`~htv_ctrl.errors.LogFormatError` (one line) for a file that is no
    htv ride log, a log of an older format version (its fields may mean other things), a
    topic the log lacks or the format does not define, and a message that is not what its
    schema says."""
    log = RideLog.open(path)
    if log.format_version < lf.FORMAT_VERSION:
        raise LogFormatError(f"ride log {log.path} has log format version {log.format_version}: replay.load reads "
                             f"version {lf.FORMAT_VERSION} (docs/log-format.md)")
    if topics is None:
        wanted = [topic for topic in log.channels if topic in lf.CHANNEL_BY_TOPIC]
    else:
        wanted = list(dict.fromkeys([topics] if isinstance(topics, str) else topics))
        undefined = [topic for topic in wanted if topic in log.channels and topic not in lf.CHANNEL_BY_TOPIC]
        if undefined:
            raise LogFormatError(f"ride log {log.path}: channel {undefined[0]} is not one of the log format's")
    channels = log.read_channels(wanted)
    arrays: dict[str, np.ndarray] = {}
    for topic in [t for t in log.channels if t in channels]:
        messages = channels[topic]
        try:
            decoded = lf.decode_messages(messages.data)
        except LogFormatError as err:
            raise LogFormatError(f"ride log {log.path}: a message on {topic}: {err}") from None
        arrays[topic] = _array(log.path, topic, messages.log_times, decoded)
    return RideArrays(log, arrays)
