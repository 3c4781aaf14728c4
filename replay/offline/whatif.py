"""What-if replay: rerun a ride log open-loop with a changed configuration, side by side.

:func:`whatif_config` applies ``--set KEY=VALUE`` assignments (and ``--filter``) to the
logged :class:`~htv_ctrl.config.ControllerConfig`, each validated by
:meth:`~htv_ctrl.config.ControllerConfig.with_settings` (an unknown key or a value of the
wrong sign raises :class:`~htv_ctrl.errors.ConfigError`, one line).  The logged samples
then go through :func:`replay.offline.engine.replay` with that configuration: open loop, so the
vehicle's motion is the logged one and only what the pipeline makes of it changes.

:func:`compare_commands` sets the replayed Cθ, Cδ and duties against the logged ones
(largest |Δ| per field) and lists the supervisor's mode changes of both runs.
:func:`write_whatif` writes an MCAP file for Foxglove: every channel of the source log
unchanged under :data:`ORIGINAL_PREFIX` (``/original/htv/...``, message bytes copied) and
the replayed measurements, estimate, regulator, command, supervisor and event channels under
:data:`REPLAYED_PREFIX` (``/replayed/htv/...``, the schemas of
:mod:`replay.format`), with the original and the replayed configuration in its
metadata (:data:`META_ORIGINAL_CONFIG`, :data:`META_REPLAYED_CONFIG`, :data:`META_WHATIF`).
The replayed messages are built from :data:`replay.offline.engine.FIELDS`, whose names are the
messages' dotted field paths — the layout the engine reads logs by — so the layout is
not written down a second time here.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass
from pathlib import Path

from htv_ctrl.errors import ConfigError
from replay import format as lf
from replay.offline.engine import COMMAND_FIELDS, FIELDS, LoggedRide, ReplayResult, largest_abs_diff
from replay.log.reader import RideLog
from replay.vehicle.checkpoint import leaves

#: topic prefix of the source log's channels in a what-if file
ORIGINAL_PREFIX = "/original"
#: topic prefix of the replayed channels in a what-if file
REPLAYED_PREFIX = "/replayed"
#: the channels a what-if replay recomputes (the sample and timing are the logged ones)
REPLAYED_TOPICS: tuple[str, ...] = (lf.TOPIC_MEASUREMENTS, lf.TOPIC_ESTIMATE, lf.TOPIC_REGULATOR, lf.TOPIC_COMMAND,
                                    lf.TOPIC_SUPERVISOR, lf.TOPIC_EVENTS)
#: metadata records of a what-if file: the two configurations ({"json", "toml"}) and the run
META_ORIGINAL_CONFIG = "htv.whatif.original_config"
META_REPLAYED_CONFIG = "htv.whatif.replayed_config"
META_WHATIF = "htv.whatif"            # source (path), settings (JSON list), cycles, first_cycle (absent in older ones)
#: the commands compared by :func:`compare_commands`: torques [N·m] and the duties handed to the HAL [1]
COMPARED_FIELDS: tuple[str, ...] = ("c_theta", "c_delta", "duty_left", "duty_right")
#: the FIELDS prefix of each per-cycle channel ("" = a field of /htv/command)
_TOPIC_OF_PREFIX = {"": lf.TOPIC_COMMAND, "estimate": lf.TOPIC_ESTIMATE, "regulator": lf.TOPIC_REGULATOR,
                    "measurements": lf.TOPIC_MEASUREMENTS}


def whatif_config(config, settings: list[str], filter_kind: str | None = None):
    """``config`` (a ControllerConfig) with ``settings`` (``"KEY=VALUE"``) applied and,
    when given, ``filter.kind`` set to ``filter_kind`` ("kalman" or "lpf"); every value
    validated.  Raises :class:`~htv_ctrl.errors.ConfigError` (one line)."""
    return config.with_settings(assignments(settings, filter_kind))


def assignments(settings: list[str], filter_kind: str | None = None) -> list[str]:
    """``settings`` and, when given, ``filter.kind=FILTER_KIND``: the changes a what-if makes."""
    return list(settings) + ([] if filter_kind is None else [f"filter.kind={filter_kind}"])


def config_differences(original, replayed) -> dict[str, tuple]:
    """{dotted key: (original value, replayed value)} where two ControllerConfigs differ."""
    a, b = leaves(original.to_dict()), leaves(replayed.to_dict())
    return {key: (a.get(key), b.get(key)) for key in sorted(a.keys() | b.keys()) if a.get(key) != b.get(key)}


# -- the replayed messages ----------------------------------------------------------------
def _placement(name: str) -> tuple[str, tuple[str, ...]]:
    """(topic, path within its message) of one of :data:`FIELDS`."""
    if name in COMMAND_FIELDS:
        return lf.TOPIC_COMMAND, (name,)
    prefix, *path = name.split(".")
    return _TOPIC_OF_PREFIX[prefix], tuple(path)


_PLACEMENTS = tuple(_placement(name) for name in FIELDS)


def cycle_messages(result: ReplayResult, k: int) -> dict[str, dict]:
    """{topic: message dict} of the per-cycle channels (/htv/measurements, /htv/estimate,
    /htv/regulator, /htv/command) of cycle ``k`` of ``result``, in the layout of :mod:`replay.format`."""
    messages: dict[str, dict] = {}
    values = result.values
    for name, (topic, path) in zip(FIELDS, _PLACEMENTS):
        node = messages.setdefault(topic, {})
        for part in path[:-1]:
            node = node.setdefault(part, {})
        node[path[-1]] = values[name][k]
    return messages


def _replayed_messages(result: ReplayResult):
    """(cycle, t_ns [ns], topic, message) of every replayed message, in cycle order: the
    per-cycle channels, the supervisor's events, and its state on the first cycle and
    on every mode change (as the ride loop logs them)."""
    for k in range(result.cycles):
        t_ns = result.t_ns[k]
        for topic, message in cycle_messages(result, k).items():
            yield k, t_ns, topic, message
        for level, name, text in result.events.get(k, ()):
            yield k, t_ns, lf.TOPIC_EVENTS, {"timestamp": lf.foxglove_time(t_ns), "level": level, "message": text,
                                             "name": name, "file": "", "line": 0}
        if k == 0 or result.modes[k] != result.modes[k - 1]:
            yield k, t_ns, lf.TOPIC_SUPERVISOR, {"mode": result.modes[k], "reason": result.reasons[k],
                                                 "flags": result.fault_flags[k]}


# -- comparing ----------------------------------------------------------------------------
@dataclass(frozen=True)
class ModeChange:
    """The supervisor entered ``mode`` at ``cycle`` (since the log's start, also for a
    ride replayed from a later checkpoint) (``t_ns`` [ns], microcontroller clock)."""

    cycle: int
    t_ns: int
    mode: str

    def to_dict(self) -> dict:
        """JSON-ready form (time also in seconds)."""
        return {"cycle": self.cycle, "t_s": self.t_ns / 1e9, "mode": self.mode}


@dataclass(frozen=True)
class WhatIfComparison:
    """Replayed against logged: ``cycles`` [1]; ``max_abs_diff`` {field of
    :data:`COMPARED_FIELDS`: largest |replayed − logged|} (N·m for Cθ, Cδ; 1 for duties;
    inf where exactly one side is NaN); the ``original`` and ``replayed`` mode changes;
    ``changed`` {dotted config key: (original, replayed)}."""

    path: str
    cycles: int
    max_abs_diff: dict[str, float]
    original: tuple[ModeChange, ...]
    replayed: tuple[ModeChange, ...]
    changed: dict[str, tuple]

    @property
    def same_modes(self) -> bool:
        """Both runs changed mode at the same cycles to the same modes."""
        return self.original == self.replayed

    def to_dict(self) -> dict:
        """The JSON object ``htv replay --set … --json`` prints."""
        return {"path": self.path, "cycles": self.cycles,
                "changed": {key: list(pair) for key, pair in self.changed.items()},
                "max_abs_diff": {name: (v if math.isfinite(v) else str(v)) for name, v in self.max_abs_diff.items()},
                "mode_changes": {"original": [m.to_dict() for m in self.original],
                                 "replayed": [m.to_dict() for m in self.replayed]},
                "same_modes": self.same_modes}


def compare_commands(ride: LoggedRide, result: ReplayResult, config) -> WhatIfComparison:
    """Largest |Δ| of :data:`COMPARED_FIELDS` and the mode changes of ``result`` (replayed
    with ``config``) against the logged ``ride``."""
    if result.cycles != ride.cycles:
        raise ValueError(f"the replay has {result.cycles} cycles, the log {ride.cycles}")
    largest = {name: largest_abs_diff(ride.values[name], result.values[name]) for name in COMPARED_FIELDS}
    t, first = result.t_ns, ride.first_cycle
    original = tuple(ModeChange(first + k, t[k], change[0]) for k, change in sorted(ride.supervisor.items()))
    # before the first cycle: no mode, or a ride from a checkpoint: the checkpoint's
    modes = [None if ride.start is None else ride.start[0].supervisor.mode.name, *result.modes]
    replayed = tuple(ModeChange(first + k, t[k], modes[k + 1]) for k in range(result.cycles)
                     if modes[k + 1] != modes[k])
    return WhatIfComparison(ride.path, ride.cycles, largest, original, replayed,
                            config_differences(ride.config, config))


# -- writing ------------------------------------------------------------------------------
def _config_record(config) -> dict[str, str]:
    return {"json": json.dumps(config.to_dict()), "toml": config.to_toml()}


def write_whatif(log: RideLog, ride: LoggedRide, result: ReplayResult, config, path, settings: list[str],
                 force: bool = False) -> int:
    """Write the what-if MCAP file ``path`` (see the module docstring): ``log``'s messages
    under /original, ``result`` (``ride`` replayed with ``config``, from ``settings``) under
    /replayed, roughly in log-time order.  The source's metadata records are copied, its
    configuration record replaced by :data:`META_ORIGINAL_CONFIG` and
    :data:`META_REPLAYED_CONFIG`.  Messages written [1].  Raises
    :class:`~htv_ctrl.errors.ConfigError` for an existing file without ``force`` or an
    unwritable path."""
    from mcap.writer import CompressionType, Writer

    path = Path(path)
    if path.is_dir():
        raise ConfigError(f"what-if output {path} is a directory")
    if path.exists() and not force:
        raise ConfigError(f"what-if output {path} already exists (use --force to overwrite it)")
    if path.resolve() == Path(log.path).resolve():
        raise ConfigError(f"what-if output {path} is the ride log being replayed")
    try:
        f = open(path, "wb")
    except OSError as err:
        raise ConfigError(f"cannot create what-if output {path}: {err.strerror or err}") from None
    with f:
        writer = Writer(f, compression=CompressionType.ZSTD, index_types=lf.INDEX_TYPES)
        writer.start(profile=lf.PROFILE, library="htv replay (what-if)")
        schema_ids: dict[tuple[str, str, bytes], int] = {}

        def schema(name: str, encoding: str, data: bytes) -> int:
            """The id of this schema, registered once: an /original and a /replayed channel share it."""
            key = (name, encoding, bytes(data))
            if key not in schema_ids:
                schema_ids[key] = writer.register_schema(name, encoding, data)
            return schema_ids[key]

        original_ids = {}
        for topic, info in log.channels.items():
            original_ids[topic] = writer.register_channel(ORIGINAL_PREFIX + topic, info.message_encoding,
                                                          schema(info.schema_name, info.schema_encoding,
                                                                 info.schema_data), dict(info.metadata))
        replayed_ids = {}
        for topic in REPLAYED_TOPICS:
            spec = lf.CHANNEL_BY_TOPIC[topic]
            replayed_ids[topic] = writer.register_channel(REPLAYED_PREFIX + topic, lf.MESSAGE_ENCODING,
                                                          schema(spec.schema_name, lf.SCHEMA_ENCODING,
                                                                 spec.schema_bytes()))
        # per-cycle channels: sequence = cycle since the log's start, also for a ride from a later checkpoint
        sequence = {topic: ride.first_cycle if topic in _TOPIC_OF_PREFIX.values() else 0 for topic in REPLAYED_TOPICS}
        written = 0
        pending = _replayed_messages(result)
        next_replayed = next(pending, None)

        offset = log.log_time_offset_ns  # the replayed messages on the source's log-time clock

        def add_replayed(item) -> None:
            _, t_ns, topic, message = item
            writer.add_message(replayed_ids[topic], t_ns + offset, lf.encode_message(message), t_ns + offset,
                               sequence[topic] & 0xFFFFFFFF)
            sequence[topic] += 1

        for topic, raw in log.raw_messages():
            while next_replayed is not None and next_replayed[1] + offset <= raw.log_time:
                add_replayed(next_replayed)
                written += 1
                next_replayed = next(pending, None)
            writer.add_message(original_ids[topic], raw.log_time, raw.data, raw.publish_time, raw.sequence)
            written += 1
        while next_replayed is not None:
            add_replayed(next_replayed)
            written += 1
            next_replayed = next(pending, None)
        for name, record in log.metadata.items():
            if name != lf.META_CONFIG:
                writer.add_metadata(name, record)
        writer.add_metadata(META_ORIGINAL_CONFIG, _config_record(ride.config))
        writer.add_metadata(META_REPLAYED_CONFIG, _config_record(config))
        writer.add_metadata(META_WHATIF, {"source": str(log.path), "settings": json.dumps(list(settings)),
                                          "cycles": str(result.cycles), "first_cycle": str(ride.first_cycle)})
        writer.finish()
        f.flush()
        os.fsync(f.fileno())
    return written


# -- summarising --------------------------------------------------------------------------
def summarize_whatif(path) -> dict | None:
    """What is in the what-if output ``path``, in one dict (``htv inspect`` prints it), or
    None when ``path`` is not one (no :data:`META_WHATIF` record): ``kind`` "what-if",
    ``path``, ``source`` (the replayed log), ``settings`` (the ``--set``/``--filter``
    assignments), ``cycles`` [1], ``first_cycle`` (the cycle the replay starts at: 0, or a
    recovered log's checkpoint after its lost start; 0 for outputs without it), ``changed`` {dotted config key: [original, replayed]},
    ``format_version`` and ``software`` of the source, ``duration_s`` (last minus first log
    time [s]), ``channels`` {topic: messages} and ``schemas`` (their number).  Raises
    :class:`~htv_ctrl.errors.LogFormatError` for a file that cannot be read."""
    from mcap.reader import SeekingReader

    from htv_ctrl.config import ControllerConfig
    from htv_ctrl.errors import LogFormatError

    try:
        with open(path, "rb") as f:
            reader = SeekingReader(f, validate_crcs=True)
            metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
            summary = reader.get_summary()
    except OSError as err:
        raise LogFormatError(f"cannot read {path}: {err.strerror or err}") from None
    except Exception as err:  # not MCAP, no summary, damaged: not a what-if output htv wrote
        raise LogFormatError(f"{path} is not a readable closed MCAP file: {err}") from None
    run = metadata.get(META_WHATIF)
    if run is None:
        return None
    try:
        configs = [ControllerConfig.from_dict(json.loads(metadata[name]["json"]), legacy=True)
                   for name in (META_ORIGINAL_CONFIG, META_REPLAYED_CONFIG)]
        settings = json.loads(run["settings"])
        cycles, first_cycle = int(run["cycles"]), int(run.get("first_cycle", 0))
    except (KeyError, ValueError, ConfigError) as err:
        raise LogFormatError(f"what-if output {path} has a malformed metadata record: {err}") from None
    stats = summary.statistics
    fmt = metadata.get(lf.META_FORMAT, {})
    return {"kind": "what-if", "path": str(path), "source": run.get("source", ""), "settings": settings,
            "cycles": cycles, "first_cycle": first_cycle,
            "changed": {key: list(pair) for key, pair in config_differences(*configs).items()},
            "format_version": fmt.get("format_version"), "software": {"htv": fmt.get("htv", "unknown"),
                                                                      "git": fmt.get("git", "")},
            "duration_s": (stats.message_end_time - stats.message_start_time) / 1e9 if stats.message_count else 0.0,
            "channels": {summary.channels[cid].topic: n for cid, n in sorted(stats.channel_message_counts.items())},
            "schemas": len(summary.schemas)}
