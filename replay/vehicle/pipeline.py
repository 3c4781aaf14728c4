"""The vehicle pipeline: one raw Sample in, one PwmCommand out — on the road and in replay.

DESIGN.md's data flow as one object: device adapters (counts → SI, flags) →
:class:`~htv_ctrl.controller.Measurements` → the controller cycle → the safety
supervisor (:mod:`htv_ctrl.supervisor`: which duties reach the motors, the brake, the
pitch setpoint and steering of the next cycle) → H-bridge adapter (dead-band, slew,
limits) → :class:`~htv_hw.hal.PwmCommand`.  The ride loop and the replay engine both
run exactly this, so a replay reproduces the ride bit for bit: all it reads arrives in
the Sample, in ``samples_missed`` (which the ride loop counts) or in the configuration
(controller config + devices).

Like the controller it is pure: :meth:`Pipeline.output` (Steps 1–4) and
:meth:`Pipeline.advance` (Step 5) take a :class:`PipelineState` and return new values.
"""

from __future__ import annotations

import math
from typing import NamedTuple

from htv_ctrl.config import ControllerConfig
from htv_ctrl.controller import Controller, ControllerState, CycleOutput, Measurements
from htv_ctrl.errors import DeviceFault
from htv_ctrl.supervisor import (
    Supervisor,
    SupervisorDecision,
    SupervisorInputs,
    SupervisorState,
)
from htv_hw.devices import (
    Battery,
    BridgeOutput,
    BridgeState,
    DeviceSet,
    Encoders,
    EncoderState,
    Gyro,
    HBridge,
    Pot,
    Reading,
    SensorFlag,
    Tilt,
)
from htv_hw.hal import PwmCommand, Sample

_NOT_CONVERTIBLE = Reading(math.nan, int(SensorFlag.OUT_OF_RANGE))
_OVERRANGE, _DISCONNECTED = int(SensorFlag.OUT_OF_RANGE | SensorFlag.SATURATED), int(SensorFlag.DISCONNECTED)
_IMPLAUSIBLE = int(SensorFlag.OUT_OF_RANGE)
_NO_WHEEL = Reading(math.nan, int(SensorFlag.NOT_MEASURED))


class SensorReadings(NamedTuple):
    """The converted channels of one sample, with their flags: the four analog ones and
    the two wheel encoders' relative spin [rad/s] (:mod:`htv_hw.devices.encoder`)."""

    gyro: Reading
    tilt: Reading
    pot: Reading
    battery: Reading
    wheel_left: Reading = _NO_WHEEL
    wheel_right: Reading = _NO_WHEEL


class PipelineState(NamedTuple):
    """The controller's state, the supervisor's, the H-bridges' (the slew limit's memory)
    and the wheel encoders' (the previous sample's counters)."""

    controller: ControllerState
    supervisor: SupervisorState
    bridge: BridgeState
    encoder: EncoderState = EncoderState()


class PipelineOutput(NamedTuple):
    """One cycle's products: the readings, the measurements (as the adapters flagged
    them), the controller's output, the supervisor's decision (mode, events) and next
    state, the shaped bridge output and the command that goes to the HAL."""

    readings: SensorReadings
    measurements: Measurements
    cycle: CycleOutput
    decision: SupervisorDecision
    supervisor_state: SupervisorState
    bridge: BridgeOutput
    bridge_state: BridgeState
    command: PwmCommand
    encoder_state: EncoderState = EncoderState()


def _read(sensor, counts: int) -> Reading:
    """A reading, or OUT_OF_RANGE for a code the converter cannot produce."""
    try:
        return sensor.read(counts)
    except DeviceFault:
        return _NOT_CONVERTIBLE


