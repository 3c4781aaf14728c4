"""Ride a vehicle with the adaptive robust controller (default: the simulated one).

Runs the controller against a backend for --duration seconds, optionally recording the
ride to an MCAP log (--out), shows a status line while riding (on a terminal, or with
--status), and prints a summary of the ride (or one JSON object with --json).
Backends: sim (in-process simulated vehicle), serial:URL (any pyserial URL or device
path), can:INTERFACE:CHANNEL (any python-can interface), can:player:FILE (a recorded
.blf/.asc/.log file played as the bus; --can-log FILE.blf|.asc|.log records every frame of a CAN
ride in one).  When the ride time is over, or on
Ctrl-C or SIGTERM, the ride ends with a controlled stop (the supervisor brings the vehicle to
rest upright, then disarms; at most --stop-time seconds, then the motors are cut; a second
Ctrl-C cuts at once), then the log is closed.  The exit status says how the ride ended
(listed below); a simulated ride's log carries the simulator's truth on /htv/truth.  --excite makes it an identification ride: a known
band-limited torque is added to the commands (replay.vehicle.excitation.Excitation, recorded in
the log) so that ``htv identify`` can estimate the plant from the log.  --live [HOST:]PORT
also serves the ride read-only over the Foxglove WebSocket protocol from the log writer
(loopback unless --live-public; see ``htv play`` for logs).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import signal
import sys

from htv_ctrl.errors import ConfigError
from htv_hw.hal import open_hal
from htv_hw.sim.hal import SimHal
from replay.vehicle.excitation import ride_pipeline
from replay.vehicle.recorder import Recorder
from replay.vehicle.ride import DEFAULT_STOP_TIMEOUT_S, STOPS, RideLoop
from tools.options import (add_controller_options, add_vehicle_options, controller_config, number,
                           refuse_vehicle_options, rider_file, seed, vehicle_options)
from tools.paths import Output, check_outputs


#: the exit status of each way a ride ends (the summary's ``stop``, :data:`replay.vehicle.ride.STOPS`);
#: 2 is bad input, before anything moves
EXIT_STATUS = {"completed": 0, "operator": 0, "cut": 3, "fallen": 4, "link lost": 5, "log error": 6, "shutdown": 7,
               "never armed": 8}
assert set(EXIT_STATUS) == set(STOPS)
EXIT_STATUS_HELP = """exit status (how the ride ended: the summary's "stop"):
  0  completed: ride time over, controlled stop to rest, disarmed
  0  operator:  Ctrl-C / SIGTERM, controlled stop to rest, disarmed
  2  bad input (options, configuration, backend): nothing was armed
  3  cut:       the controlled stop did not finish within --stop-time, or a second Ctrl-C
  4  fallen:    the supervisor declared a fall
  5  link lost: the sample stream stopped or the link failed
  6  log error: the log could not be written, or lost a replay input (--on-log-error disarm)
  7  shutdown:  a fault: the supervisor brought the vehicle to rest and disarmed (the events say why)
  8  never armed: the ride time ran out with the motors never engaged (never upright and still
                for the supervisor's arming check; the summary's faults give the last estimate)"""


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.epilog = EXIT_STATUS_HELP
    p.formatter_class = argparse.RawDescriptionHelpFormatter
    p.add_argument("--backend", default="sim", metavar="SPEC",
                   help="sim (default), serial:URL, can:INTERFACE:CHANNEL or can:player:FILE.blf|.asc|.log "
                        "(a recorded bus, played as fast as the host reads it)")
    p.add_argument("--duration", type=number(0.0, 86400.0, lo_exclusive=True, unit="s"), default=60.0, metavar="S",
                   help="ride length in seconds (default 60)")
    p.add_argument("--first-sample-timeout", type=number(0.0, 3600.0, lo_exclusive=True, unit="s"), default=5.0,
                   metavar="S", help="how long to wait for the backend's first sample, so the host may start "
                                     "before the device (default 5 s)")
    p.add_argument("--fast", action="store_true",
                   help="sim: simulated time as fast as possible (default: real time)")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    p.add_argument("--out", metavar="RIDE.mcap", help="record the ride to this MCAP log")
    p.add_argument("--can-log", metavar="FILE.blf|.asc|.log",
                   help="CAN backends: log every frame received and sent, in the format of the suffix (Vector BLF, "
                        "Vector ASC, candump log)")
    p.add_argument("--force", action="store_true", help="overwrite an existing --out or --can-log file")
    p.add_argument("--stop-time", type=number(0.0, 600.0, unit="s"), default=DEFAULT_STOP_TIMEOUT_S, metavar="S",
                   help="longest controlled stop at the end of the ride, in seconds of samples, before the motors "
                        f"are cut (default {DEFAULT_STOP_TIMEOUT_S:g})")
    p.add_argument("--on-log-error", choices=("continue", "disarm"), default="continue",
                   help="when the log cannot be written mid-ride, or the recorder's ring is full and a replay input "
                        "is lost: go on riding (default) or stop safely")
    p.add_argument("--status", action=argparse.BooleanOptionalAction, default=None,
                   help="show a status line on stderr while riding (default: when stderr is a terminal)")
    p.add_argument("--live", metavar="[HOST:]PORT",
                   help="also serve the ride over the Foxglove WebSocket protocol, read-only, from the log writer "
                        "(needs --out); HOST defaults to 127.0.0.1, PORT 0 lets the system pick")
    p.add_argument("--live-public", action="store_true",
                   help="allow --live on an address other than loopback (open to every machine that reaches it)")
    p.add_argument("--excite", action="store_true",
                   help="identification ride: add a known band-limited torque to the commands (see htv identify)")
    p.add_argument("--excite-torque", type=number(0.0, 1000.0, unit="N*m"), nargs=2, metavar=("PITCH", "YAW"),
                   help="--excite: rms torques on C_theta and C_delta in N*m (default 6 3)")
    p.add_argument("--excite-band", type=number(0.0, 1000.0, lo_exclusive=True, unit="Hz"), nargs=2,
                   metavar=("LOW", "HIGH"), help="--excite: frequency band in Hz (default 0.3 4)")
    p.add_argument("--excite-window", type=number(0.0, 86400.0, unit="s"), nargs=2, metavar=("T0", "T1"),
                   help="--excite: on from T0 to T1 s of ride time (default 8 to min(39.5, duration))")
    p.add_argument("--excite-seed", type=seed, metavar="N", help="--excite: seed of the excitation noise (default 0)")
    add_controller_options(p)
    add_vehicle_options(p)


def excitation(args: argparse.Namespace):
    """The --excite options' Excitation (replay.offline.identify, validated), or None."""
    given = [flag for flag in ("excite_torque", "excite_band", "excite_window", "excite_seed")
             if getattr(args, flag) is not None]
    if not args.excite:
        if given:
            raise ConfigError(f"--{given[0].replace('_', '-')} needs --excite")
        return None
    from replay.vehicle.excitation import Excitation

    default = Excitation()
    start, stop = args.excite_window or (default.start_s, min(default.stop_s, args.duration))
    if not 0.0 <= start < stop <= args.duration:
        raise ConfigError(f"--excite-window must satisfy 0 <= T0 < T1 <= --duration ({args.duration:g} s), "
                          f"got {start:g} {stop:g}")
    pitch, yaw = args.excite_torque or (default.pitch_torque_rms, default.yaw_torque_rms)
    if args.excite_band is not None and not args.excite_band[0] < args.excite_band[1]:
        raise ConfigError(f"--excite-band must satisfy LOW < HIGH, got {args.excite_band[0]:g} {args.excite_band[1]:g}")
    return Excitation(pitch_torque_rms=pitch, yaw_torque_rms=yaw, band_hz=tuple(args.excite_band or default.band_hz),
                      start_s=start, stop_s=stop, seed=args.excite_seed or 0)


def open_backend(args: argparse.Namespace, rate_hz: float):
    """The HAL the options name."""
    if args.backend == "sim" or args.backend.startswith("sim:"):
        return open_hal(args.backend, rate_hz=rate_hz, paced=not args.fast, **vehicle_options(args))
    refuse_vehicle_options(args, args.backend)
    if args.fast:
        raise ConfigError("--fast applies to the sim backend only")
    return open_hal(args.backend, rate_hz=rate_hz, **({"can_log": args.can_log} if args.can_log else {}))


def check_can_options(args: argparse.Namespace) -> str | None:
    """Refuse --can-log off the CAN backend or with a suffix no writer has; the
    can:player: recording (an input of the ride), or None."""
    if args.can_log is not None:
        if not args.backend.startswith("can:"):
            raise ConfigError(f"--can-log applies to the CAN backends (can:...) only, not {args.backend}")
        from htv_hw.transport.can_log import check_can_file   # python-can only for a CAN ride

        check_can_file(args.can_log, "--can-log")
    return args.backend.removeprefix("can:player:") if args.backend.startswith("can:player:") else None


def print_summary(summary: dict) -> None:
    """The human form of a ride summary."""
    print(f"rode {summary['duration_s']:.1f} s ({summary['cycles']} cycles)")
    print(f"pitch: max {summary['max_abs_pitch_deg']:.2f} deg, rms {summary['rms_pitch_deg']:.2f} deg; "
          f"yaw error rms {summary['yaw_rms_error_deg']:.2f} deg")
    print(f"frames: {summary['frames_ok']} ok, {summary['frames_bad']} bad, {summary['frames_lost']} lost")
    lat = summary["latency_us"]
    print(f"loop: latency p50 {lat['p50']:.0f} us, p99 {lat['p99']:.0f} us, max {lat['max']:.0f} us "
          f"(deadline {summary['deadline_us']:.0f} us), {summary['overruns']} overruns; "
          f"supervisor {summary['final_mode'] or '-'}, {summary['events']} events")
    if "log" in summary:
        log = summary["log"]
        print(f"log: {log['path']}, {log['messages']} messages, {log['drops']} dropped, {log['errors']} write errors")
    if "can_log" in summary:
        can_log = summary["can_log"]
        print(f"can log: {can_log['path']}, {can_log['frames']} frames, {can_log['drops']} dropped"
              + (f", write error: {can_log['error']}" if can_log["error"] else ""))
    if "excitation" in summary:
        e = summary["excitation"]
        print(f"excitation: {e['pitch_torque_rms']:g} N*m rms pitch, {e['yaw_torque_rms']:g} N*m rms yaw, "
              f"{e['band_hz'][0]:g}-{e['band_hz'][1]:g} Hz, {e['start_s']:g}-{e['stop_s']:g} s, seed {e['seed']}")
    print(f"ended: {summary['stop']} (controlled stop {summary['stop_cycles']} cycles); samples: "
          f"{summary['samples_missed']} missed, {summary['samples_duplicated']} duplicated and "
          f"{summary['samples_late']} late (dropped), {summary['sequence_restarts']} sequence restarts, "
          f"at most {summary['max_late_periods']} periods late")
    print("faults: " + ("; ".join(summary["faults"]) if summary["faults"] else "none"))


def scenario_description(args: argparse.Namespace, config) -> dict:
    """What the log says about where it was recorded."""
    desc = {"backend": args.backend, "duration_s": args.duration, "rate_hz": config.rate_hz}
    if args.backend.startswith("sim"):
        rider = vehicle_options(args)["rider"]
        desc.update({"rider": rider if isinstance(rider, str) else dataclasses.asdict(rider),
                     "scenario": args.scenario or "lean-and-turn", "seed": args.seed or 0,
                     "faults": list(args.fault), "paced": not args.fast})
    return desc


def _status_writer(text: str) -> None:
    sys.stderr.write("\r" + text)
    sys.stderr.flush()


def live_address(args: argparse.Namespace) -> tuple[str, int] | None:
    """The (host, port) of --live (validated, its warning printed), or None."""
    if args.live is None:
        if args.live_public:
            raise ConfigError("--live-public needs --live")
        return None
    from replay.log.live import check_address, parse_address

    host, port = parse_address(args.live)
    warning = check_address(host, args.live_public)
    if warning:
        print(f"htv {args.command}: {warning}", file=sys.stderr)
    return host, port


def run(args: argparse.Namespace) -> int:
    recording = check_can_options(args)
    live = live_address(args)
    if live is not None and not args.out:
        raise ConfigError("--live needs --out: the live view is served by the log writer")
    check_outputs([Output("--out", args.out), Output("--can-log", args.can_log)],
                  [("the --config file", args.config), ("the --rider file", rider_file(args)),
                   ("the can:player recording", recording)], args.force)
    config = controller_config(args)
    excite = excitation(args)
    pipeline = ride_pipeline(config, excite)
    show_status = sys.stderr.isatty() if args.status is None else args.status
    recorder = None
    with open_backend(args, config.rate_hz) as hal:
        if args.out:  # every error of the log's path comes here, before the motors are armed
            # the rider's own configuration: an excited log's replay rebuilds the ExcitedPipeline
            # (and its raised NIS threshold) from it and the excitation record
            recorder = Recorder(args.out, {"config": config, "devices": pipeline.devices,
                                           "scenario": scenario_description(args, config),
                                           **({"excitation": excite} if excite else {})}, force=args.force,
                                lossless=args.fast,  # simulated time may wait for the disk; a vehicle never
                                live=live)
            if live is not None:
                print(f"htv ride: live view on ws://{live[0]}:{recorder.live_port}", file=sys.stderr, flush=True)
            if isinstance(hal, SimHal):   # the simulator's truth on its own channel, /htv/truth
                hal.vehicle.on_sample = recorder.record_truth
        loop = RideLoop(hal, pipeline, recorder, _status_writer if show_status else None,
                        disarm_on_log_error=args.on_log_error == "disarm", stop_timeout_s=args.stop_time,
                        first_read_timeout_s=args.first_sample_timeout)
        previous = {sig: signal.signal(sig, lambda *_: loop.stop()) for sig in (signal.SIGINT, signal.SIGTERM)}
        try:
            summary = loop.run(args.duration)   # stops the motors before it returns
        finally:
            for sig, handler in previous.items():
                signal.signal(sig, handler)
            if recorder is not None:
                recorder.close()
    if show_status:
        sys.stderr.write("\n")
    if excite is not None:
        summary["excitation"] = excite.to_dict()
    if recorder is not None:
        summary["log"] = {"path": args.out, "drops": recorder.drops, "errors": recorder.errors,
                          "messages": recorder.messages_written}
        if live is not None:
            summary["live"] = {"host": live[0], "port": recorder.live_port}
    if getattr(hal, "frame_log", None) is not None:
        summary["can_log"] = hal.frame_log.summary()
    if args.json:
        print(json.dumps(summary))
    else:
        print_summary(summary)
    for fault in summary["faults"]:
        if fault.startswith(("TransportError", "DeviceFault")):
            print(f"htv ride: error: {fault}", file=sys.stderr)
    return EXIT_STATUS[summary["stop"]]
