"""`htv ride --can-log FILE` and the `can:player:FILE` backend: a short CAN ride of the
simulated vehicle (the emulated microcontroller on python-can's in-process ``virtual``
bus, as in tests/htv_hw/test_hw_contract.py) logged with python-can's BLF, ASC and
candump writers, read back with python-can's readers, and played back into the host."""

import itertools
import json
import threading

import can
import pytest

from cli_runner import htv
from htv_hw.emulator import McuEmulator
from htv_hw.sim.vehicle import SimVehicle
from htv_hw.transport.can_codec import SAMPLE_IDS, SAMPLE_WHEELS_ID
from htv_hw.transport.can_hal import CanDeviceLink
from tools.cli import main

_channels = itertools.count()
#: what must come out the same when a recording is played back into the host
OUTCOME = ("stop", "final_mode", "cycles", "stop_cycles", "events", "max_abs_pitch_deg", "rms_pitch_deg",
           "yaw_rms_error_deg", "frames_ok", "frames_bad", "samples_missed", "max_late_periods", "faults")


def ride_json(capsys, *argv) -> tuple[int, dict]:
    status = main(["ride", "--duration", "3", "--json", *argv])
    return status, json.loads(capsys.readouterr().out)


def live_ride(capsys, can_log):
    """A CAN ride logged to ``can_log``; (exit status, summary, every frame a sniffer on
    the same virtual bus saw, in order)."""
    channel = f"htv-can-log{next(_channels)}"
    sniffer = can.Bus(interface="virtual", channel=channel)
    vehicle = SimVehicle(scenario="stand", stand_until_armed=True)
    emulator = McuEmulator(vehicle, CanDeviceLink(can.Bus(interface="virtual", channel=channel)),
                           watchdog_s=0.3, lockstep=True)
    thread = threading.Thread(target=emulator.serve, daemon=True)
    thread.start()
    try:
        status, summary = ride_json(capsys, "--backend", f"can:virtual:{channel}", "--can-log", str(can_log))
    finally:
        emulator.stop()
        thread.join(10)
        emulator.link.close()
    seen = []
    while (frame := sniffer.recv(0.0)) is not None:
        seen.append(frame)
    sniffer.shutdown()
    return status, summary, seen


def key(frame: can.Message) -> tuple:
    return frame.arbitration_id, bytes(frame.data)


@pytest.mark.parametrize("suffix", [".blf", ".asc", ".log"])
def test_a_logged_ride_reads_back_and_plays_back_the_same(tmp_path, capsys, suffix):
    path = tmp_path / f"ride{suffix}"
    status, live, seen = live_ride(capsys, path)
    assert live["faults"] == [] and live["stop"] in ("completed", "cut"), live["faults"]
    logged = list(can.LogReader(path))
    assert live["can_log"] == {"path": str(path), "frames": len(logged), "drops": 0, "error": ""}

    # round trip: received frames = the sample frames on the bus from the host's first on (the
    # device starts before the host opens its bus and may send more after it stops reading),
    # sent frames = every frame of the host's, in order
    received = [key(f) for f in logged if f.is_rx]
    sent = [key(f) for f in logged if not f.is_rx]
    on_bus_up = [key(f) for f in seen if f.arbitration_id in SAMPLE_IDS]
    on_bus_down = [key(f) for f in seen if f.arbitration_id not in SAMPLE_IDS]
    first = on_bus_up.index(received[0])
    assert received == on_bus_up[first:first + len(received)] and len(received) >= 2 * live["cycles"]
    assert sent == on_bus_down and len(sent) > live["cycles"]
    assert all(f.arbitration_id in SAMPLE_IDS for f in logged if f.is_rx)
    stamps = [f.timestamp for f in logged]
    assert all(b >= a for a, b in zip(stamps, stamps[1:]))   # the host's clock, in the order it met them

    # the recording played into the host: the same decisions, cycle for cycle
    played_status, played = ride_json(capsys, "--backend", f"can:player:{path}")
    assert played_status == status
    assert {k: played[k] for k in OUTCOME} == {k: live[k] for k in OUTCOME}


def test_can_log_refusals_are_one_line_with_status_2(tmp_path):
    existing = tmp_path / "old.blf"
    existing.write_bytes(b"")
    empty = tmp_path / "empty.log"
    empty.write_text("")
    garbage = tmp_path / "garbage.log"
    garbage.write_text("not a candump line\n")
    cases = [
        (("--can-log", str(tmp_path / "r.csv"), "--backend", "can:virtual:x"), "--can-log", ".blf, .asc, .log"),
        (("--can-log", str(tmp_path / "r.blf")), "--can-log applies to the CAN backends", "not sim"),
        (("--can-log", str(existing), "--backend", "can:virtual:x"), "already exists", "--force"),
        (("--backend", f"can:player:{tmp_path / 'r.csv'}"), "can:player:", ".blf, .asc, .log"),
        (("--backend", f"can:player:{tmp_path / 'missing.log'}"), "cannot read it", "missing.log"),
        (("--backend", f"can:player:{existing}"), "cannot read it as a recording", "old.blf"),
        (("--backend", f"can:player:{empty}"), "the recording holds no frame", "empty.log"),
        (("--backend", f"can:player:{garbage}"), "cannot read it as a recording", "garbage.log"),
    ]
    for args, *named in cases:
        proc = htv("ride", "--duration", "1", *args)
        assert proc.returncode == 2, (args, proc.stderr)
        assert proc.stderr.count("\n") == 1 and all(n in proc.stderr for n in named), proc.stderr


def test_a_can_ride_carries_the_wheel_encoders_and_the_supervisor_uses_them(tmp_path, capsys):
    """The simulated vehicle has encoders: over CAN their counters come in SAMPLE_WHEELS
    frames, reach the log's /htv/sample, and give the supervisor its speed."""
    import replay

    status, summary, seen = live_ride(capsys, tmp_path / "ride.log")
    assert status == 0 or summary["stop"] == "cut", summary
    wheels = [f for f in seen if f.arbitration_id == SAMPLE_WHEELS_ID]
    assert wheels and len(wheels) >= summary["cycles"] - 2
    main(["ride", "--duration", "2", "--backend", f"can:player:{tmp_path / 'ride.log'}", "--out",
          str(tmp_path / "played.mcap"), "--json"])
    capsys.readouterr()
    ride = replay.load(tmp_path / "played.mcap", topics=["/htv/sample", "/htv/measurements"])
    samples, readings = ride["/htv/sample"], ride["/htv/measurements"]
    assert (samples["wheel_left"] >= 0).all() and (samples["wheel_right"] >= 0).all()
    # from the second sample on, each wheel's speed is measured (the first has no predecessor)
    assert (readings["wheel_left.flags"][1:] == 0).all() and (readings["wheel_right.flags"][1:] == 0).all()
