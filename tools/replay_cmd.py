"""Replay a ride log through the exact pipeline: ``htv replay RIDE.mcap --check``, or what if.

``--check`` rebuilds the pipeline from the configuration stored in the log, feeds it the
logged raw samples and loop inputs and compares every recomputed command, estimate, gain,
measurement and supervisor decision with the logged one, bit for bit, and checks the
logged samples' integrity (checksum, sequence numbers, timestamps, status bits:
:mod:`replay.offline.integrity`, one ``INTEGRITY`` line per finding).  It prints the cycles
compared and the largest difference; exit status 0 on an exact match, 1 on any mismatch
or finding (naming the first cycle and field that differ), 2 for a log that cannot be
read (a duplicated or reordered message is named as such) — a truncated one is still
replayed up to its last complete cycle and the line says where it stopped.  A recovered
log with gaps (``htv log recover``) is checked over its readable stretch from cycle 0, and
each later stretch from its first checkpoint (``/htv/checkpoint``, the pipeline's whole
state, logged once a second), exactly — when the log's start is lost, every stretch from
its checkpoint, the first of them the ride (a log without checkpoints is refused); every stretch and gap is listed in sample time, a
later stretch without a usable checkpoint marked not checked, with the reason
(``stretches``, ``gaps`` in ``--json``); the exit status covers every stretch checked.  ``--json``
prints one object (cycles, mismatches, max_abs_diff, first_mismatch, findings, timing, …).

What-if: ``--set KEY=VALUE`` (repeatable, any configuration key, validated) and
``--filter kalman|lpf`` rerun the log open-loop with the changed configuration and print,
per command, the largest |Δ| of Cθ, Cδ and the duties against the logged ones and the
supervisor's mode changes of both runs (``--json``: one object); ``--out FILE.mcap``
writes the original channels under /original and the replayed ones under /replayed, for
Foxglove.  With ``--check`` as well, the check runs against the changed configuration and
reports the mismatches (exit 1), its JSON object holding the comparison as ``whatif``.
``--report DIR`` (with or without ``--set``/``--filter``) writes PNG figures and a metrics
table (metrics.md, metrics.json) of the original, the what-if, the first-order-filter and
the Kalman-filter runs into DIR (:mod:`replay.offline.report`).

Several logs (``htv replay logs/*.mcap --check``) replay as a batch (:mod:`replay.offline.batch`):
``--jobs N`` processes, or ``--scheduler tcp://HOST:PORT`` to send the jobs to a Dask
distributed cluster (``pip install 'htv[cluster]'``).  One summary line per log and a
total; ``--json`` prints ``{"logs": [one object per log], "totals": {...}}``; ``--out`` and
``--report`` name directories (``OUT/NAME.whatif.mcap``, ``REPORT/NAME/``).  A log that
cannot be read is reported and the others still run; the exit status is the worst
log's (2 for one that failed or stops early, 1 for a mismatch).
"""

from __future__ import annotations

import argparse
import json
import sys
import time

from tools.options import count
from tools.paths import Output, check_outputs


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("logs", nargs="+", metavar="RIDE.mcap",
                   help="the ride log; several (e.g. logs/*.mcap) replay as a batch")
    p.add_argument("--check", action="store_true",
                   help="compare the rerun with the logged outputs bit for bit (exit 1 on any difference)")
    p.add_argument("--set", dest="settings", action="append", default=[], metavar="KEY=VALUE",
                   help="what-if: replay with this configuration key changed (repeatable), e.g. pitch.omega_n=6")
    p.add_argument("--filter", metavar="KIND", help="what-if: replay with this filter (kalman or lpf)")
    p.add_argument("--out", metavar="FILE.mcap",
                   help="what-if: write the original and the replayed channels side by side to this MCAP file "
                        "(several logs: into this directory, as NAME.whatif.mcap)")
    p.add_argument("--force", action="store_true", help="overwrite an existing --out file and --report folder")
    p.add_argument("--report", metavar="DIR",
                   help="write PNG plots and a metrics table (Markdown, JSON) of the original, what-if, "
                        "first-order-filter and Kalman-filter runs into this directory (several logs: into "
                        "DIR/NAME/)")
    p.add_argument("--jobs", type=count(1, 1024), default=1, metavar="N", help="replay several logs in N processes")
    p.add_argument("--scheduler", metavar="tcp://HOST:PORT",
                   help="replay the logs on this Dask distributed scheduler's workers (pip install 'htv[cluster]')")
    p.add_argument("--json", action="store_true", help="print one JSON object")


