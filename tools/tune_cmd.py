"""Tune the regulators' gains on the plant identified from an identification ride's log.

``htv tune RIDE.mcap --objective iae|effort|mixed --out TUNED.toml`` identifies the
plant from a log recorded with ``htv ride --excite`` (as ``htv identify``), then searches
ωn, ξ, γ and γ_r of both regulators by differential evolution on the identified model
driven by the disturbance reconstructed from the log, rejecting every candidate whose
closed loop is unstable or that exceeds the tilt, torque or duty limits
(replay.offline.tune; docs/tuning.md).  Writes the tuned configuration, which ``htv ride
--config TUNED.toml`` accepts, and prints the before/after comparison (``--json``: one
object); ``--report DIR`` adds tune.md, tune.json and tune.png.  Exit 1 when no
candidate keeps within the limits; bad input (objective, log, a log that cannot be
identified) gives one line and exit status 2.
"""

from __future__ import annotations

import argparse
import json
import math

from htv_ctrl.errors import ConfigError
from tools.options import count, number, seed
from tools.paths import Output, check_outputs

_ROWS = (("objective", "objective"), ("pitch.iae", "pitch IAE [rad*s]"), ("yaw.iae", "yaw IAE [rad*s]"),
         ("pitch.effort", "pitch effort [N^2*m^2*s]"), ("yaw.effort", "yaw effort [N^2*m^2*s]"),
         ("pitch.peak_abs_error_deg", "peak |pitch| [deg]"), ("duty_torque_share", "duty torque share"),
         ("pitch.omega_n", "pitch omega_n [rad/s]"), ("pitch.xi", "pitch xi"), ("pitch.gamma", "pitch gamma"),
         ("pitch.gamma_robust", "pitch gamma_robust"), ("yaw.omega_n", "yaw omega_n [rad/s]"), ("yaw.xi", "yaw xi"),
         ("yaw.gamma", "yaw gamma"), ("yaw.gamma_robust", "yaw gamma_robust"))


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("log", metavar="RIDE.mcap", help="the log of an identification ride (htv ride --excite)")
    p.add_argument("--objective", default="iae", help="iae, effort or mixed (default iae)")
    p.add_argument("--out", required=True, metavar="TUNED.toml", help="write the tuned configuration here")
    p.add_argument("--force", action="store_true", help="overwrite an existing --out file and --report folder")
    p.add_argument("--report", metavar="DIR", help="write tune.md, tune.json and tune.png into DIR")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--seed", type=seed, default=0, metavar="N", help="seed of the search (default 0)")
    p.add_argument("--maxiter", type=count(1, 10_000), default=30, metavar="N",
                   help="generations of the search (default 30)")
    p.add_argument("--popsize", type=count(2, 1000), default=16, metavar="N",
                   help="candidates per generation per searched parameter (default 16)")
    p.add_argument("--max-tilt", type=number(0.0, 90.0, lo_exclusive=True, unit="deg"), metavar="DEG",
                   help="peak |pitch| a candidate may reach (default: half the supervisor's fall cut-off)")


def _value(summary: dict, key: str):
    for part in key.split("."):
        summary = summary[part]
    return summary


def run(args: argparse.Namespace) -> int:
    from replay.offline.tune import OBJECTIVES, NoSafeCandidate, bounds_sentence, tune_log, write_report

    if args.objective not in OBJECTIVES:
        raise ConfigError(f"--objective must be one of {', '.join(OBJECTIVES)}, got {args.objective!r}")
    check_outputs([Output("--out", args.out), Output("--report", args.report, directory=True)],
                  [("the ride log", args.log)], args.force)
    out = args.out
    max_tilt = None if args.max_tilt is None else math.radians(args.max_tilt)
    try:
        result = tune_log(args.log, args.objective, args.seed, args.maxiter, args.popsize, max_tilt)
    except NoSafeCandidate as err:
        print(f"htv tune: {err}")
        return 1
    try:
        with open(out, "w", encoding="utf-8") as f:
            f.write(result.tuned.to_toml())
    except OSError as err:
        raise ConfigError(f"cannot write {out}: {err.strerror}") from None
    doc = result.document()
    doc["out"] = out
    if args.report:
        doc["report"] = write_report(result, args.report)
    if args.json:
        print(json.dumps(doc))
        return 0
    print(f"{args.log}: tuned for {args.objective} over {doc['window_steps']} cycles, "
          f"{doc['generations']} generations, {doc['evaluations']} candidates")
    if doc["data_ends"] is not None:
        print(f"  {doc['data_ends']['text']}")
    print(f"  {'':<28} {'before':>12} {'after':>12}")
    for key, label in _ROWS:
        before, after = _value(doc["before"], key), _value(doc["after"], key)
        print(f"  {label:<28} {'-' if before is None else f'{before:.5g}':>12} {after:>12.5g}")
    if not doc["before"]["feasible"]:
        print("  the original configuration exceeds the limits on this ride")
    on_bounds = bounds_sentence(doc["on_bounds"])
    if on_bounds is not None:
        print(f"  {on_bounds}")
    print(f"wrote {out}" + (f" and the report in {args.report}" if args.report else ""))
    return 0
