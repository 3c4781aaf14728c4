"""CanHal against the emulated microcontroller, over python-can's ``virtual`` bus and
over the emulated slcan adapter on a pty (opened with python-can's own slcan
interface, as a real adapter would be)."""

import threading
import time

import can
import pytest

from htv_ctrl.errors import ConfigError, TransportError
from htv_hw.emulator import McuEmulator
from htv_hw.hal import PwmCommand, Sample, Status, open_hal
from htv_hw.transport.can_codec import COMMAND_ID
from htv_hw.transport.can_hal import CanDeviceLink, CanHal
from htv_hw.transport.slcan_emulator import SlcanAdapter

RATE_HZ = 200.0


class ScriptedVehicle:
    """A deterministic stand-in for the simulated vehicle: counts that follow a fixed
    pattern, a sequence number that starts near the uint16 wrap, and a record of every
    (command, armed) the emulator applies."""

    rate_hz = RATE_HZ

    def __init__(self, first_seq=65530):
        self.first_seq = first_seq
        self.sent: list[Sample] = []
        self.applied: list[tuple[PwmCommand, bool]] = []

    def next_sample(self) -> Sample:
        k = len(self.sent)
        gyro = (k * 37) % 4096
        s = Sample(t_ns=k * 5_000_000, seq=(self.first_seq + k) & 0xFFFF, gyro=gyro,
                   tilt=4095 - gyro, pot=k % 4096,
                   battery=-1 if k % 3 == 0 else 1000 + k,
                   status=Status.ADC_OVERRUN if k % 5 == 0 else 0)
        self.sent.append(s)
        return s

    def apply(self, cmd: PwmCommand, armed: bool) -> None:
        if not self.applied or self.applied[-1] != (cmd, armed):
            self.applied.append((cmd, armed))


@pytest.fixture(params=["virtual", "slcan"])
def transport(request):
    """(open the host HAL with options, the device link, the slcan adapter or None)."""
    opened = []
    if request.param == "virtual":
        channel = f"htv-test:{request.node.nodeid}"
        link = CanDeviceLink(can.Bus(interface="virtual", channel=channel))
        adapter = None
        spec = f"can:virtual:{channel}"
        extra = {}
    else:
        adapter = SlcanAdapter(bus_bitrate=500_000)
        link = adapter.device_link()
        spec = f"can:slcan:{adapter.port_name}@115200"
        extra = {"sleep_after_open": 0}

    def open_host(**options) -> CanHal:
        hal = open_hal(spec, rate_hz=RATE_HZ, **extra, **options)
        opened.append(hal)
        return hal

    yield open_host, link, adapter
    for hal in opened:
        hal.close()
    link.close()


def run_emulator(emulator, samples, armed=False):
    """Serve ``samples`` samples on a thread; with ``armed``, first wait until the host's
    ARM request has reached the emulator, so every sample carries the ARMED status."""
    if armed:
        assert emulator.wait_until_armed(timeout_s=2.0)
    thread = threading.Thread(target=emulator.serve, kwargs={"max_samples": samples},
                              daemon=True)
    thread.start()
    return thread


def duty(k, n):
    return round((k - n / 2) / n, 4)


def test_samples_up_and_commands_down_in_lockstep(transport):
    open_host, link, _ = transport
    hal = open_host()
    vehicle = ScriptedVehicle()
    emulator = McuEmulator(vehicle, link, watchdog_s=1.0, lockstep=True)
    n = 40
    hal.arm()
    thread = run_emulator(emulator, n, armed=True)
    received, commands = [], []
    for k in range(n):
        received.append(hal.read(timeout_s=2.0))
        cmd = PwmCommand(k, duty(k, n), -duty(k, n), brake=k % 7 == 0)
        hal.write(cmd)
        commands.append(cmd)
    thread.join(timeout=5.0)
    assert not thread.is_alive()

    assert received == [Sample(s.t_ns, s.seq, s.gyro, s.tilt, s.pot, s.battery,
                               s.status | Status.ARMED) for s in vehicle.sent]
    assert [s.seq for s in received[4:8]] == [65534, 65535, 0, 1]
    stats = hal.stats
    assert (stats.frames_ok, stats.frames_bad, stats.frames_lost, stats.resyncs) == \
        (2 * n, 0, 0, 0)

    def raw(c):
        return c.seq, round(c.duty_left * 10000), round(c.duty_right * 10000), c.brake

    assert vehicle.applied[0] == (PwmCommand(0, 0.0, 0.0, False), True)
    assert [raw(c) for c, _ in vehicle.applied[1:]] == [raw(c) for c in commands]
    assert all(armed for _, armed in vehicle.applied)
    assert emulator.watchdog_trips == 0 and link.stats.frames_bad == 0

    with pytest.raises(TransportError, match="quiet for 0.05 s"):
        hal.read(timeout_s=0.05)        # the microcontroller has stopped


def test_watchdog_trips_when_the_host_stops_sending(transport):
    open_host, link, _ = transport
    hal = open_host()
    vehicle = ScriptedVehicle(first_seq=0)
    emulator = McuEmulator(vehicle, link, watchdog_s=0.1)
    hal.arm()
    thread = run_emulator(emulator, 100, armed=True)
    statuses = []
    for k in range(100):
        s = hal.read(timeout_s=2.0)
        statuses.append(s.status)
        if k < 5:
            hal.write(PwmCommand(k, 0.5, 0.5))
    thread.join(timeout=5.0)

    tripped = [bool(st & Status.WATCHDOG_TRIPPED) for st in statuses]
    first = tripped.index(True)
    assert 5 <= first < 80                       # ~20 periods after the last command
    assert all(tripped[first:])
    assert not any(st & Status.ARMED for st in statuses[first:])
    assert all(st & Status.ARMED for st in statuses[:5])
    assert emulator.watchdog_trips == 1
    last_cmd, last_armed = vehicle.applied[-1]
    assert (last_cmd.duty_left, last_cmd.duty_right, last_cmd.brake, last_armed) == \
        (0.0, 0.0, True, False)