def _value(x) -> str:
    return repr(x) if isinstance(x, float) else str(x)


def _number(x) -> str:
    """A float of a JSON result (non-finite ones arrive as "inf" / "nan") to 6 digits."""
    return f"{float(x):.6g}"


_UNITS = {"c_theta": " N*m", "c_delta": " N*m"}
#: the mode changes a what-if prints per run
_MODES_SHOWN = 8
#: the integrity findings --check prints
_FINDINGS_SHOWN = 10


def _print_whatif(w: dict) -> None:
    """The what-if lines of one log's result (its what-if part ``w``)."""
    changed = ", ".join(f"{key} {a!r} -> {b!r}" for key, (a, b) in w["changed"].items()) or "nothing"
    print(f"{w['path']}: {w['cycles']} cycles replayed open-loop; changed: {changed}")
    print("largest |replayed - logged|: " + ", ".join(
        f"{name} {_number(value)}{_UNITS.get(name, '')}" for name, value in w["max_abs_diff"].items()))
    for label in ("original", "replayed"):
        changes = w["mode_changes"][label]
        modes = ", ".join(f"{m['mode']} at {m['t_s']:.3f} s (cycle {m['cycle']})" for m in changes[:_MODES_SHOWN])
        more = f" and {len(changes) - _MODES_SHOWN} more (--json lists them all)" if len(changes) > _MODES_SHOWN else ""
        print(f"mode changes, {label}: {modes or 'none'}{more}")
    if w["out"] is not None:
        print(f"wrote {w['out']}: {w['messages_written']} messages (/original/htv/..., /replayed/htv/...)")
    if "report" in w:
        r = w["report"]
        print(f"wrote report {r['dir']}: {', '.join(r['files'])} ({r['report_s']:.2f} s)")


def _print_check(r: dict) -> None:
    """The --check lines of one log's result."""
    timing = r["timing"]
    cycles = f"{r['cycles']} cycles" if not r["first_cycle"] else \
        f"{r['cycles']} cycles from cycle {r['first_cycle']} (its checkpoint; the log's start is lost)"
    print(f"{r['path']}: {cycles} compared ({timing['ride_s']:.2f} s of ride), "
          f"{r['mismatches']} mismatches, largest difference {_number(r['max_abs_diff'])}")
    print(f"time: load {timing['load_s']:.3f} s, pipeline {timing['replay_s']:.3f} s, "
          f"compare {timing['compare_s']:.3f} s ({timing['speedup']:.0f}x real time)")
    first = r["first_mismatch"]
    if first is None and not r["findings"]:
        print("exact: every command, estimate, measurement and supervisor decision equals the logged one, "
              "and the logged samples are consistent")
    elif first is not None:
        fields = ", ".join(f"{name} {count}" for name, count in r["mismatched_fields"].items())
        print(f"MISMATCH at cycle {first['cycle']} (t {first['t_ns'] / 1e9:.3f} s), field {first['field']}: "
              f"logged {_value(first['logged'])}, recomputed {_value(first['recomputed'])}")
        print(f"differing values per field: {fields}")
    for finding in r["findings"][:_FINDINGS_SHOWN]:
        print(f"INTEGRITY ({finding['kind']}) {finding['text']}")
    if len(r["findings"]) > _FINDINGS_SHOWN:
        print(f"and {len(r['findings']) - _FINDINGS_SHOWN} more integrity findings (--json lists them all)")