class Pipeline:
    """Devices + controller + H-bridges of one vehicle, built once."""

    def __init__(self, config: ControllerConfig, devices: DeviceSet = DeviceSet()) -> None:
        self.config = config
        self.devices = devices
        self.gyro = Gyro(devices.gyro, devices.adc)
        self.tilt = Tilt(devices.tilt, devices.adc)
        self.pot = Pot(devices.pot, devices.adc)
        self.battery = Battery(devices.battery, devices.adc)
        self.controller = Controller(config)
        self.supervisor = Supervisor.for_controller(config)
        self.bridge = HBridge(devices.hbridge, config.period_s)
        self.encoders = Encoders(devices.encoder, config.period_s)

    def readings(self, sample: Sample, wheels: tuple[Reading, Reading] = (_NO_WHEEL, _NO_WHEEL)) -> SensorReadings:
        """Convert the raw counts of ``sample`` (device adapters); the wheel encoders'
        readings, which need the previous sample's counters, are given (``wheels``)."""
        return SensorReadings(_read(self.gyro, sample.gyro), _read(self.tilt, sample.tilt),
                              _read(self.pot, sample.pot), _read(self.battery, sample.battery), *wheels)

    @staticmethod
    def measurements(r: SensorReadings) -> Measurements:
        """The controller's inputs: values and the adapters' plausibility as booleans."""
        gyro_flags = r.gyro.flags
        left, right = r.wheel_left, r.wheel_right
        return Measurements(r.tilt.value, r.gyro.value, r.pot.value, r.battery.value if r.battery.ok else math.nan,
                            r.tilt.flags == 0, gyro_flags == 0, r.pot.flags == 0,
                            bool(gyro_flags & _OVERRANGE) and not gyro_flags & _DISCONNECTED,
                            left.value if left.flags == 0 else math.nan, right.value if right.flags == 0 else math.nan,
                            not (left.flags | right.flags) & _IMPLAUSIBLE)

    def initial_state(self, first: Sample | None = None) -> PipelineState:
        """Before the first cycle; filters start at the first sample's values."""
        meas = self.measurements(self.readings(first)) if first is not None else None
        return PipelineState(self.controller.initial_state(meas), self.supervisor.initial_state(), BridgeState())

    def output(self, state: PipelineState, sample: Sample, samples_missed: int = 0, late_periods: int = 0,
               stop_request: int = 0) -> PipelineOutput:
        """Steps 1–4 for one sample: the command to write now.

        ``samples_missed`` is the number of sample periods that passed without a sample
        before this one, which the ride loop counts from the sequence numbers (so a
        replay counts the same); from ``supervisor.stream_lost_periods`` on, the
        supervisor's STREAM_LOST gives zero duty with brake in this same call.  While no
        sample arrives at all the loop itself holds the motors at zero with brake
        (:meth:`replay.vehicle.ride.RideLoop._await_sample`).  ``late_periods`` and
        ``stop_request`` are the loop's other inputs (:class:`~htv_ctrl.supervisor.SupervisorInputs`);
        the sample's status bits reach the supervisor as ``device_status``; the wheel
        encoders' counters are differenced against the previous sample's (``state.encoder``)."""
        encoder_state, wheel_left, wheel_right = self.encoders.step(state.encoder, sample.wheel_left,
                                                                    sample.wheel_right, samples_missed)
        readings = self.readings(sample, (wheel_left, wheel_right))
        meas = self.measurements(readings)
        sup = state.supervisor
        cycle = self.controller.output(state.controller, self.supervisor.trusted(sup, meas), sup.theta_ref, sup.steer,
                                       samples_missed)
        sup_state, decision = self.supervisor.step(sup, SupervisorInputs(meas, cycle, samples_missed, late_periods,
                                                                         stop_request, sample.status))
        bridge_state, bridge = self.bridge.step(state.bridge, decision.duty_left, decision.duty_right, decision.brake)
        return PipelineOutput(readings, meas, cycle, decision, sup_state, bridge, bridge_state,
                              bridge.command(sample.seq), encoder_state)

    def advance(self, state: PipelineState, out: PipelineOutput) -> PipelineState:
        """Step 5 (adaptation, only while the supervisor let the controller drive) and the
        carried states."""
        return PipelineState(self.controller.advance(state.controller, out.cycle, out.decision.engaged),
                             out.supervisor_state, out.bridge_state, out.encoder_state)
