"""Link-level faults: host:silent, frames:duplicate, frames:stall — spec syntax, SimHal, and
the device emulator over a real pty."""

import threading

import pytest

from htv_ctrl.errors import ConfigError, TransportError
from htv_hw.emulator import McuEmulator
from htv_hw.hal import PwmCommand, Status, open_hal
from htv_hw.sim.faults import parse_fault
from htv_hw.sim.hal import open_sim
from htv_hw.sim.vehicle import SimVehicle
from htv_hw.transport.pty import PtyDeviceLink, open_pty


def test_durations_are_the_magnitude():
    spec = parse_fault("host:silent=2@8")
    assert (spec.t_start, spec.t_end) == (8.0, 10.0) and str(spec) == "host:silent=2@8"
    assert spec.active(9.99) and not spec.active(10.0)
    assert parse_fault("frames:stall=0.2@3").t_end == pytest.approx(3.2)
    assert str(parse_fault("frames:duplicate@8")) == "frames:duplicate@8"


@pytest.mark.parametrize("text, words", [
    ("host:silent@8", "needs a magnitude"),
    ("host:silent=2@8-9", "duration as the magnitude"),
    ("frames:stall=0@1", "duration must be > 0 s"),
    ("gyro:silent=1@2", "cannot target 'gyro'"),
    ("host:drop=0.1@0", "cannot target 'host'"),
])
def test_bad_link_faults_are_refused_in_one_line(text, words):
    with pytest.raises(ConfigError, match=words):
        parse_fault(text)


def test_sim_duplicate_returns_one_frame_twice_and_loses_nothing():
    with open_sim(faults="frames:duplicate@0.1") as hal:
        samples = [hal.read() for _ in range(40)]
    seqs = [s.seq for s in samples]
    assert seqs == list(range(1, 21)) + [20] + list(range(21, 40))
    assert samples[19] == samples[20]
    assert hal.stats.frames_lost == 0 and hal.stats.frames_ok == 40


def test_sim_stall_holds_the_frames_then_delivers_them_in_a_burst():
    with open_sim(faults="frames:stall=0.2@0.1") as hal:
        before = [hal.read() for _ in range(19)]               # up to t = 0.095 s
        with pytest.raises(TransportError, match="held"):
            hal.read(0.1)                                      # nothing while stalled
        burst = [hal.read(0.2)]                                # the stall ends: the burst comes
        released = hal.vehicle.t
        burst += [hal.read(0.2) for _ in range(round(released / 0.005) - 20)]
        assert hal.vehicle.t == released                       # the burst costs no simulated time
        after = hal.read(0.1)
    assert released == pytest.approx(0.3, abs=0.006)
    seqs = [s.seq for s in before + burst + [after]]
    assert seqs == list(range(1, len(seqs) + 1))               # every frame, in order
    assert after.t_ns == burst[-1].t_ns + 5_000_000
    assert hal.stats.frames_lost == 0


def test_sim_silent_host_reaches_nothing_and_the_watchdog_trips():
    with open_sim(faults="host:silent=0.5@0.05", fallback=False) as hal:
        hal.read()
        hal.arm()                                              # at 5 ms: reaches the device
        statuses = []
        for k in range(160):
            statuses.append(hal.read().status)
            hal.write(PwmCommand(k, 0.0, 0.0))
    assert statuses[5] == Status.ARMED
    assert statuses[30] == Status.WATCHDOG_TRIPPED | Status.BRAKE   # 0.155 s: no command arrives
    assert statuses[-1] == Status.ARMED                        # after 0.55 s they do again
    assert hal.mcu.watchdog_trips == 1


def test_emulator_duplicates_stalls_and_ignores_a_silent_host_over_a_pty():
    master, path = open_pty()
    link = PtyDeviceLink(master)
    vehicle = SimVehicle(scenario="stand", faults=["frames:duplicate@0.05", "frames:stall=0.3@0.2",
                                                   "host:silent=0.3@0.6"])
    emulator = McuEmulator(vehicle, link, watchdog_s=0.1, fallback=vehicle.fallback_params())
    thread = threading.Thread(target=emulator.serve, args=(200,), daemon=True)
    received, timeouts = [], 0
    with open_hal(f"serial:{path}", rate_hz=200.0) as hal:
        hal.arm()
        assert emulator.wait_until_armed(5.0)
        thread.start()
        while len(received) < 201:
            try:
                received.append(hal.read(0.15))
            except TransportError:
                timeouts += 1                                  # the stall, longer than 0.15 s
                if timeouts > 20:
                    break
            else:
                hal.write(PwmCommand(received[-1].seq, 0.0, 0.0))
        thread.join(10)
    link.close()
    seqs = [s.seq for s in received]
    assert seqs == list(range(1, 11)) + [10] + list(range(11, 201))
    assert timeouts >= 1
    # a host waiting out the stall sends nothing either: the first trip; the silent host's
    # commands are dropped from 0.6 s: the second
    assert emulator.watchdog_trips >= 2
    tripped = [s.t_ns * 1e-9 for s in received if s.status & Status.WATCHDOG_TRIPPED]
    assert any(0.2 < t < 0.5 for t in tripped) and any(0.7 <= t < 0.9 for t in tripped)
