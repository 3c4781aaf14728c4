"""The microcontroller's rules (htv_hw/mcu.py): watchdog, fallback phases, handover, status bits.

Driven sample by sample with the counts of an upright, still vehicle, so each rule is
seen on its own; the physics is in test_hw_fallback.py and test_hw_fallback_ride.py."""

import math

import pytest

from htv_hw.fallback import BridgeSense
from htv_hw.hal import PwmCommand, Sample, Status
from htv_hw.mcu import Microcontroller, Phase
from htv_hw.sim.vehicle import SimVehicle
from htv_hw.transport.messages import ArmRequest, Heartbeat

PARAMS = SimVehicle().fallback_params(stand_s=1.0, rest_s=0.1)
PERIOD = PARAMS.period_s
BUS_V = 25.0
WATCHDOG = 0.05


class Rig:
    """A Microcontroller fed upright samples every period, its wheels held still (the
    current is what the applied duty drives through a stalled armature); the host's
    messages by hand."""

    def __init__(self, fallback=PARAMS) -> None:
        self.mcu = Microcontroller(WATCHDOG, fallback, now=0.0)
        self.k = 0
        self.gyro = round(PARAMS.gyro_zero)
        self.tilt = round(PARAMS.tilt_zero)
        self.sense = BridgeSense(0.0, 0.0, BUS_V)

    @property
    def now(self) -> float:
        return self.k * PERIOD

    def send(self, msg) -> None:
        self.mcu.receive(msg, self.now)

    def step(self, n: int = 1, command: PwmCommand | None = None) -> list[int]:
        """``n`` sample periods (the host sending ``command`` each one); their status bits."""
        statuses = []
        for _ in range(n):
            self.k += 1
            sample = Sample(self.k * 5_000_000, self.k & 0xFFFF, self.gyro, self.tilt, 500, 800, 0)
            self.mcu.observe(sample, self.sense)
            self.mcu.tick(self.now)
            self._apply()
            if command is not None:
                self.send(command)
                self._apply()
            statuses.append(self.mcu.status())
        return statuses

    def _apply(self) -> None:
        cmd, enabled = self.mcu.drive()
        current = cmd.duty_left * BUS_V / PARAMS.resistance if enabled else 0.0
        self.sense = BridgeSense(current, current, BUS_V)


DRIVE = PwmCommand(1, 0.2, 0.2)


def armed_and_driven() -> Rig:
    rig = Rig()
    rig.step()
    rig.send(ArmRequest(0, True))
    rig.step(5, DRIVE)
    assert rig.mcu.phase == Phase.ARMED and rig.mcu.drive() == (DRIVE, True)
    return rig


def test_a_silent_host_sends_an_armed_vehicle_into_the_fallback():
    rig = armed_and_driven()
    statuses = rig.step(12)                     # 60 ms without a host message
    assert rig.mcu.phase == Phase.STOPPING
    assert statuses[-1] == Status.ARMED | Status.WATCHDOG_TRIPPED | Status.FALLBACK
    assert rig.mcu.watchdog_trips == 1
    cmd, enabled = rig.mcu.drive()
    assert enabled and not cmd.brake and abs(cmd.duty_left) < 0.05   # balancing, not cut


def test_without_a_law_the_trip_cuts_the_motors_until_a_command():
    rig = Rig(fallback=None)
    rig.send(ArmRequest(0, True))
    rig.step(3, DRIVE)
    statuses = rig.step(12)
    assert statuses[-1] == Status.WATCHDOG_TRIPPED
    assert rig.mcu.drive() == (PwmCommand(1, 0.0, 0.0, True), False)
    assert rig.step(1, DRIVE)[-1] == Status.ARMED
    assert rig.mcu.drive() == (DRIVE, True)


def test_commands_alone_do_not_take_the_motors_back():
    rig = armed_and_driven()
    rig.step(12)
    statuses = rig.step(20, DRIVE)
    assert rig.mcu.phase in (Phase.STOPPING, Phase.STANDING)
    assert statuses[-1] == Status.ARMED | Status.FALLBACK      # heard again, still its own law
    assert rig.mcu.drive()[0].duty_left != DRIVE.duty_left