def _span(start_ns, end_ns) -> str:
    """A span of sample time [ns] in seconds; None at either end is the start / end of the log."""
    start = "the start" if start_ns is None else f"{start_ns / 1e9:.3f} s"
    return f"{start}-" + ("the end" if end_ns is None else f"{end_ns / 1e9:.3f} s")


def _stretch_lines(r: dict) -> list[str]:
    """The lines of a recovered log's readable stretches and gaps (sample time), in time order."""
    stretches, gaps = r["stretches"], r["gaps"]
    replayed = sum(s["replayed"] for s in stretches)
    what = "checked" if "mismatches" in r else "replayed"
    lines = [f"recovered log: {len(stretches)} readable stretch{'es' if len(stretches) != 1 else ''}, "
             f"{len(gaps)} gap{'s' if len(gaps) != 1 else ''}; {replayed} {what} (sample time):"]
    events = [(s["start_ns"], 1, s) for s in stretches] + \
        [(-1 if g["before_sample_ns"] is None else g["before_sample_ns"], 0, g) for g in gaps]
    for _, is_stretch, item in sorted(events, key=lambda e: e[:2]):
        if is_stretch:
            s = item
            cycles = f"cycles {s['first_cycle']}-{s['first_cycle'] + s['cycles'] - 1}"
            state = f"NOT {what}: {s['why_not']}" if not s["replayed"] else \
                _checked_from(s) if "checked_from_cycle" in s else \
                f"replayed from cycle {s['from_cycle']} (checkpoint)" if s.get("from_cycle") else \
                "checked (the result above)" if "mismatches" in r else what
            lines.append(f"  stretch {_span(s['start_ns'], s['end_ns'])} ({cycles}): {state}")
        else:
            lines.append(f"  gap     {_span(item['before_sample_ns'], item['after_sample_ns'])} "
                         f"(bytes {item['offset']}-{item['end_offset']}): {item['cause']}")
    return lines


def _checked_from(s: dict) -> str:
    """What the check of a later stretch, restarted at its checkpoint, found."""
    start = f"from cycle {s['checked_from_cycle']} (checkpoint)"
    first = s["first_mismatch"]
    if s["exact"]:
        return f"checked exactly {start}"
    if first is not None:
        return (f"MISMATCH {start}: {s['mismatches']} values differ, the first at cycle {first['cycle']} "
                f"(t {first['t_ns'] / 1e9:.3f} s), field {first['field']}: logged {_value(first['logged'])}, "
                f"recomputed {_value(first['recomputed'])}")
    return f"checked {start}: INTEGRITY {s['findings'][0]['text']} ({len(s['findings'])} findings)"


def _whatif_part(r: dict) -> dict | None:
    """The what-if comparison in one log's result (the result itself without --check)."""
    return r.get("whatif") if "mismatches" in r else r


def _print_one(r: dict, as_json: bool) -> int:
    """A single log's output, as before batches: its lines or its JSON object."""
    from htv_ctrl.errors import HtvError

    if "cycles" not in r:
        raise HtvError(r["error"])
    if as_json:
        print(json.dumps(r, indent=2, ensure_ascii=False))
    else:
        if "mismatches" in r:
            _print_check(r)
        if _whatif_part(r) is not None:
            _print_whatif(_whatif_part(r))
        if "stretches" in r:
            print("\n".join(_stretch_lines(r)))
    if "error" in r:
        print(f"htv replay: error: {r['error']}", file=sys.stderr)
    return r["status"]


