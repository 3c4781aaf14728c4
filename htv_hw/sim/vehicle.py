"""The simulated vehicle: plant + drive + sensors + faults + scenario, sample by sample.

:class:`SimVehicle` implements :class:`htv_hw.emulator.Vehicle`.  Each
:meth:`~SimVehicle.next_sample` advances the plant by one sample period T in
``plant_rate_hz / rate_hz`` fixed RK4 steps (the scenario's inputs held over each step
at their mid-step values), then reads the sensors at t = k·T and returns sample k
(k = 1, 2, …; ``seq`` = k mod 65536; status 0 — the emulator and the HAL add their
bits).  The wheel encoders count each wheel's angle relative to the chassis: the wheel's
spin integrated over the substeps (trapezoidal) minus the chassis pitch's change since
the start, as counters (:meth:`~htv_hw.devices.encoder.EncoderParams.counts`).  :meth:`~SimVehicle.apply` sets the H-bridges until the next call.

Randomness: one :class:`numpy.random.SeedSequence` from ``seed`` spawns three
Generators — sensor noise, faults, terrain bumps — so the same seed gives the same
samples bit for bit, and adding a fault leaves the noise unchanged.

Truth: :attr:`SimVehicle.on_sample`, when set, is called with a :class:`SampleTruth`
at the end of every :meth:`~SimVehicle.next_sample` — every simulated sample, also
those a frame fault makes the transport drop — for ride logs (``/htv/truth``) and
``htv sweep``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from collections.abc import Callable, Iterable
from typing import NamedTuple

import numpy as np

from htv_ctrl.errors import ConfigError, DeviceFault
from htv_ctrl.model import Chassis, Rider, rider_preset
from htv_hw.devices import DeviceSet
from htv_hw.fallback import BridgeSense, FallbackParams, params_for
from htv_hw.hal import PwmCommand, Sample
from htv_hw.sim.drive import LEFT, RIGHT, Drive, MotorParams, PackParams
from htv_hw.sim.faults import PUSH_DEFAULT_S, FaultSet, FaultSpec, parse_faults
from htv_hw.sim.plant import (SPEED, SPIN_LEFT, SPIN_RIGHT, X_HEADING, X_POS, Y_HEADING, YAW, YAW_RATE, Plant,
                              PlantParams)
from htv_hw.sim.scenario import Profile, Scenario, pulses, scenario_preset
from htv_hw.sim.sensors import SensorModel, SensorSuite, indicated_sine
from htv_hw.sim.terrain import BumpTrain

#: default plant rate [Hz]: RK4 at 400 Hz keeps the energy error of a free fall-and-
#: swing below 1e-8 (docs/simulator.md) and runs well above 50× real time
PLANT_RATE_HZ = 400.0


@dataclass(frozen=True, slots=True)
class TrueState:
    """The simulated vehicle's true state at one sample (for tests and ride summaries).

    ``t`` [s]; chassis ``pitch`` θ [rad], ``pitch_rate`` θ̇ [rad/s]; ``x`` [m],
    ``speed`` v [m/s]; ``yaw`` δ [rad], ``yaw_rate`` δ̇ [rad/s]; heading-frame position
    ``X``, ``Y`` [m]; ``lean`` λ [rad]; ``yaw_ref`` δ_ref [rad]; motor currents
    ``current_left``/``current_right`` [A]; ``battery_voltage`` terminal [V];
    ``state_of_charge`` [1]; ``slipping`` (either wheel); ``fallen``."""

    t: float
    pitch: float
    pitch_rate: float
    x: float
    speed: float
    yaw: float
    yaw_rate: float
    X: float
    Y: float
    lean: float
    yaw_ref: float
    current_left: float
    current_right: float
    battery_voltage: float
    state_of_charge: float
    slipping: bool
    fallen: bool


class SampleTruth(NamedTuple):
    """What the simulated vehicle really did at one sample (``htv sweep``'s measure).

    ``t_ns`` the sample's timestamp [ns]; ``t`` the physics' time [s] (it waits while the
    vehicle stands on its stand); chassis ``pitch`` θ [rad], ``pitch_rate`` θ̇ [rad/s];
    forward ``speed`` v [m/s]; ``yaw_error`` δ − δ_ref [rad] and ``yaw_rate`` δ̇ [rad/s];
    ``fallen`` the footplate is on the ground (|θ| reached the plant's
    ``ground_contact_angle``); ``slipping`` either wheel; ``bridge`` what the H-bridges
    did over the sample period that ended here (:class:`~htv_hw.sim.drive.BridgeMode`:
    0 drive, 1 brake, 2 coast) with ``duty_left``, ``duty_right`` [1] (0 unless
    driving); motor currents ``current_left``, ``current_right`` [A] at the sample."""

    t_ns: int
    t: float
    pitch: float
    pitch_rate: float
    speed: float
    yaw_error: float
    yaw_rate: float
    fallen: bool
    slipping: bool
    bridge: int
    duty_left: float
    duty_right: float
    current_left: float
    current_right: float


def sample_period_ns(rate_hz: float) -> int:
    """The sample period [ns] for ``rate_hz`` [Hz]; it must be a whole number of µs."""
    if not (math.isfinite(rate_hz) and rate_hz > 0):
        raise ConfigError(f"sample rate must be > 0 Hz, got {rate_hz}")
    period_us = 1e6 / rate_hz
    if abs(period_us - round(period_us)) > 1e-6 * period_us:
        raise ConfigError(f"sample rate {rate_hz:g} Hz has a period of {period_us:g} µs: "
                          "it must be a whole number of microseconds")
    return int(round(period_us)) * 1000


class SimVehicle:
    """The simulated vehicle with ``rider`` (preset name or :class:`Rider`) riding
    ``scenario`` (name or :class:`Scenario`), noise seeded by ``seed``.

    ``rate_hz`` sample rate [Hz]; ``plant_rate_hz`` integration rate [Hz], a whole
    multiple of ``rate_hz`` (None: the smallest at or above :data:`PLANT_RATE_HZ`);
    ``faults`` added to the scenario's (string form or specs); ``devices`` the true
    sensors' parameters; ``sensor_model``, ``motor``, ``pack``, ``chassis`` as in their
    modules; ``plant_params`` replaces the plant built from rider and chassis;
    ``initial_pitch`` [rad] overrides the scenario's; ``stand_until_armed`` (or the
    scenario's ``held_until_armed``): see :meth:`next_sample`.
    """

    def __init__(self, rider: str | Rider = "85", scenario: str | Scenario = "stand", seed: int = 0,
                 rate_hz: float = 200.0, plant_rate_hz: float | None = None,
                 faults: str | Iterable[str | FaultSpec] = (), devices: DeviceSet = DeviceSet(),
                 sensor_model: SensorModel = SensorModel(), motor: MotorParams = MotorParams(),
                 pack: PackParams = PackParams(), chassis: Chassis = Chassis(),
                 plant_params: PlantParams | None = None, initial_pitch: float | None = None,
                 stand_until_armed: bool = False) -> None:
        self.rider = rider_preset(rider) if isinstance(rider, str) else rider
        self.scenario = scenario_preset(scenario) if isinstance(scenario, str) else scenario
        self.seed = int(seed)
        self.period_ns = sample_period_ns(rate_hz)
        self.rate_hz = float(rate_hz)
        if plant_rate_hz is None:
            substeps = max(1, math.ceil(PLANT_RATE_HZ / self.rate_hz - 1e-9))
        else:
            ratio = plant_rate_hz / self.rate_hz
            substeps = int(round(ratio))
            if substeps < 1 or abs(ratio - substeps) > 1e-9:
                raise ConfigError(f"plant rate {plant_rate_hz:g} Hz must be a whole multiple of the "
                                  f"sample rate {self.rate_hz:g} Hz")
        self.substeps = substeps
        self.plant_rate_hz = self.rate_hz * substeps
        self._h = 1.0 / self.plant_rate_hz
        self._period_s = self.period_ns * 1e-9

        noise_rng, fault_rng, terrain_rng = (np.random.default_rng(s)
                                             for s in np.random.SeedSequence(self.seed).spawn(3))
        params = plant_params if plant_params is not None else PlantParams.for_rider(self.rider, chassis)
        self.drive = Drive(motor, pack)
        self.plant = Plant(params, self.scenario.terrain, self.drive)
        self.sensors = SensorSuite(devices, sensor_model, self.rate_hz, noise_rng)
        self.faults = FaultSet(self.scenario.faults + parse_faults(faults), devices.adc, fault_rng,
                               tilt_code=self.sensors.tilt_code)
        pushes = sorted(spec.span(PUSH_DEFAULT_S) + (spec.magnitude,) for spec in self.faults.pushes)
        self._fault_push: Profile | None = (pulses(*((start, end - start, force) for start, end, force in pushes))
                                            if pushes else None)
        #: called with a :class:`SampleTruth` after every sample (module docstring); None: not
        self.on_sample: Callable[[SampleTruth], None] | None = None
        bumps = self.scenario.terrain.bumps
        self._bumps = BumpTrain(bumps, terrain_rng) if bumps is not None else None
        self._tilt_height = sensor_model.tilt_height
        self._g = params.vehicle.g
        self._k = 0
        self._held = 0
        self._on_stand = bool(stand_until_armed or self.scenario.held_until_armed)
        self._brake = False
        self._encoder = devices.encoder
        self._wheel_angle = [0.0, 0.0]   # each wheel's spin integrated [rad]

        pitch = self.scenario.initial_pitch if initial_pitch is None else initial_pitch
        lean = self.scenario.lean.at(0.0)[0]
        self.plant.reset(pitch=pitch, lean=lean)
        self._pitch0 = self.plant.pitch
        self._hold_inputs(0.0)
        self.plant.derivative(self.plant.y)
        self.sensors.settle(0.0, self._indicated_sine(0.0))

    # -- the Vehicle protocol ---------------------------------------------------------
    def apply(self, cmd: PwmCommand, armed: bool) -> None:
        """Set the bridges from ``cmd`` until the next call: its duties [1] when
        ``armed``, coast when not; ``cmd.brake`` brakes either way.  A duty that is not
        finite or outside [−1, 1] raises :class:`~htv_ctrl.errors.DeviceFault`."""
        for name, duty in (("duty_left", cmd.duty_left), ("duty_right", cmd.duty_right)):
            if not (math.isfinite(duty) and -1.0 <= duty <= 1.0):
                raise DeviceFault(f"sim vehicle: {name} {duty!r} outside [-1, 1]")
        self._brake = bool(cmd.brake)
        self._on_stand = self._on_stand and not (armed and not cmd.brake and (cmd.duty_left or cmd.duty_right))
        self.drive.command(cmd.duty_left, cmd.duty_right, cmd.brake, armed)

    def next_sample(self) -> Sample:
        """Advance the physics by one sample period and return the ADC frame.

        With ``stand_until_armed`` the vehicle stands on its stand until the motors first
        drive (armed, no brake, a duty: a host's supervisor brakes until it engages), as a
        rider lets go only when the motors engage: its samples keep coming, but the physics and
        the scenario's clock wait, and the tilt sensor, held still, reads gravity alone
        (sin θ)."""
        k = self._k + 1
        self._k = k
        if self._on_stand:
            self._held += 1
        k_phys = k - self._held
        t0 = (k_phys - 1) * self._period_s
        h = self._h
        left, right = self.faults.motor_factors(t0)
        self.drive.set_motor_factor(LEFT, left)
        self.drive.set_motor_factor(RIGHT, right)
        plant, drive = self.plant, self.drive
        angle = self._wheel_angle
        for i in range(0 if self._on_stand else self.substeps):
            self._hold_inputs(t0 + (i + 0.5) * h)
            spin_left, spin_right = plant.y[SPIN_LEFT], plant.y[SPIN_RIGHT]
            plant.step(h)
            drive.draw(h)
            angle[0] += 0.5 * h * (spin_left + plant.y[SPIN_LEFT])
            angle[1] += 0.5 * h * (spin_right + plant.y[SPIN_RIGHT])
        t = k_phys * self._period_s
        self._hold_inputs(t)
        if plant.fallen:
            drive.wheel_torques(0.0, 0.0)
        else:
            plant.derivative(plant.y)
        yaw_error = plant.y[YAW] - self.scenario.heading.at(t)[0]
        codes = self.sensors.measure(plant.pitch_rate, self._indicated_sine(t), yaw_error, drive.battery_voltage,
                                     self.faults.gyro_bias(t))
        gyro, tilt, pot, battery = self.faults.apply(t, codes)
        pitched = plant.pitch - self._pitch0
        wheel_left, wheel_right = self.faults.encoders(t, self._encoder.counts(angle[0] - pitched),
                                                       self._encoder.counts(angle[1] - pitched))
        if self.on_sample is not None:
            self.on_sample(self._truth(k * self.period_ns, t, yaw_error))
        return Sample(k * self.period_ns, k & 0xFFFF, gyro, tilt, pot, battery, 0, wheel_left, wheel_right)

    # -- inside -----------------------------------------------------------------------
    def _hold_inputs(self, t: float) -> None:
        lean, lean_rate, _ = self.scenario.lean.at(t)
        bump_force, bump_torque = self._bumps.impulse(t) if self._bumps is not None else (0.0, 0.0)
        push = self.scenario.push.at(t)[0]
        if self._fault_push is not None:
            push += self._fault_push.at(t)[0]
        self.plant.set_inputs(lean, lean_rate, push, bump_force, bump_torque)

    def _indicated_sine(self, t: float) -> float:
        """The tilt sensor's reading at ``t`` from the plant's last evaluation (held on
        its stand: still, sin θ)."""
        plant = self.plant
        if self._on_stand:
            return math.sin(plant.pitch)
        v_dot, body_acc, _ = plant.accel
        pitch_acc = 0.0 if plant.fallen else body_acc - self.scenario.lean.at(t)[2]
        return indicated_sine(plant.pitch, pitch_acc, v_dot, plant.y[YAW_RATE],
                              self._tilt_height, self._g)

    def _truth(self, t_ns: int, t: float, yaw_error: float) -> SampleTruth:
        plant, drive = self.plant, self.drive
        duty_left, duty_right = drive.duties
        return SampleTruth(t_ns, t, plant.pitch, plant.pitch_rate, plant.y[SPEED], yaw_error, plant.y[YAW_RATE],
                           plant.fallen, plant.slipping, drive.mode, duty_left, duty_right,
                           drive.current_left, drive.current_right)

    # -- observation ------------------------------------------------------------------
    @property
    def device_ns(self) -> int:
        """The microcontroller's clock at the newest sample [ns] (its ``t_ns``)."""
        return self._k * self.period_ns

    @property
    def t(self) -> float:
        """Simulated time of the last sample [s] (the physics' clock: it waits while the
        vehicle stands on its stand)."""
        return (self._k - self._held) * self._period_s

    @property
    def frame_fault(self) -> str | None:
        """None, ``"drop"`` or ``"corrupt"``: what the transport must do with the sample
        just returned."""
        return self.faults.frame_fault

    @property
    def host_silent(self) -> bool:
        """True while a ``host:silent`` fault keeps the host's messages from the
        microcontroller (at the time of the last sample)."""
        return self.faults.host_silent(self.t)

    def bridge_sense(self) -> BridgeSense:
        """What the H-bridge driver measures at the last sample: the armature currents
        [A] and the bus voltage [V] (the pack's terminal voltage), without noise."""
        drive = self.drive
        return BridgeSense(drive.current_left, drive.current_right, drive.battery_voltage)

    def fallback_params(self, **law) -> FallbackParams:
        """The microcontroller's fallback numbers for this vehicle: its sensors' true
        calibration, the nominal motor (a weakened motor is a fault the firmware does not
        know of), the wheel radius; ``law`` overrides the law's defaults."""
        motor = self.drive.motor
        k_e = motor.motor_constant * motor.gear_ratio
        return params_for(self.sensors.devices, self._period_s, self._tilt_height, back_emf=k_e,
                          torque_constant=k_e * motor.gear_efficiency, resistance=motor.armature_resistance,
                          current_limit=motor.current_limit, wheel_radius=self.plant.params.vehicle.R, **law)

    @property
    def braking(self) -> bool:
        """True while the last command asked for brake."""
        return self._brake

    def state(self) -> TrueState:
        """The true state at the last sample."""
        plant, drive, y = self.plant, self.drive, self.plant.y
        t = self.t
        return TrueState(
            t=t, pitch=plant.pitch, pitch_rate=plant.pitch_rate, x=y[X_POS], speed=y[SPEED],
            yaw=y[YAW], yaw_rate=y[YAW_RATE], X=y[X_HEADING], Y=y[Y_HEADING],
            lean=self.scenario.lean.at(t)[0], yaw_ref=self.scenario.heading.at(t)[0],
            current_left=drive.current_left, current_right=drive.current_right,
            battery_voltage=drive.battery_voltage, state_of_charge=drive.state_of_charge,
            slipping=plant.slipping, fallen=plant.fallen)
