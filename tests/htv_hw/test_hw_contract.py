"""The HAL contract, run unchanged against every backend.

sim — the in-process simulated vehicle; serial — `htv sim-device --serial pty` in its own
process, reached over a real pseudo-terminal; slcan — `htv sim-device --can slcan` in its
own process, an emulated slcan adapter that python-can's own slcan interface opens;
virtual — the emulator in a thread on python-can's in-process ``virtual`` bus.
"""

import itertools
import subprocess
import sys
import threading
import time

import can
import pytest

from htv_ctrl.config import ControllerConfig
from htv_hw.emulator import McuEmulator
from htv_hw.hal import PwmCommand, Status, open_hal
from htv_hw.sim.vehicle import SimVehicle
from htv_hw.transport.can_hal import CanDeviceLink
from replay.vehicle.pipeline import Pipeline
from replay.vehicle.ride import ride

RATE = 200.0
_channels = itertools.count()


class SimDevice:
    """`htv sim-device` in a subprocess; ``spec`` is the HAL string that reaches it."""

    def __init__(self, kind: str, *extra: str, lockstep: bool = True, scenario: str = "stand") -> None:
        flag = ["--serial", "pty"] if kind == "serial" else ["--can", "slcan"]
        pacing = ["--lockstep", "--watchdog-ms", "300"] if lockstep else []
        self.proc = subprocess.Popen([sys.executable, "-m", "tools.cli", "sim-device", *flag, *pacing,
                                      "--scenario", scenario, *extra],
                                     stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        path = self.proc.stdout.readline().strip()
        assert path.startswith("/dev/"), self.proc.stderr.read()
        self.spec = f"serial:{path}" if kind == "serial" else f"can:slcan:{path}"
        self.options = {} if kind == "serial" else {"sleep_after_open": 0}

    def stop(self) -> None:
        self.proc.kill()
        self.proc.wait(5)


@pytest.fixture(params=["sim", "serial", "slcan", "virtual"])
def backend(request):
    """(spec, options, stop) for each backend."""
    if request.param == "sim":
        yield "sim:stand", {}, None
    elif request.param in ("serial", "slcan"):
        device = SimDevice(request.param)
        yield device.spec, device.options, device
        device.stop()
    else:
        channel = f"contract{next(_channels)}"
        vehicle = SimVehicle(scenario="stand", stand_until_armed=True)
        emulator = McuEmulator(vehicle, CanDeviceLink(can.Bus(interface="virtual", channel=channel)),
                               watchdog_s=0.3, lockstep=True)
        thread = threading.Thread(target=emulator.serve, daemon=True)
        thread.start()
        yield f"can:virtual:{channel}", {}, None
        emulator.stop()
        thread.join(10)
        emulator.link.close()


def test_samples_arrive_in_order_at_the_declared_rate(backend):
    spec, options, _ = backend
    with open_hal(spec, rate_hz=RATE, **options) as hal:
        assert hal.rate_hz == RATE
        samples = []
        for k in range(20):
            samples.append(hal.read(1.0))
            hal.write(PwmCommand(samples[-1].seq, 0.0, 0.0))
        seqs = [s.seq for s in samples]
        assert seqs == list(range(seqs[0], seqs[0] + 20))
        steps = {b.t_ns - a.t_ns for a, b in zip(samples, samples[1:])}
        assert steps == {int(1e9 / RATE)}
        for s in samples:
            assert 0 <= s.gyro <= 1023 and 0 <= s.tilt <= 1023 and 0 <= s.pot <= 1023


def test_arm_and_disarm_show_in_the_status_bits(backend):
    spec, options, _ = backend
    with open_hal(spec, rate_hz=RATE, **options) as hal:
        first = hal.read(1.0)
        assert not first.status & Status.ARMED
        hal.arm()
        statuses = []
        for _ in range(10):
            hal.write(PwmCommand(0, 0.0, 0.0))
            statuses.append(hal.read(1.0).status)
        assert statuses[-1] & Status.ARMED
        hal.disarm()
        for _ in range(5):
            status = hal.read(1.0).status
        assert not status & Status.ARMED and not hal.armed


def test_a_short_ride_balances_with_no_bad_frames(backend):
    spec, options, _ = backend
    with open_hal(spec, rate_hz=RATE, **options) as hal:
        summary = ride(hal, Pipeline(ControllerConfig()), 3.0, read_timeout_s=1.0, stop_timeout_s=0.0)
    assert summary["faults"] == []
    assert summary["max_abs_pitch_deg"] < 10.0
    assert summary["frames_bad"] == 0 and summary["frames_lost"] == 0


def test_closing_is_clean_and_idempotent(backend):
    spec, options, _ = backend
    hal = open_hal(spec, rate_hz=RATE, **options)
    hal.read(1.0)
    hal.close()
    hal.close()
    assert not hal.armed


def test_a_vanishing_device_is_a_transport_error_and_a_safe_stop():
    device = SimDevice("serial")
    with open_hal(device.spec, rate_hz=RATE) as hal:
        ride_result = {}

        def kill_soon():
            time.sleep(0.5)
            device.stop()

        threading.Thread(target=kill_soon).start()
        ride_result = ride(hal, Pipeline(ControllerConfig()), 600.0, read_timeout_s=1.0, stop_timeout_s=0.0)
    assert len(ride_result["faults"]) == 1 and ride_result["faults"][0].startswith("TransportError")
    assert "\n" not in ride_result["faults"][0]
    assert not hal.armed


def test_corrupted_and_dropped_frames_are_counted_not_delivered():
    # real time, as on a vehicle: a lost frame is a missed sample, not a stall
    device = SimDevice("serial", "--fault", "frames:corrupt=0.05@0", "--fault", "frames:drop=0.05@0", lockstep=False)
    try:
        with open_hal(device.spec, rate_hz=RATE) as hal:
            summary = ride(hal, Pipeline(ControllerConfig()), 4.0, read_timeout_s=1.0, stop_timeout_s=0.0)
    finally:
        device.stop()
    assert summary["faults"] == []
    assert summary["frames_bad"] > 5 and summary["frames_lost"] > summary["frames_bad"]


@pytest.mark.parametrize("rider", ["60", "85"])
def test_lean_and_turn_over_a_pty_to_sim_device(rider):
    """The issue's acceptance ride (60 s, lean and turn), in lockstep to keep CI fast."""
    device = SimDevice("serial", "--rider", rider, scenario="lean-and-turn")
    try:
        with open_hal(device.spec, rate_hz=RATE) as hal:
            summary = ride(hal, Pipeline(ControllerConfig()), 60.0, read_timeout_s=1.0, stop_timeout_s=0.0)
    finally:
        device.stop()
    assert summary["faults"] == [] and summary["cycles"] == 12000
    assert summary["max_abs_pitch_deg"] < 10.0
    assert summary["frames_bad"] == 0 and summary["frames_lost"] == 0
