"""Run the simulated vehicle as its microcontroller would, at the far end of a transport.

--serial pty opens a pseudo-terminal and speaks the serial protocol there;
--can slcan emulates an slcan USB-CAN adapter on a pseudo-terminal, which the host opens
with python-can's slcan interface (can:slcan:/dev/pts/N).  The device path is printed
alone on the first line of stdout; the device then serves until killed (SIGINT or
SIGTERM end it cleanly) or --samples are sent.  When no command arrives for
--watchdog-ms while armed, the microcontroller balances the vehicle on its own law,
brings it to rest and then cuts the motors (docs/protocol.md; --no-fallback: cut at
once).  --truth-out FILE writes the simulated vehicle's true final state as JSON on exit.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import signal
import sys
from typing import TextIO

from htv_ctrl.errors import ConfigError
from htv_hw.emulator import McuEmulator
from htv_hw.sim.vehicle import SimVehicle
from tools.options import add_vehicle_options, count, number, rider_file, vehicle_options
from tools.paths import Output, check_outputs


def add_arguments(p: argparse.ArgumentParser) -> None:
    where = p.add_mutually_exclusive_group(required=True)
    where.add_argument("--serial", choices=("pty",), help="serve the serial protocol on a new pty")
    where.add_argument("--can", choices=("slcan",), help="emulate an slcan CAN adapter on a new pty")
    p.add_argument("--rate", type=number(0.0, 10_000.0, lo_exclusive=True, unit="Hz"), default=200.0, metavar="HZ",
                   help="sample rate (default 200)")
    p.add_argument("--watchdog-ms", type=number(1.0, 10_000.0, unit="ms"), default=50.0, metavar="MS",
                   help="command watchdog: PWM off after this long without a command (default 50)")
    p.add_argument("--bitrate", type=int, metavar="BIT/S",
                   help="--can: the bus bit rate, one of the slcan rates (default 500000)")
    p.add_argument("--lockstep", action="store_true",
                   help="send the next sample as soon as a command answers the last (tests), not in real time")
    p.add_argument("--samples", type=count(1, 10**12), metavar="N",
                   help="stop after N samples (default: serve until killed)")
    p.add_argument("--fallback", action=argparse.BooleanOptionalAction, default=True,
                   help="balance on the microcontroller's own law when the host falls silent, stop, then cut "
                        "(default); --no-fallback cuts the motors when the watchdog trips")
    p.add_argument("--truth-out", metavar="FILE.json",
                   help="on exit, write the vehicle's true final state (pitch, speed, fallen, ...) and the "
                        "microcontroller's status as JSON")
    p.add_argument("--force", action="store_true", help="overwrite an existing --truth-out file")
    add_vehicle_options(p)


def run(args: argparse.Namespace) -> int:
    if args.serial and args.bitrate is not None:
        raise ConfigError("--bitrate applies to --can only: a serial link has no bus bit rate")
    check_outputs([Output("--truth-out", args.truth_out)], [("the --rider file", rider_file(args))], args.force)
    truth_file = open_truth_file(args.truth_out) if args.truth_out else None
    vehicle = SimVehicle(rate_hz=args.rate, stand_until_armed=True, **vehicle_options(args))
    if args.serial:
        from htv_hw.transport.pty import PtyDeviceLink, open_pty

        master, path = open_pty()
        link = PtyDeviceLink(master)
    else:
        from htv_hw.transport.slcan_emulator import SlcanAdapter

        try:
            adapter = SlcanAdapter(**({} if args.bitrate is None else {"bus_bitrate": args.bitrate}))
        except ConfigError as err:
            raise ConfigError(f"--bitrate: {err}") from None
        path, link = adapter.port_name, adapter.device_link()
    print(path, flush=True)
    emulator = McuEmulator(vehicle, link, watchdog_s=args.watchdog_ms / 1000.0, lockstep=args.lockstep,
                           fallback=vehicle.fallback_params() if args.fallback else None)
    previous = {sig: signal.signal(sig, lambda *_: emulator.stop()) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        emulator.serve(args.samples)
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        link.close()
        if truth_file is not None:
            write_truth(truth_file, vehicle, emulator)
    print(f"served {vehicle.state().t:.1f} s, {emulator.watchdog_trips} watchdog trips", file=sys.stderr)
    return 0


def open_truth_file(path: str) -> TextIO:
    """The --truth-out file, opened before serving so a bad path fails at once."""
    try:
        return open(path, "w", encoding="utf-8")
    except OSError as err:
        raise ConfigError(f"--truth-out {path}: {err.strerror}") from None


def write_truth(file: TextIO, vehicle: SimVehicle, emulator: McuEmulator) -> None:
    """The vehicle's true final state (SI units, as :class:`~htv_hw.sim.vehicle.TrueState`)
    with the microcontroller's phase, status bits and watchdog trips, as one JSON object."""
    mcu = emulator.mcu
    with file:
        json.dump({"state": dataclasses.asdict(vehicle.state()), "mcu_phase": mcu.phase.name,
                   "status": mcu.status(), "watchdog_trips": mcu.watchdog_trips}, file)
