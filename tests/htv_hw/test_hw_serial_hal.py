"""SerialHal against the device emulator over a real pty, and over loop://."""

from __future__ import annotations

import threading

import pytest

from htv_ctrl.errors import ConfigError, TransportError
from htv_hw.emulator import McuEmulator
from htv_hw.hal import PwmCommand, Sample, Status, open_hal
from htv_hw.transport.framing import DOWNLINK, StreamDecoder, encode_sample
from htv_hw.transport.messages import ArmRequest, Heartbeat
from htv_hw.transport.pty import PtyDeviceLink, open_pty
from htv_hw.transport.serial_hal import SerialHal, open_serial

READ_TIMEOUT_S = 2.0  # generous: the emulator thread shares 2 cores with the test
IDLE = PwmCommand(0, 0.0, 0.0, False)  # what the emulator applies before any command


class CountingVehicle:
    """A deterministic stand-in vehicle: sample n carries counts made from n."""

    rate_hz = 500.0

    def __init__(self) -> None:
        self.sent = 0
        self.applied: list[tuple[PwmCommand, bool]] = []

    @staticmethod
    def expected(n: int) -> Sample:
        return Sample(n * 2_000_000, n & 0xFFFF, 1000 + n, 2000 + 2 * n, 3000 + 3 * n,
                      -1 if n % 2 else 4000 + n, 0)

    def next_sample(self) -> Sample:
        sample = self.expected(self.sent)
        self.sent += 1
        return sample

    def apply(self, cmd: PwmCommand, armed: bool) -> None:
        self.applied.append((cmd, armed))


class EmulatedDevice:
    """McuEmulator + PtyDeviceLink + CountingVehicle, served in a thread."""

    def __init__(self, watchdog_s: float, lockstep: bool = True) -> None:
        master_fd, self.path = open_pty()
        self.link = PtyDeviceLink(master_fd)
        self.vehicle = CountingVehicle()
        self.emulator = McuEmulator(self.vehicle, self.link, watchdog_s=watchdog_s,
                                    lockstep=lockstep)
        self._thread: threading.Thread | None = None

    def serve(self, max_samples: int) -> None:
        self._thread = threading.Thread(target=self.emulator.serve, args=(max_samples,),
                                        daemon=True)
        self._thread.start()

    def join(self) -> None:
        self._thread.join(timeout=10.0)
        assert not self._thread.is_alive()


def without_status(sample: Sample) -> Sample:
    return Sample(sample.t_ns, sample.seq, sample.gyro, sample.tilt, sample.pot,
                  sample.battery, 0)


def test_samples_arrive_in_order_and_commands_reach_the_device():
    device = EmulatedDevice(watchdog_s=0.5)
    n = 60
    with open_hal(f"serial:{device.path}", rate_hz=CountingVehicle.rate_hz) as hal:
        assert isinstance(hal, SerialHal)
        device.serve(n)
        hal.arm()
        sent = [PwmCommand(k, (k + 1) / 100, -(k + 1) / 200, k % 7 == 0) for k in range(n)]
        received = []
        for cmd in sent:
            received.append(hal.read(READ_TIMEOUT_S))
            hal.write(cmd)
        device.join()
        assert [without_status(s) for s in received] == [CountingVehicle.expected(k)
                                                          for k in range(n)]
        # The ARM frame precedes command 0, so every sample after the first is armed.
        assert {s.status for s in received[1:]} == {Status.ARMED}
        assert (hal.stats.frames_ok, hal.stats.frames_bad, hal.stats.frames_lost) == (n, 0, 0)
    applied_armed = [cmd for cmd, armed in device.vehicle.applied if armed]
    assert list(dict.fromkeys(c for c in applied_armed if c != IDLE)) == sent  # all, in order
    assert device.link.stats.frames_ok == n + 1  # the ARM frame and the commands
    assert device.emulator.watchdog_trips == 0
    device.link.close()


def test_watchdog_trips_when_commands_stop_and_clears_when_they_resume():
    device = EmulatedDevice(watchdog_s=0.15)
    driving, silent, resumed = 10, 5, 10
    with open_hal(f"serial:{device.path}", rate_hz=CountingVehicle.rate_hz) as hal:
        device.serve(driving + silent + resumed)
        hal.arm()
        statuses = []
        for k in range(driving + silent + resumed):
            statuses.append(hal.read(READ_TIMEOUT_S).status)
            if not driving <= k < driving + silent:
                hal.write(PwmCommand(k, 0.3, 0.3))
        device.join()
    device.link.close()
    tripped = Status.WATCHDOG_TRIPPED
    assert all(s == Status.ARMED for s in statuses[1:driving])
    # One lockstep wait without a command exceeds the watchdog time.
    assert all(s == tripped for s in statuses[driving + 2:driving + silent])
    assert all(s == Status.ARMED for s in statuses[driving + silent + 1:])
    assert device.emulator.watchdog_trips == 1
    # While tripped the bridges were driven with zero duty and brake, disarmed.
    forced = [(cmd, armed) for cmd, armed in device.vehicle.applied
              if cmd.duty_left == 0.0 and cmd.brake]
    assert forced and not any(armed for _, armed in forced)