def test_heartbeat_holds_off_the_watchdog(transport):
    open_host, link, _ = transport
    hal = open_host()
    emulator = McuEmulator(ScriptedVehicle(first_seq=0), link, watchdog_s=0.1)
    hal.arm()
    hal.write(PwmCommand(0, 0.25, 0.25))
    thread = run_emulator(emulator, 40, armed=True)
    statuses = []
    for _ in range(40):
        statuses.append(hal.read(timeout_s=2.0).status)
        hal.heartbeat()
    thread.join(timeout=5.0)
    assert emulator.watchdog_trips == 0
    assert all(st & Status.ARMED and not st & Status.WATCHDOG_TRIPPED for st in statuses)


def test_quiet_bus_raises_instead_of_hanging(transport):
    open_host, _, _ = transport
    hal = open_host()
    start = time.monotonic()
    with pytest.raises(TransportError) as info:
        hal.read(timeout_s=0.05)
    assert time.monotonic() - start < 1.0
    assert str(info.value) == f"CAN bus {hal.name} quiet for 0.05 s"


def test_device_drops_out_of_range_commands(transport):
    open_host, link, _ = transport
    hal = open_host()
    emulator = McuEmulator(ScriptedVehicle(first_seq=0), link, watchdog_s=1.0,
                           lockstep=True)
    too_much = (1 | 20000 << 16).to_bytes(7, "little")
    hal.bus.send(can.Message(arbitration_id=COMMAND_ID, data=too_much,
                             is_extended_id=False))
    hal.write(PwmCommand(2, 0.0, 0.0))
    thread = run_emulator(emulator, 1)
    hal.read(timeout_s=2.0)
    hal.write(PwmCommand(3, 0.0, 0.0))
    thread.join(timeout=5.0)
    assert (link.stats.frames_bad, link.stats.frames_ok) == (1, 2)
    assert emulator.vehicle.applied == [(PwmCommand(2, 0.0, 0.0, False), False),
                                        (PwmCommand(3, 0.0, 0.0, False), False)]


def test_slcan_host_at_the_wrong_bitrate_hears_nothing():
    adapter = SlcanAdapter(bus_bitrate=500_000)
    link = adapter.device_link()
    hal = open_hal(f"can:slcan:{adapter.port_name}", bitrate=250_000, sleep_after_open=0)
    try:
        vehicle = ScriptedVehicle(first_seq=0)
        emulator = McuEmulator(vehicle, link, watchdog_s=0.05)
        hal.arm()
        run_emulator(emulator, 10).join(timeout=5.0)
        with pytest.raises(TransportError, match="quiet"):
            hal.read(timeout_s=0.05)
        assert adapter.bitrate == 250_000 and adapter.frames_dropped == 20
        assert not emulator.armed
    finally:
        hal.close()
        link.close()


def test_slcan_adapter_answers_python_cans_queries():
    adapter = SlcanAdapter(serial_number="AB12", version="0213")
    stop = threading.Event()

    def pump():
        while not stop.is_set():
            adapter.recv(0.001)

    thread = threading.Thread(target=pump, daemon=True)
    thread.start()
    hal = open_hal(f"can:slcan:{adapter.port_name}", sleep_after_open=0)
    try:
        assert hal.bus.get_version(timeout=2.0) == (2, 13)
        assert hal.bus.get_serial_number(timeout=2.0) == "AB12"
    finally:
        hal.close()
        stop.set()
        thread.join(timeout=2.0)
        adapter.shutdown()


# -- opening ---------------------------------------------------------------------------
@pytest.mark.parametrize("spec, error, named", [
    ("can:nosuchbus:x", ConfigError, "'nosuchbus'"),
    ("can:virtual", ConfigError, "can:INTERFACE:CHANNEL"),
    ("can::x", ConfigError, "can:INTERFACE:CHANNEL"),
    ("can:slcan:/dev/htv-no-such-port", TransportError, "/dev/htv-no-such-port"),
])
def test_bad_specs_raise_one_line(spec, error, named):
    with pytest.raises(error) as info:
        open_hal(spec, sleep_after_open=0)
    assert named in str(info.value) and "\n" not in str(info.value)


def test_channel_is_split_at_the_first_colon_only():
    channel = "htv-test:colons:in@the:name"
    link = CanDeviceLink(can.Bus(interface="virtual", channel=channel))
    with open_hal(f"can:virtual:{channel}") as hal:
        assert hal.name == f"virtual:{channel}"
        hal.heartbeat()
        assert [type(m).__name__ for m in link.poll()] == ["Heartbeat"]
    link.close()


def test_rate_the_bus_cannot_carry_is_a_config_error():
    with pytest.raises(ConfigError, match="% of a 500000 bit/s"):
        open_hal("can:virtual:htv-test-load", rate_hz=1000.0)   # 102 % with the encoder frame
    with open_hal("can:virtual:htv-test-load", rate_hz=1000.0, bitrate=1_000_000) as hal:
        assert hal.bus_load == pytest.approx(0.51)
    for bad in ({"rate_hz": 0.0}, {"bitrate": -1}, {"rate_hz": float("nan")}):
        with pytest.raises(ConfigError):
            open_hal("can:virtual:htv-test-load", **bad)
