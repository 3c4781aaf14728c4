"""Command-line options shared by the commands: value types that range-check a flag as it is
read (so a bad value is refused before any work, in a message naming the flag), and the
options of the commands that build a controller or a vehicle."""

from __future__ import annotations

import argparse
import math
import os
from typing import Callable

from htv_ctrl.config import ControllerConfig
from htv_ctrl.errors import ConfigError
from htv_ctrl.model import RIDERS, Rider, load_rider


#: the largest seed a command accepts (numpy takes any non-negative integer; 2**63 - 1 fits everywhere)
SEED_MAX = 2**63 - 1


def _bound_text(lo: float | None, hi: float | None, lo_exclusive: bool, unit: str) -> str:
    parts = []
    if lo is not None:
        parts.append(f"greater than {lo:g}{unit} (exclusive)" if lo_exclusive else f"at least {lo:g}{unit}")
    if hi is not None:
        parts.append(f"at most {hi:g}{unit}")
    return " and ".join(parts)


def number(lo: float | None = None, hi: float | None = None, lo_exclusive: bool = False,
           unit: str = "") -> Callable[[str], float]:
    """An argparse ``type``: a finite float within [lo, hi] (``lo_exclusive``: above lo)."""
    suffix = f" {unit}" if unit else ""

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be a number, got {text!r}") from None
        low_ok = lo is None or (value > lo if lo_exclusive else value >= lo)
        if not (math.isfinite(value) and low_ok and (hi is None or value <= hi)):
            raise argparse.ArgumentTypeError(f"must be {_bound_text(lo, hi, lo_exclusive, suffix)}, got {text!r}")
        return value

    parse.__name__ = "number"
    return parse


def count(lo: int, hi: int) -> Callable[[str], int]:
    """An argparse ``type``: an integer from ``lo`` to ``hi``."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be a whole number from {lo} to {hi}, got {text!r}") from None
        if not lo <= value <= hi:
            raise argparse.ArgumentTypeError(f"must be from {lo} to {hi}, got {text!r}")
        return value

    parse.__name__ = "count"
    return parse


#: an argparse ``type`` for a random seed: 0 to SEED_MAX
seed = count(0, SEED_MAX)


def add_controller_options(p: argparse.ArgumentParser) -> None:
    """--config, --set, --filter, --rate."""
    p.add_argument("--config", metavar="FILE.toml", help="controller configuration (default: built-in)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override one configuration key, e.g. pitch.omega_n=6 (repeatable)")
    p.add_argument("--filter", choices=("lpf", "kalman"), help="pitch estimator (default: the configuration's)")
    p.add_argument("--rate", type=float, metavar="HZ", help="control rate in Hz, 50-1000 (default 200)")


def controller_config(args: argparse.Namespace) -> ControllerConfig:
    """The configuration the options describe: file, then --set, --filter, --rate."""
    cfg = ControllerConfig.load(args.config) if args.config else ControllerConfig()
    settings = list(args.set)
    if args.filter:
        settings.append(f"filter.kind={args.filter}")
    if args.rate is not None:
        settings.append(f"rate_hz={args.rate}")
    return cfg.with_settings(settings)


def add_vehicle_options(p: argparse.ArgumentParser) -> None:
    """--rider, --scenario, --seed, --fault: the simulated vehicle."""
    p.add_argument("--rider", metavar="KG|FILE", help=f"rider preset ({', '.join(RIDERS)} kg) or a rider TOML "
                                                      "file with mass and height (default 85)")
    p.add_argument("--scenario", metavar="NAME", help="simulated scenario (default lean-and-turn)")
    p.add_argument("--seed", type=seed, help="random seed of the simulated vehicle (default 0)")
    p.add_argument("--fault", action="append", default=[], metavar="SPEC",
                   help="inject a fault, e.g. tilt:disconnect@12 or frames:drop=0.01@0 (repeatable)")


def rider(value: str | None) -> Rider | str:
    """A preset name as is, otherwise a rider file."""
    if value is None:
        return "85"
    key = value.removesuffix("kg")
    if key in RIDERS:
        return key
    if not os.path.isfile(value):
        raise ConfigError(f"--rider {value!r} is neither a preset ({', '.join(RIDERS)} kg) nor a rider file")
    return load_rider(value)


def rider_file(args: argparse.Namespace) -> str | None:
    """The --rider option's file (an input of the command), None for a preset or none."""
    return args.rider if args.rider is not None and os.path.isfile(args.rider) else None


def vehicle_options(args: argparse.Namespace) -> dict:
    """Keyword options of the simulated vehicle."""
    return {"rider": rider(args.rider), "scenario": args.scenario or "lean-and-turn", "seed": args.seed or 0,
            "faults": list(args.fault)}


def refuse_vehicle_options(args: argparse.Namespace, backend: str) -> None:
    """The simulated-vehicle options make no sense for a real vehicle."""
    for flag in ("rider", "scenario", "seed"):
        if getattr(args, flag) is not None:
            raise ConfigError(f"--{flag} applies to the sim backend only, not {backend}")
    if args.fault:
        raise ConfigError(f"--fault applies to the sim backend only, not {backend}")