def test_heartbeats_keep_the_watchdog_quiet_for_longer_than_its_time():
    device = EmulatedDevice(watchdog_s=0.25, lockstep=False)
    n = 250  # 0.5 s at 500 Hz, paced by the wall clock
    with open_hal(f"serial:{device.path}", rate_hz=CountingVehicle.rate_hz) as hal:
        device.serve(n)
        hal.arm()
        hal.write(PwmCommand(0, 0.2, 0.2))
        statuses = []
        for _ in range(n):
            statuses.append(hal.read(READ_TIMEOUT_S).status)
            hal.heartbeat()
        device.join()
    device.link.close()
    assert device.emulator.watchdog_trips == 0
    assert set(statuses[1:]) == {Status.ARMED}
    assert device.vehicle.applied[-1] == (PwmCommand(0, 0.2, 0.2), True)


def test_loop_url_round_trip():
    with open_hal("serial:loop://", rate_hz=100.0) as hal:
        samples = [CountingVehicle.expected(k) for k in range(5)]
        hal.port.write(b"".join(encode_sample(s) for s in samples))
        assert [hal.read(READ_TIMEOUT_S) for _ in samples] == samples
        hal.arm()
        hal.write(PwmCommand(3, 0.25, -1.0, True))
        hal.heartbeat()
        hal.disarm()
        looped = StreamDecoder(DOWNLINK).feed(hal.port.read(hal.port.in_waiting))
        assert looped == [ArmRequest(0, True), PwmCommand(3, 0.25, -1.0, True), Heartbeat(0),
                          PwmCommand(3, 0.0, 0.0, False), ArmRequest(1, False)]  # disarm continues the command counter
        with pytest.raises(TransportError, match=r"^no sample from serial:loop:// for 0.05 s$"):
            hal.read(0.05)


def test_disarmed_hal_sends_zero_duty():
    with open_hal("serial:loop://") as hal:
        hal.write(PwmCommand(1, 0.5, 0.5))
        assert StreamDecoder(DOWNLINK).feed(hal.port.read(hal.port.in_waiting)) == \
            [PwmCommand(1, 0.0, 0.0)]


def test_read_times_out_with_one_line_naming_the_port():
    device = EmulatedDevice(watchdog_s=0.05)  # never served: the device stays silent
    with open_hal(f"serial:{device.path}") as hal:
        with pytest.raises(TransportError) as info:
            hal.read(0.05)
    assert str(info.value) == f"no sample from serial:{device.path} for 0.05 s"
    device.link.close()


def test_pty_disappearing_raises_transport_error_not_a_hang():
    device = EmulatedDevice(watchdog_s=0.05)
    hal = open_hal(f"serial:{device.path}", rate_hz=CountingVehicle.rate_hz)
    device.link.send_sample(CountingVehicle.expected(0))
    long_s = 60.0  # were read to wait it out, it would say "no sample ... for 60 s"
    assert hal.read(long_s) == CountingVehicle.expected(0)
    device.link.close()
    with pytest.raises(TransportError, match=f"^serial port {device.path} lost: "):
        hal.read(long_s)
    with pytest.raises(TransportError, match=f"^serial port {device.path} lost: "):
        hal.write(PwmCommand(1, 0.0, 0.0))
    hal.close()  # safe-stops without raising although the port is gone


def test_missing_device_path(tmp_path):
    missing = tmp_path / "ttyUSB9"
    with pytest.raises(TransportError) as info:
        open_hal(f"serial:{missing}")
    assert str(info.value) == f"cannot open serial port {missing}: No such file or directory"


@pytest.mark.parametrize("spec, options, words", [
    ("serial:", {}, "needs a port"),
    ("serial:loop://", {"rate_hz": 0}, "rate_hz=0"),
    ("serial:loop://", {"rate_hz": float("inf")}, "rate_hz=inf"),
    ("serial:loop://", {"baudrate": 9600.5}, "baudrate=9600.5"),
    ("serial:loop://", {"bitrate": 9600}, "unknown option bitrate"),
])
def test_bad_options_are_config_errors(spec, options, words):
    with pytest.raises(ConfigError, match=words):
        open_hal(spec, **options)


def test_bad_url_is_a_transport_error():
    with pytest.raises(TransportError, match=r"^cannot open serial port nosuch://x: "):
        open_serial("nosuch://x")


def test_the_encoder_counters_cross_the_serial_link_and_a_device_without_them_still_reads():
    with open_hal("serial:loop://", rate_hz=100.0) as hal:
        samples = [CountingVehicle.expected(k) for k in range(6)]
        samples[1::2] = [s._replace(wheel_left=(65530 + 5 * k) % 65536, wheel_right=7 * k)
                         for k, s in enumerate(samples[1::2])]
        hal.port.write(b"".join(encode_sample(s) for s in samples))
        assert [hal.read(READ_TIMEOUT_S) for _ in samples] == samples
        assert (hal.stats.frames_ok, hal.stats.frames_bad, hal.stats.frames_lost) == (6, 0, 0)
