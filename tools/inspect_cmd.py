"""Summarise a ride log: duration, channels and rates, gaps, events, overruns, drops, configuration.

Prints what ``replay.log.reader.summarize`` finds in the log; ``--json`` prints it as one
object (keys include duration_s, channels, events, overruns, drops, format_version,
truncated_at, recovery_gaps).  Where a broken log stops, and the gaps a recovered one
records (``htv log recover``), are said in sample time, the ride's own clock.  A
what-if output (``htv replay --set … --out``) is summarised too
(``replay.offline.whatif.summarize_whatif``: source, settings, changed keys, cycles, channels).
"""

from __future__ import annotations

import argparse
import json

#: events and supervisor states printed before the rest is only counted (all are in --json)
_LISTED = 40


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("log", metavar="RIDE.mcap", help="the ride log, or a what-if output of htv replay --out")
    p.add_argument("--json", action="store_true", help="print one JSON object")


def _listing(title: str, rows: list[str]) -> list[str]:
    lines = [f"{title} ({len(rows)}):"] + [f"  {row}" for row in rows[:_LISTED]]
    if len(rows) > _LISTED:
        lines.append(f"  … {len(rows) - _LISTED} more (see --json)")
    return lines


def _whatif(s: dict, as_json: bool) -> int:
    """Print the summary of a what-if output (replay.offline.whatif.summarize_whatif)."""
    if as_json:
        print(json.dumps(s, indent=2, ensure_ascii=False))
        return 0
    lines = [f"{s['path']}: htv what-if output of {s['source']} (log format {s['format_version']}, recorded by "
             f"htv {s['software']['htv']}), {s['cycles']} cycles replayed, duration {s['duration_s']:.3f} s",
             f"settings: {' '.join(s['settings']) or '(none)'}"]
    lines += _listing("configuration changed", [f"{key}: {a!r} -> {b!r}" for key, (a, b) in s["changed"].items()])
    lines.append(f"  {'channel':31} {'messages':>9}")
    lines += [f"  {topic:31} {count:9d}" for topic, count in s["channels"].items()]
    lines.append(f"schemas: {s['schemas']}")
    print("\n".join(lines))
    return 0


def run(args: argparse.Namespace) -> int:
    from htv_ctrl.errors import LogFormatError
    from replay.log.reader import RideLog, summarize
    from replay.log.recover import recovery_gaps
    from replay.offline.whatif import summarize_whatif

    try:
        log = RideLog.open(args.log)
    except LogFormatError:
        try:
            whatif = summarize_whatif(args.log)
        except LogFormatError:
            whatif = None
        if whatif is None:
            raise
        return _whatif(whatif, args.json)
    s = {**summarize(log), "recovery_gaps": [{**gap.to_dict(), "text": str(gap)} for gap in recovery_gaps(log)]}
    if args.json:
        print(json.dumps(s, indent=2, ensure_ascii=False))
        return 0
    software = s["software"]["htv"] + (f" (git {s['software']['git']})" if s["software"]["git"] else "")
    lines = [f"{s['path']}: htv ride log format {s['format_version']}, recorded by htv {software}"]
    if s["truncated_at"] is not None:
        lines.append(f"NOT COMPLETE: {log.truncated_at} — `htv log recover` rebuilds it")
    elif not s["closed"]:
        lines.append("NOT CLOSED: no summary; `htv log recover` rebuilds the index")
    if s["recovery_gaps"]:
        lines.append(f"RECOVERED by `htv log recover`, with {len(s['recovery_gaps'])} gap"
                     f"{'s' if len(s['recovery_gaps']) != 1 else ''} (the data lost there is not in this file):")
        lines += [f"  {gap['text']}" for gap in s["recovery_gaps"]]
    if s["start_utc"] is not None:
        lines.append(f"recorded {s['start_utc']} (UTC; the log times are on this clock)")
    lines.append(f"ending: {s['ending']}")
    lines.append(f"duration {s['duration_s']:.3f} s")
    lines.append(f"  {'channel':22} {'messages':>9} {'rate':>10}")
    for topic, count in s["channels"].items():
        rate = s["rates_hz"][topic]
        lines.append(f"  {topic:22} {count:9d} {('%.1f Hz' % rate) if rate is not None else '-':>10}")
    g = s["gaps"]
    lines.append(f"samples: period {g['sample_period_s'] * 1e3:.3f} ms, largest gap {g['largest_s'] * 1e3:.3f} ms, "
                 f"{g['over_1_5_periods']} gaps > 1.5 periods, {g['missing_seq']} missing sequence numbers, "
                 f"{g['sequence_restarts']} restarts, {g['samples_dropped']} dropped by the ride loop "
                 f"(duplicates, late), at most {g['max_late_periods']} periods late")
    lines.append(f"deadline overruns: {s['overruns']} (worst latency {s['worst_latency_us']:.1f} µs)")
    errors = "unknown (not closed)" if s["write_errors"] is None else s["write_errors"]
    lines.append(f"recorder drops: {s['drops']}, write errors: {errors}")
    lines += _listing("events", [f"{e['t_s']:9.3f} s {e['level']:7} {e['name']}: {e['message']}" for e in s["events"]])
    lines += _listing("supervisor states", [f"{e['t_s']:9.3f} s {e['mode']} ({e['reason']}) flags 0x{e['flags']:x}"
                                            for e in s["supervisor"]])
    lines.append(f"scenario: {json.dumps(s['scenario'], ensure_ascii=False)}")
    lines.append("configuration (TOML):")
    lines += [f"  {line}" for line in log.config_toml.rstrip().splitlines()]
    print("\n".join(lines))
    return 0
