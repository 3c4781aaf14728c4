"""Ride the simulated vehicle over a matrix of riders, scenarios, faults, seeds and controllers.

``htv sweep --riders 45:130:5 --heights 1.75 --scenarios lean-and-turn --faults
"none;tilt:disconnect@8;chassis:push=600@8" --seeds 0:2 --controllers default,fixed``
rides every combination closed loop in simulated time, as ``htv ride --fast`` does, and
measures each ride from the simulator's truth: whether and when it fell, how long the
motors drove on the ground, the fastest motor cut on a vehicle still upright, the time
from the fault to rest and the pitch there, the true and estimated pitch IAE, the yaw
IAE, the effort, the start and end gains and the closed-loop ωn and ξ those end gains give the
rider's true linearised plant (replay.offline.sweep; docs/sweep.md).  Ranges are
START:STOP:STEP, inclusive; lists are comma-separated (faults: ``;``, since one fault
entry may join several faults with commas); every flag repeats.  ``--jobs N`` rides in
N processes, ``--scheduler tcp://HOST:PORT`` on a Dask cluster.  Prints the totals per
fault (``--json``: ``{"rides": [...], "totals": {...}}``); ``--report DIR`` writes
sweep.md, sweep.json and figures.  Exit status 0 when the sweep ran, whatever it found
(a ride that raised is a row with its error); 2 for bad arguments (replay.offline.sweep_report
writes the report).
"""

from __future__ import annotations

import argparse
import json

from replay.offline import sweep, sweep_report
from replay.offline.controllers import CONTROLLERS
from htv_ctrl.errors import ConfigError
from tools.options import SEED_MAX, count, number
from tools.paths import Output, make_directory

_DEFAULTS = {"riders": ["85"], "heights": ["1.75"], "scenarios": ["lean-and-turn"], "faults": [sweep.NO_FAULT],
             "seeds": ["0"], "controllers": ["default"]}


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--riders", action="append", metavar="KG|START:STOP:STEP|FILE.toml",
                   help="rider masses in kg (e.g. 45:130:5 or 60,85), or rider TOML files (default 85)")
    p.add_argument("--heights", action="append", metavar="M",
                   help="rider heights in m for the masses (default 1.75), e.g. 1.55,1.75,1.95")
    p.add_argument("--scenarios", action="append", metavar="NAME",
                   help="scenario presets, comma-separated (default lean-and-turn)")
    p.add_argument("--faults", action="append", metavar="SPEC",
                   help="fault entries separated by ';': any --fault spec (several faults of one ride joined by "
                        "commas) or none (default none), e.g. 'none;tilt:disconnect@8;chassis:push=600@8'")
    p.add_argument("--seeds", action="append", metavar="N", help="seeds, e.g. 0:2 or 0,5 (default 0)")
    p.add_argument("--controllers", action="append", metavar="NAME",
                   help=f"named configurations: {', '.join(CONTROLLERS)} (default default)")
    p.add_argument("--duration", type=number(0.0, 86400.0, lo_exclusive=True, unit="s"), metavar="S",
                   help="ride length in s (default: each scenario's own)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override one configuration key of every controller (repeatable)")
    p.add_argument("--jobs", type=count(1, 1024), default=1, metavar="N", help="ride in N processes")
    p.add_argument("--scheduler", metavar="tcp://HOST:PORT",
                   help="ride on this Dask distributed scheduler's workers (pip install 'htv[cluster]')")
    p.add_argument("--json", action="store_true", help='print {"rides": [...], "totals": {...}}')
    p.add_argument("--report", metavar="DIR", help="write sweep.md, sweep.json, iae.png and faults.png into DIR")
    p.add_argument("--force", action="store_true", help="overwrite the report files in --report DIR")


def _given(args: argparse.Namespace, name: str) -> list[str]:
    return getattr(args, name) or _DEFAULTS[name]


def _names(args: argparse.Namespace, name: str) -> list[str]:
    """The comma-separated names of a repeatable flag."""
    return [item.strip() for text in _given(args, name) for item in text.split(",") if item.strip()]


def tasks(args: argparse.Namespace) -> list:
    """The sweep's rides from the options (ConfigError for a bad one)."""
    heights = sweep.parse_values(_given(args, "heights"), float, "height")
    seeds = sweep.parse_values(_given(args, "seeds"), int, "seed")
    for value in seeds:
        if not 0 <= value <= SEED_MAX:
            raise ConfigError(f"--seeds: a seed must be from 0 to {SEED_MAX}, got {value}")
    return sweep.plan(sweep.riders(_given(args, "riders"), heights), _names(args, "scenarios"),
                      sweep.fault_entries(_given(args, "faults")), seeds, _names(args, "controllers"),
                      args.duration, args.set)


def _number(x, unit: str = "") -> str:
    return "-" if x is None else f"{x:.3g}{unit}"


def print_totals(t: dict) -> None:
    """The human form of the totals."""
    print(f"{t['rides']} rides ({t['errors']} errors) in {t['wall_s']:.1f} s: {t['falls']} falls, "
          f"{t['driven_on_ground']} driven on the ground, {t['cuts_at_speed']} cuts above "
          f"{t['cut_speed_threshold_mps']:g} m/s on an upright vehicle; "
          f"falls: {sweep_report.kinds_text(t['falls_by_kind'])}; cuts at speed: "
          f"{sweep_report.kinds_text(t['cuts_at_speed_by_cause'])}")
    print(f"{'fault':32} {'rides':>5} {'falls':>5} {'ground':>6} {'cuts':>5} {'max cut':>8} {'to rest':>8} "
          f"{'|pitch| at rest':>15}")
    for fault, c in t["by_fault"].items():
        print(f"{fault:32} {c['rides']:5d} {c['falls']:5d} {c['driven_on_ground']:6d} {c['cuts_at_speed']:5d} "
              f"{_number(c['max_cut_speed_mps'], ' m/s'):>8} {_number(c['max_time_to_rest_s'], ' s'):>8} "
              f"{_number(c['max_abs_pitch_at_rest_deg'], ' deg'):>15}")
    pct = sweep_report.percent
    for key, dev in t["closed_loop_deviation"].items():   # no fault: rider-to-rider, and the end gains' loop
        print(f"{key}: spread of the true-pitch IAE {pct(t['spread'].get(key))}; largest closed-loop deviation "
              f"from the reference, pitch wn {pct(dev['omega_n_deviation'])} xi {pct(dev['xi_deviation'])}, "
              f"yaw wn {pct(dev['yaw_omega_n_deviation'])} xi {pct(dev['yaw_xi_deviation'])}; "
              f"{dev['no_omega_n']} of {dev['rides']} rides without a wn")


def run(args: argparse.Namespace) -> int:
    rides = tasks(args)
    if args.report:
        sweep_report.check_report(args.report, args.force)
        make_directory(Output("--report", args.report, directory=True))  # an unwritable place fails now
    result = sweep.sweep(rides, args.jobs, args.scheduler)   # a bar on stderr when it is a terminal
    if args.report:
        result["totals"]["report"] = sweep_report.write_report(result, args.report, args.force)
    if args.json:
        print(json.dumps(result))
    else:
        print_totals(result["totals"])
        for row in result["rides"]:
            if row["error"] is not None:
                print(f"error: {row['rider']} {row['scenario']} {row['fault']} seed {row['seed']} "
                      f"{row['controller']}: {row['error']}")
        if args.report:
            print(f"report: {args.report}")
    return 0