def test_arm_then_command_hands_the_motors_back():
    rig = armed_and_driven()
    rig.step(12)
    rig.send(ArmRequest(1, True))
    rig.step(3)            # no COMMAND yet: the law keeps driving
    assert rig.mcu.phase == Phase.STOPPING or rig.mcu.phase == Phase.STANDING
    assert Status.FALLBACK & rig.mcu.status()
    rig.send(ArmRequest(2, True))
    assert rig.step(1, DRIVE)[-1] == Status.ARMED
    assert rig.mcu.phase == Phase.ARMED and rig.mcu.drive() == (DRIVE, True)


def test_a_new_trip_cancels_a_pending_handover():
    rig = armed_and_driven()
    rig.step(12)
    rig.send(ArmRequest(1, True))
    rig.step(12)                                   # silent again before any COMMAND
    rig.send(DRIVE)
    assert rig.mcu.phase != Phase.ARMED


def test_the_fallback_stands_then_cuts_with_brake_and_reports_done():
    rig = armed_and_driven()
    rig.step(12)
    rig.step(round(0.2 / PERIOD))                  # at rest: rest_s = 0.1 s
    assert rig.mcu.phase == Phase.STANDING
    statuses = rig.step(round(1.1 / PERIOD))       # stand_s = 1 s
    assert rig.mcu.phase == Phase.DONE
    assert statuses[-1] == Status.WATCHDOG_TRIPPED | Status.FALLBACK_DONE
    assert rig.mcu.drive() == (PwmCommand(1, 0.0, 0.0, True), False)
    rig.step(5, DRIVE)
    assert rig.mcu.drive() == (PwmCommand(1, 0.0, 0.0, True), False)   # still cut
    rig.send(ArmRequest(3, True))
    assert rig.step(1, DRIVE)[-1] == Status.ARMED                     # re-armed by the host


def test_disarm_during_the_fallback_cuts_once_at_rest():
    rig = armed_and_driven()
    rig.step(12)
    rig.send(ArmRequest(1, False))
    assert rig.mcu.phase == Phase.STOPPING                 # not cut at once
    rig.step(round(0.2 / PERIOD))
    assert rig.mcu.phase == Phase.DONE                     # at rest: no standing time


def test_heartbeats_keep_the_watchdog_quiet():
    rig = armed_and_driven()
    for _ in range(40):
        rig.step()
        rig.send(Heartbeat(0))
    assert rig.mcu.phase == Phase.ARMED and rig.mcu.watchdog_trips == 0


def test_a_fall_beyond_the_bound_cuts_in_that_very_sample():
    rig = armed_and_driven()
    rig.step(12)
    rig.gyro = round(PARAMS.gyro_zero + 1.5 / PARAMS.gyro_scale)   # falling forward at 1.5 rad/s
    for _ in range(200):
        rig.step()
        theta = rig.mcu.estimate.theta
        if theta > PARAMS.fall_pitch:
            break
        assert rig.mcu.phase == Phase.STOPPING
    assert theta > PARAMS.fall_pitch and theta - 1.5 * PERIOD <= PARAMS.fall_pitch
    assert rig.mcu.phase == Phase.DONE
    assert rig.mcu.drive() == (PwmCommand(1, 0.0, 0.0, True), False)
    assert rig.mcu.status() & Status.FALLBACK_DONE


def test_a_disarmed_vehicle_has_no_fallback():
    rig = Rig()
    statuses = rig.step(20)
    assert rig.mcu.phase == Phase.DISARMED and statuses[-1] == Status.WATCHDOG_TRIPPED


@pytest.mark.parametrize("degrees", [0.0, 5.0, -10.0])
def test_the_estimator_starts_at_the_tilt_angle(degrees):
    rig = Rig()
    rig.tilt = round(PARAMS.tilt_zero + math.sin(math.radians(degrees)) / PARAMS.tilt_scale)
    rig.step()
    assert rig.mcu.estimate.theta == pytest.approx(math.radians(degrees), abs=0.003)
