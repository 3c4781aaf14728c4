"""Identify the plant from an identification ride's log, and ride the what-if on it.

``htv identify RIDE.mcap`` estimates pitch A43, B4 and yaw A66, B6 of eq (1) and each
channel's constant (friction/bias) term from a log recorded with ``htv ride --excite``
(replay.offline.identify.identify_log; docs/identification.md), over the excitation's window or
``--window T0 T1``, and prints them with their 95 % intervals, whether each is
identified, and the fit quality (R², residual).  On a recovered log with gaps (``htv log
recover``) it uses the data before the first gap — or, when the log's start is lost, from
the first checkpoint after it (ride time still from cycle 0) — and says where that
starts and ends (``data_ends``).  ``--figure FIT.png`` writes the fit
figure; ``--json`` prints one object.  ``--what-if --set KEY=VALUE`` (repeatable) or
``--filter`` rides the full simulator closed loop on the identified plant twice — with
the logged configuration and with the changed one — and prints both rides' metrics
(max |pitch|, IAE, control effort, final supervisor mode).  A log without an excitation
or too short to identify, and a bad --set, give one line and exit status 2.
"""

from __future__ import annotations

import argparse
import json

from tools.options import number, seed
from tools.paths import Output, check_outputs

_UNITS = {"A43": "1/s^2", "B4": "rad/(s^2*N*m)", "A66": "1/s", "B6": "rad/(s^2*N*m)"}
_BIAS = {"pitch": "constant term (lean, rolling resistance, gyro offset: not a physical constant)",
         "yaw": "constant term (Coulomb friction, asymmetry)"}
_METRICS = (("max_abs_pitch_deg", "max |pitch| [deg]"), ("pitch_iae", "pitch IAE [rad*s]"),
            ("yaw_iae", "yaw IAE [rad*s]"), ("pitch_effort", "pitch effort [N^2*m^2*s]"),
            ("yaw_effort", "yaw effort [N^2*m^2*s]"))


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("log", metavar="RIDE.mcap", help="the log of an identification ride (htv ride --excite)")
    p.add_argument("--window", type=number(), nargs=2, metavar=("T0", "T1"),
                   help="identify over T0..T1 s of ride time (default: the excitation's window)")
    p.add_argument("--figure", metavar="FIT.png", help="write the fit-quality figure (PNG)")
    p.add_argument("--force", action="store_true", help="overwrite an existing --figure file")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--what-if", action="store_true",
                   help="ride the simulator closed loop on the identified plant, logged and changed configuration")
    p.add_argument("--set", dest="settings", action="append", default=[], metavar="KEY=VALUE",
                   help="--what-if: the configuration change (repeatable), e.g. pitch.omega_n=6")
    p.add_argument("--filter", choices=("lpf", "kalman"), help="--what-if: ride with this pitch estimator")
    p.add_argument("--duration", type=number(0.0, 3600.0, lo_exclusive=True, unit="s"), default=30.0, metavar="S",
                   help="--what-if: ride length (default 30 s)")
    p.add_argument("--scenario", default="lean-and-turn", metavar="NAME",
                   help="--what-if: the rider's inputs (default lean-and-turn)")
    p.add_argument("--seed", type=seed, default=0, metavar="N", help="--what-if: sensor noise seed (default 0)")


def _print_identification(path: str, summary: dict) -> None:
    from replay.offline.identify import seconds_span

    ends = "" if summary["data_ends"] is None else f"; {summary['data_ends']['text']}"
    print(f"{path}: identified over {seconds_span(*summary['window_s'])} of ride time{ends}")
    for channel in ("pitch", "yaw"):
        fit = summary[channel]
        print(f"{channel}: R^2 {fit['r2']:.3f} (physical terms {fit['r2_physical']:.3f}), residual rms "
              f"{fit['residual_rms']:.3g} rad/s^2, {fit['n_windows']} windows")
        for name, c in fit["coefficients"].items():
            low, high = c["ci95"]
            print(f"  {name:<4} {c['estimate']:>10.4g} {_UNITS[name]:<14} 95 % [{low:.4g}, {high:.4g}]  "
                  f"{'identified' if c['identified'] else 'NOT identified'}")
        print(f"  bias {fit['bias']:>10.4g} {'rad/s^2':<14} {_BIAS[channel]}")


def _print_what_if(w: dict) -> None:
    rider = w["rider"]
    changed = ", ".join(f"{key} {a!r} -> {b!r}" for key, (a, b) in w["changed"].items())
    print(f"what-if, closed loop on the identified plant (rider {rider['mass_kg']:.1f} kg, {rider['height_m']:.2f} m; "
          f"{w['scenario']} {w['duration_s']:g} s, seed {w['seed']}): {changed}")
    before, after = w["before"], w["after"]
    print(f"  {'':<26} {'before':>12} {'after':>12}")
    for key, label in _METRICS:
        print(f"  {label:<26} {before[key]:>12.4g} {after[key]:>12.4g}")
    print(f"  {'final mode':<26} {before['final_mode'] or '-':>12} {after['final_mode'] or '-':>12}")
    for label, metrics in (("before", before), ("after", after)):
        if metrics["faults"]:
            print(f"  faults {label}: {'; '.join(metrics['faults'])}")


def run(args: argparse.Namespace) -> int:
    from htv_ctrl.errors import ConfigError
    from replay.offline import engine, identify, simulated, whatif
    from replay.log.reader import RideLog

    if not args.what_if and (args.settings or args.filter is not None):
        raise ConfigError("--set and --filter need --what-if")
    check_outputs([Output("--figure", args.figure)], [("the ride log", args.log)], args.force)
    if args.what_if:
        from htv_hw.sim.scenario import scenario_preset

        scenario_preset(args.scenario)  # an unknown name before minutes of work
    ride = engine.load_ride(RideLog.open(args.log))
    changed = None
    if args.what_if:
        if not (args.settings or args.filter is not None):
            raise ConfigError("--what-if needs a change: give --set KEY=VALUE or --filter")
        changed = whatif.whatif_config(ride.config, args.settings, args.filter)  # validated before the fit
    ends = engine.data_ends(ride)
    try:
        result = identify.identify_log(ride, window=args.window)
    except (ConfigError, identify.IdentificationError) as err:
        if ends is None:
            raise
        raise type(err)(f"{err}; {ends['text']}") from None
    out = {"path": ride.path, "cycles": ride.cycles, "excitation": ride.excitation.to_dict(), **result.summary(),
           "data_ends": ends}
    if args.figure is not None:
        try:
            identify.fit_figure(result, identify.RideArrays.from_log(ride), args.figure)
        except OSError as err:
            raise ConfigError(f"cannot write --figure {args.figure}: {err.strerror or err}") from None
        out["figure"] = args.figure
    if changed is not None:
        out["what_if"] = simulated.what_if_change(result, ride.config, changed, args.duration, args.scenario,
                                                 args.seed)
    if args.json:
        print(json.dumps(out, indent=2, ensure_ascii=False))
        return 0
    _print_identification(ride.path, out)
    if args.figure is not None:
        print(f"wrote {args.figure}")
    if changed is not None:
        _print_what_if(out["what_if"])
    return 0