def _summary_line(r: dict) -> str:
    """One log's line in a batch."""
    if "cycles" not in r:
        return f"{r['path']}: error: {r['error']}"
    parts = []
    if "mismatches" in r:
        first = r["first_mismatch"]
        parts.append(f"{r['cycles']} cycles, exact" if first is None and not r["findings"] else
                     f"{r['cycles']} cycles, {r['mismatches']} mismatches" if first is None else
                     f"{r['cycles']} cycles, {r['mismatches']} mismatches (first at cycle {first['cycle']}, field "
                     f"{first['field']}), largest difference {_number(r['max_abs_diff'])}")
        if r["findings"]:
            parts.append(f"{len(r['findings'])} integrity findings (first: {r['findings'][0]['text']})")
    w = _whatif_part(r)
    if w is not None:
        if "mismatches" not in r:
            parts.append(f"{r['cycles']} cycles replayed")
        parts.append("largest |replayed - logged| " + ", ".join(
            f"{name} {_number(value)}" for name, value in w["max_abs_diff"].items()))
        parts.append("same mode changes" if w["same_modes"] else "mode changes differ")
        if w["out"] is not None:
            parts.append(f"wrote {w['out']}")
        if "report" in w:
            parts.append(f"report in {w['report']['dir']}")
    if "stretches" in r:
        gaps = ", ".join(_span(g["before_sample_ns"], g["after_sample_ns"]) for g in r["gaps"])
        n = len(r["stretches"])
        restarted = sum(s["replayed"] for s in r["stretches"]) - 1
        differ = sum(not s.get("exact", True) for s in r["stretches"])
        start = next((s["from_cycle"] for s in r["stretches"] if "from_cycle" in s), 0)  # the log's start lost
        which = f"the one from checkpoint cycle {start} of " if start else "the first of " if n > 1 else ""
        parts.append(f"recovered: {which}{n} readable stretch{'es' if n > 1 else ''} "
                     f"replayed" + (f", {restarted} more checked from checkpoints" if restarted else "")
                     + (f" ({differ} not exact)" if differ else "") + f" (gaps {gaps} of sample time)")
    if "error" in r:
        parts.append(f"error: {r['error']}")
    return f"{r['path']}: " + "; ".join(parts)


class _LinesInOrder:
    """A batch's line per log, each printed as soon as it and every log before it are
    done (the lines keep the order of the logs given, whatever order they finish in)."""

    def __init__(self) -> None:
        self.waiting: dict[int, dict] = {}
        self.next = 0

    def __call__(self, index: int, result: dict) -> None:
        self.waiting[index] = result
        while self.next in self.waiting:
            print(_summary_line(self.waiting.pop(self.next)), flush=True)
            self.next += 1


def _print_batch(results: list[dict], wall_s: float, as_json: bool) -> int:
    """Several logs' output after their lines (_LinesInOrder): the total, or one JSON
    object."""
    from replay.offline.batch import totals

    total = {**totals(results), "wall_s": wall_s}
    if as_json:
        print(json.dumps({"logs": results, "totals": total}, indent=2, ensure_ascii=False))
    else:
        checked = f"{total['logs'] - total['failed'] - total['mismatched']} ok, {total['mismatched']} mismatched, "
        print(f"total: {total['logs']} logs, {total['cycles']} cycles, {total['mismatches']} mismatches; "
              f"{checked}{total['failed']} failed ({wall_s:.2f} s)")
    failed = [r["path"] for r in results if r["status"] == 2]
    if failed:
        print(f"htv replay: error: {len(failed)} of {len(results)} logs failed or stop early: {', '.join(failed)}",
              file=sys.stderr)
    return total["status"]


def run(args: argparse.Namespace) -> int:
    from replay.offline import batch

    tasks = batch.plan(args.logs, args.check, args.settings, args.filter, args.out, args.report, args.force)
    outputs = [out for t in tasks for out in (Output("--out", t.out), Output("--report", t.report, directory=True))]
    check_outputs(outputs, [("the ride log", log) for log in args.logs], args.force)
    started = time.perf_counter()
    on_result = _LinesInOrder() if len(tasks) > 1 and not args.json else batch.ignore
    results = batch.run_batch(tasks, args.jobs, args.scheduler, on_result=on_result)
    if len(results) == 1:
        return _print_one(results[0], args.json)
    return _print_batch(results, time.perf_counter() - started, args.json)
