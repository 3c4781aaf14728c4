"""Reproduce the paper's simulations (§4.2) and rider experiments (§4.4).

Writes PNG figures like Figs 7–10 and 14–15 and DIR/summary.json with, for every
controller and rider, the IAE, peak error, 2 % settling time, steady-state error and
control effort of pitch and yaw, and the paper's claims checked against them.
"""

from __future__ import annotations

import argparse
import json

from tools.options import number
from tools.paths import Output, check_outputs


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", default="paper-out", metavar="DIR", help="output folder (default: paper-out)")
    p.add_argument("--force", action="store_true", help="write into an existing --out folder")
    p.add_argument("--duration", type=number(2.0, 600.0, unit="s"), default=20.0, metavar="S",
                   help="length of each command profile in seconds (default 20)")
    p.add_argument("--json", action="store_true", help="print summary.json's object (and out) instead of the table")


def run(args: argparse.Namespace) -> int:
    from replay.offline.paper import run_paper

    check_outputs([Output("--out", args.out, directory=True)], [], args.force)
    summary = run_paper(args.out, args.duration)
    if args.json:
        print(json.dumps({**summary, "out": args.out}))
        return 0
    for claim in summary["claims"]:
        print(f"[{'reproduces' if claim['reproduces'] else 'does not reproduce'}] {claim['claim']}")
    rows = [r for r in summary["results"]]
    print(f"{'study':8} {'controller':15} {'rider':5} {'pitch IAE':>10} {'pitch sse':>10} {'yaw IAE':>9}")
    for r in rows:
        print(f"{r['study']:8} {r['controller']:15} {r['rider']:5} {r['pitch']['iae']:10.4f} "
              f"{r['pitch']['steady_state_error']:10.5f} {r['yaw']['iae']:9.4f}")
    print(f"wrote {args.out}/summary.json and {len(summary['figures'])} figures")
    return 0
