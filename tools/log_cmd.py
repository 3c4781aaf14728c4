"""Ride-log maintenance: ``htv log recover BROKEN.mcap FIXED.mcap``.

``recover`` rewrites a ride log that was never closed (killed, power cut, full disk) or
is damaged into a complete, indexed MCAP file with every message that can still be read
— every intact chunk, before and after each damaged region — and says how many it saved,
where the broken file first stopped being readable, and each gap (bytes, time span, cause).
"""

from __future__ import annotations

import argparse
import dataclasses
import json

from tools.paths import Output, check_outputs


def add_arguments(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="log_command", required=True, metavar="ACTION")
    r = sub.add_parser("recover", help="rewrite a crashed ride log into a complete, indexed one",
                       description="Copy every readable message, schema, channel and metadata record of "
                                   "BROKEN into a new, complete and indexed MCAP file FIXED: every chunk "
                                   "that passes its CRC, before and after damaged regions, which are "
                                   "listed (bytes, time span, cause) here and in FIXED.")
    r.add_argument("broken", metavar="BROKEN.mcap", help="the crashed ride log")
    r.add_argument("fixed", metavar="FIXED.mcap", help="the file to write")
    r.add_argument("--force", action="store_true", help="overwrite FIXED if it exists")
    r.add_argument("--json", action="store_true", help="print the recovery report as one JSON object")
    r.set_defaults(_log_run=_recover)


def _recover(args: argparse.Namespace) -> int:
    from replay.log.recover import recover

    check_outputs([Output("FIXED", args.fixed)], [("the broken log", args.broken)], args.force)
    report = recover(args.broken, args.fixed, force=args.force)
    if args.json:
        print(json.dumps(dataclasses.asdict(report), default=str))
        return 0
    per_topic = ", ".join(f"{topic} {n}" for topic, n in report.counts.items() if n)
    print(f"saved {report.messages} messages into {report.target}" + (f" ({per_topic})" if per_topic else ""))
    stop = report.stopped_at
    if stop is None:
        print(f"{report.source} was complete: nothing was lost")
    else:
        first = report.gaps[0] if report.gaps else None    # the gaps are in file order: this is the stop
        after = (f" (after sample time {first.before_sample_ns / 1e9:.3f} s)"
                 if first is not None and first.before_sample_ns is not None else "")
        print(f"{report.source} stopped being readable at byte {stop.offset}{after}: {stop.reason}")
        print(f"{len(report.gaps)} gap{'s' if len(report.gaps) != 1 else ''} (recorded in {report.target}):")
        for gap in report.gaps:
            print(f"  {gap}")
    return 0


def run(args: argparse.Namespace) -> int:
    return args._log_run(args)
