"""The safety supervisor: arming, falls, lost streams, sensor and battery faults, speed limits.

Like the controller it is pure and deterministic: :class:`Supervisor` is built once
from a :class:`~htv_ctrl.config.SupervisorConfig` and the loop rate, and
:meth:`Supervisor.step` maps (state, inputs) to (state, decision) with no clock and no
randomness, so a replay reproduces every decision.  docs/supervisor.md is the full
description; in short, the modes:

* ``DISARMED`` — motors off (zero duty, brake).  Upright (|θ̂| < arm_pitch), still
  (|ω̂| < arm_rate), every sensor healthy and the battery above its shutdown level →
  ``ARMING``.  ``ARMING`` held for arm_s → ``RUNNING``; broken earlier → ``DISARMED``.
* ``RUNNING`` — balancing, speed limited to speed_max by pushback.  Low battery or a
  failed handlebar pot → ``LIMITED`` (limited_speed_max; without the pot no steering,
  yaw held).
* One pitch sensor lost — the adapter flags it for sensor_fault_s, the gyro's reading
  stays exactly the same for gyro_stuck_s while riding (frozen), or gyro and tilt
  disagree (the Kalman NIS above nis_threshold for nis_s, counted while |ω̂| <
  nis_rate_max: the gyro is distrusted) →
  ``DEGRADED``: balancing on the other sensor, speed limited to degraded_speed_max, a
  warning; after warning_s → ``SAFETY_SHUTDOWN``: the speed limit ramps to zero, and
  once stopped and upright for stop_hold_s → ``DISARMED``.  (Every lower speed limit
  is reached by a ramp at shutdown_decel from the speed at the mode's entry.)  A
  battery below battery_shutdown_v goes to ``SAFETY_SHUTDOWN`` directly.
* ``FALLEN`` (|θ̂| > fall_pitch), ``STREAM_LOST`` (samples_missed ≥
  stream_lost_periods) and ``FAULT`` (no finite pitch estimate or controller output):
  motors off in the same cycle, latched until re-armed through ``ARMING``.

Pushback: the speed v̂ comes from the wheel encoders where the vehicle has them
(``speed_source = "encoders"``): each wheel's spin relative to the chassis plus the
chassis pitch rate is its spin over ground, v̂ = R·((ω_rel,L + ω_rel,R)/2 + ω̂P).
Without encoders (or on an ENCODER fault: a counter frozen while the commands say the
wheels turn, or an implausible jump) it is estimated from the controller's wheel speed
commands of (34)/(35): v̂ = R·(ω_L + ω_R)/2 — which the wheels do not track while the
drive holds torque (the duty's speed term carries it: on a 5° slope the commands read
about 1 m/s high, so a stop on them ends rolling back).  The
speed beyond the current limit drives a pitch setpoint θ_ref (PI, rate-limited,
bounded) that tilts the platform back; the controller regulates θ − θ_ref.  Against
an open-loop lean (the simulated rider does not lean back) the integral finds the
setpoint that holds the speed at the limit — at zero in a shutdown.

Sensor faults, the gyro's distrust and the battery's levels latch for the life of the
supervisor (a new ride starts a new one).  Every mode transition, and every fault
found, is a :class:`SupervisorEvent` in the decision.

What reaches the H-bridges: the controller's duties in the engaged modes (finite, or
the mode is ``FAULT``), zero with brake in every other mode — the brake path of the
H-bridge adapter (:mod:`htv_hw.devices.hbridge`) applies at once, while every engaged
duty passes the adapter's PWM slew limit (``devices.hbridge.slew_per_s``), the rate
limit of this design.
"""

from __future__ import annotations

import enum
import math
from typing import NamedTuple

from htv_ctrl.config import ControllerConfig, SupervisorConfig
from htv_ctrl.controller import CycleOutput, Measurements
from htv_ctrl.device_status import Status


class Mode(enum.IntEnum):
    """The supervisor's modes (module docstring)."""

    DISARMED = 0
    ARMING = 1
    RUNNING = 2
    LIMITED = 3
    DEGRADED = 4
    SAFETY_SHUTDOWN = 5
    FALLEN = 6
    STREAM_LOST = 7
    FAULT = 8
    DEVICE_FALLBACK = 9


#: modes in which the controller's duties reach the motors
ENGAGED = frozenset((Mode.RUNNING, Mode.LIMITED, Mode.DEGRADED, Mode.SAFETY_SHUTDOWN))


class Level(enum.IntEnum):
    """Event severity, numbered as Foxglove's ``foxglove.Log`` levels."""

    DEBUG = 1
    INFO = 2
    WARNING = 3
    ERROR = 4
    FATAL = 5


class Fault(enum.IntFlag):
    """Latched faults (bits of :attr:`SupervisorState.faults`)."""

    TILT = 0x01            # tilt sensor flagged for sensor_fault_s
    GYRO = 0x02            # gyro flagged for sensor_fault_s, or frozen for gyro_stuck_s
    POT = 0x04             # handlebar pot flagged for sensor_fault_s
    DISAGREEMENT = 0x08    # NIS above the threshold for nis_s: gyro distrusted
    BATTERY_LOW = 0x10     # filtered battery voltage below battery_low_v
    BATTERY_EMPTY = 0x20   # filtered battery voltage below battery_shutdown_v
    SHUTDOWN_OVERDUE = 0x40  # not stopped shutdown_s after the fault
    BATTERY_SENSOR = 0x80  # the battery reading was valid and is lost: low battery cannot be seen
    BROWNOUT = 0x100       # the microcontroller reported a supply brownout
    GYRO_SPIKES = 0x200    # the estimator held gyro spikes at gyro_outliers_per_s: riding on, speed limited
    TILT_OUTLIERS = 0x400  # the estimator refused tilt samples for sensor_fault_s in a row: riding on, limited
    DRIVE = 0x800          # the yaw error stayed beyond steer_error_max (a weak motor, a slipping wheel): logged,
                           # riding on — a speed limit or a stop asks the weak drive for more and drops the rider
    ENCODER = 0x1000       # a wheel encoder frozen or jumping: the speed comes from the commands again, riding on


# plain ints and module-level members: IntFlag arithmetic and Enum attribute lookups cost
# around a microsecond each, and step() runs once per control cycle
_TILT, _GYRO, _POT, _DISAGREEMENT = int(Fault.TILT), int(Fault.GYRO), int(Fault.POT), int(Fault.DISAGREEMENT)
_BATTERY_LOW, _BATTERY_EMPTY, _OVERDUE = int(Fault.BATTERY_LOW), int(Fault.BATTERY_EMPTY), int(Fault.SHUTDOWN_OVERDUE)
_BATTERY_SENSOR, _BROWNOUT, _GYRO_SPIKES = int(Fault.BATTERY_SENSOR), int(Fault.BROWNOUT), int(Fault.GYRO_SPIKES)
_TILT_OUTLIERS, _DRIVE, _ENCODER = int(Fault.TILT_OUTLIERS), int(Fault.DRIVE), int(Fault.ENCODER)
_PITCH_SENSOR = _TILT | _GYRO | _DISAGREEMENT
_NO_ARMING = _TILT | _GYRO | _POT | _DISAGREEMENT | _BATTERY_EMPTY | _BROWNOUT
_LIMITING = _BATTERY_LOW | _POT | _BATTERY_SENSOR | _GYRO_SPIKES | _TILT_OUTLIERS   # faults that limit the speed
_DISARMED, _ARMING, _RUNNING, _LIMITED = Mode.DISARMED, Mode.ARMING, Mode.RUNNING, Mode.LIMITED
_DEGRADED, _SHUTDOWN, _FALLEN, _STREAM_LOST, _FAULT = (Mode.DEGRADED, Mode.SAFETY_SHUTDOWN, Mode.FALLEN,
                                                      Mode.STREAM_LOST, Mode.FAULT)
_FALLBACK = Mode.DEVICE_FALLBACK
_IS_ENGAGED = tuple(m in ENGAGED for m in Mode)      # indexed by mode
_NO_EVENTS: tuple = ()


class SupervisorEvent(NamedTuple):
    """Something the rider or the log must know: ``level`` (:class:`Level`), ``name``
    (a fixed identifier, e.g. ``"fallen"``), ``message`` (one line for a person)."""

    level: int
    name: str
    message: str


class StopRequest(enum.IntEnum):
    """Why the host asks the ride to end (an input the ride loop gives every cycle and
    the log records, so a replay decides the same)."""

    NONE = 0
    RIDE_END = 1       # the requested ride time is over (--duration)
    OPERATOR = 2       # Ctrl-C or SIGTERM


class SupervisorInputs(NamedTuple):
    """One cycle's inputs: the adapters' ``measurements`` (flags, battery), the
    controller's ``cycle`` output, ``samples_missed`` (the sample periods that passed
    without a sample before this one), ``late_periods`` (how many sample periods later
    than its microcontroller timestamp this sample reached the host: a stalled stream's
    burst), ``stop_request`` (:class:`StopRequest`) — those three counted by the ride
    loop and logged — and ``device_status``, the sample's
    :class:`~htv_hw.hal.Status` bits from the microcontroller."""

    measurements: Measurements
    cycle: CycleOutput
    samples_missed: int = 0
    late_periods: int = 0
    stop_request: int = 0
    device_status: int = 0


class SupervisorState(NamedTuple):
    """What the supervisor carries: ``mode`` and the cycles spent in it
    (``mode_cycles``); consecutive flagged cycles per sensor, the last gyro reading
    [rad/s] and the riding cycles it has been repeated, consecutive cycles of NIS above
    threshold; latched ``faults`` (:class:`Fault`); the filtered battery
    voltage [V] (NaN until measured); the cycles since the shutdown's fault
    (``shutdown_cycles``) and stopped-and-upright (``stopped_cycles``); the speed limit
    [m/s], the pushback integral [m] and the pitch setpoint θ_ref [rad] and ``steer``
    to give the controller next cycle; consecutive cycles beyond the fall rule, the
    averaged NIS, the last tilt reading [rad] with its repeats and the pitch motion [rad]
    the estimate showed meanwhile, consecutive cycles of a lost battery reading, and the
    device status bits of the last sample, the held gyro spikes per second (averaged
    over 1 s), the consecutive tilt samples the estimator refused (``tilt_refused``) and
    the last sample's lateness (``late_periods``), and the consecutive steering cycles
    with the yaw error beyond ``steer_error_max`` (``steer_error_cycles``); the
    consecutive riding cycles with an encoder counter unchanged while the commands say
    its wheel turns (``encoder_frozen``) and with an implausible encoder reading
    (``encoder_flagged``)."""

    mode: Mode = Mode.DISARMED
    mode_cycles: int = 0
    tilt_flagged: int = 0
    gyro_flagged: int = 0
    pot_flagged: int = 0
    gyro_last: float = math.nan
    gyro_repeats: int = 0
    nis_high: int = 0
    faults: int = 0
    battery_v: float = math.nan
    shutdown_cycles: int = 0
    stopped_cycles: int = 0
    speed_limit: float = 0.0
    integral: float = 0.0
    theta_ref: float = 0.0
    steer: bool = True
    fall_cycles: int = 0
    nis_mean: float = 0.0
    tilt_last: float = math.nan
    tilt_repeats: int = 0
    tilt_motion: float = 0.0
    battery_flagged: int = 0
    device_status: int = 0
    gyro_spikes: float = 0.0
    tilt_refused: int = 0
    late_periods: int = 0
    steer_error_cycles: int = 0
    encoder_frozen: int = 0
    encoder_flagged: int = 0


class SupervisorDecision(NamedTuple):
    """One cycle's decision: the ``mode``; the duties [−1, 1] for the H-bridges (always
    finite) and ``brake``; ``engaged`` True when the duties are the controller's; the
    speed estimate v̂ pushback and the stop test used (the encoders' or the commands',
    module docstring) and the current ``speed_limit`` [m/s]; ``theta_ref`` [rad] and
    ``steer`` for the next cycle; ``events`` raised this cycle."""

    mode: Mode
    duty_left: float
    duty_right: float
    brake: bool
    engaged: bool
    speed: float
    speed_limit: float
    theta_ref: float
    steer: bool
    events: tuple[SupervisorEvent, ...]


class Supervisor:
    """The supervisor of one vehicle at ``rate_hz`` [Hz]; ``wheel_radius`` R [m] turns
    the wheel speeds (encoders' or commands') into a speed; ``nis_gate`` is the estimator's innovation gate
    (tilt samples above it were refused as outliers and do not count in the NIS test; 0:
    none) — :meth:`for_controller` takes all three from the controller's configuration."""

    __slots__ = ("config", "nis_gate", "rate_hz", "period_s", "wheel_radius", "_arm_cycles", "_fault_cycles",
                 "_nis_cycles", "_stuck_cycles", "_hold_cycles", "_shutdown_cycles", "_warning_cycles", "_ref_step",
                 "_leak", "_battery_alpha", "_decel_step", "_caps", "_integral_bound", "_fall_cycles",
                 "_nis_alpha", "_tilt_stuck_cycles", "_gyro_unusable", "_masked", "_spike_decay", "_steer_cycles",
                 "_use_encoders", "_frozen_cycles")

    def __init__(self, config: SupervisorConfig, rate_hz: float, wheel_radius: float, nis_gate: float = 0.0) -> None:
        self.config = config
        self.nis_gate = nis_gate
        self.rate_hz = float(rate_hz)
        self.period_s = 1.0 / self.rate_hz
        self.wheel_radius = float(wheel_radius)
        c, T = config, self.period_s

        def cycles(seconds: float) -> int:
            return max(1, math.ceil(seconds * self.rate_hz - 1e-9))

        self._arm_cycles = cycles(c.arm_s)
        self._fault_cycles = cycles(c.sensor_fault_s)
        self._nis_cycles = cycles(c.nis_s)
        self._stuck_cycles = cycles(c.gyro_stuck_s) if c.gyro_stuck_s > 0.0 else 0
        self._hold_cycles = cycles(c.stop_hold_s)
        self._warning_cycles = cycles(c.warning_s)
        self._shutdown_cycles = cycles(c.shutdown_s)
        self._fall_cycles = c.fall_cycles
        self._spike_decay = math.exp(-T)                      # the spike rate's 1 s average, per cycle
        self._steer_cycles = cycles(c.steer_error_s) if c.steer_error_max > 0.0 else 0
        self._use_encoders = c.speed_source == "encoders"
        self._frozen_cycles = cycles(c.encoder_frozen_s)
        distrusted = _DISAGREEMENT if c.disagreement_masks_gyro else 0
        self._gyro_unusable = _GYRO | distrusted              # faults for which the controller ignores the gyro
        self._masked = _TILT | _GYRO | _POT | distrusted      # faults that mask a sensor from the controller
        self._nis_alpha = 1.0 - math.exp(-T / c.nis_filter_s) if c.nis_filter_s > 0.0 else 1.0
        self._tilt_stuck_cycles = cycles(c.tilt_stuck_s) if c.tilt_stuck_s > 0.0 else 0
        self._ref_step = c.pushback_rate * T
        self._leak = math.exp(-T / c.pushback_leak_s)
        self._battery_alpha = 1.0 - math.exp(-T / c.battery_filter_s)
        self._decel_step = c.shutdown_decel * T
        caps = {_RUNNING: c.speed_max, _LIMITED: min(c.speed_max, c.limited_speed_max),
                _DEGRADED: min(c.speed_max, c.degraded_speed_max), _SHUTDOWN: 0.0}
        self._caps = tuple(caps.get(m, c.speed_max) for m in Mode)      # speed limit cap by mode [m/s]
        self._integral_bound = (c.pushback_max / c.pushback_integral_gain if c.pushback_integral_gain > 0.0
                                else math.inf)

    @classmethod
    def for_controller(cls, config: ControllerConfig) -> "Supervisor":
        """The supervisor of ``config``: its ``supervisor`` section, rate and wheel radius."""
        gate = config.filter.tilt_gate if config.filter.kind == "kalman" else 0.0
        return cls(config.supervisor, config.rate_hz, config.drive.wheel_radius, gate)

    def initial_state(self) -> SupervisorState:
        """Disarmed, no faults, nothing measured yet."""
        return SupervisorState(speed_limit=self.config.speed_max)

    def trusted(self, state: SupervisorState, meas: Measurements) -> Measurements:
        """``meas`` as the controller may use it: a sensor the supervisor has found
        failed or distrusted is flagged (``meas`` itself when nothing is)."""
        faults = state.faults
        if not faults & self._masked:
            return meas
        gyro_ok = meas.gyro_ok and not faults & self._gyro_unusable
        tilt_ok = meas.tilt_ok and not faults & _TILT
        pot_ok = meas.pot_ok and not faults & _POT
        if gyro_ok == meas.gyro_ok and tilt_ok == meas.tilt_ok and pot_ok == meas.pot_ok:
            return meas
        return Measurements(meas.theta_tilt, meas.omega_gyro, meas.delta, meas.battery_v, tilt_ok, gyro_ok, pot_ok)

    # -- one cycle ---------------------------------------------------------------------
    def step(self, state: SupervisorState, inputs: SupervisorInputs) -> tuple[SupervisorState, SupervisorDecision]:
        """Decide this cycle's duties and mode, next cycle's θ_ref and steering (pure)."""
        c = self.config
        meas, cycle = inputs.measurements, inputs.cycle
        mode = state.mode
        events: list[SupervisorEvent] | None = None
        theta, omega = cycle.theta, cycle.omega
        engaged_before = _IS_ENGAGED[mode]
        # the controller's output is usable: finite estimates and duties
        estimate_ok = (cycle.finite and math.isfinite(theta) and math.isfinite(omega)
                       and math.isfinite(cycle.duty_left) and math.isfinite(cycle.duty_right))

        # sensor health: consecutive flagged cycles (or repeats, or high NIS), then a latched fault
        faults = state.faults
        n_fault = self._fault_cycles
        tilt_flagged = 0 if meas.tilt_ok else min(state.tilt_flagged + 1, n_fault)
        gyro_flagged = 0 if meas.gyro_ok else min(state.gyro_flagged + 1, n_fault)
        pot_flagged = 0 if meas.pot_ok else min(state.pot_flagged + 1, n_fault)
        gyro = meas.omega_gyro
        gyro_repeats = (min(state.gyro_repeats + 1, self._stuck_cycles)
                        if gyro == state.gyro_last and meas.gyro_ok and engaged_before else 0)
        # a frozen tilt reading while the estimate shows the vehicle pitching
        tilt = meas.theta_tilt
        if self._tilt_stuck_cycles and tilt == state.tilt_last and meas.tilt_ok and engaged_before:
            tilt_repeats = min(state.tilt_repeats + 1, self._tilt_stuck_cycles)
            tilt_motion = state.tilt_motion + abs(omega) * self.period_s
        else:
            tilt_repeats, tilt_motion = 0, 0.0
        tilt_stuck = tilt_repeats == self._tilt_stuck_cycles > 0 and tilt_motion > c.tilt_stuck_motion
        # gyro/tilt disagreement: the NIS, averaged over nis_filter_s (or each sample's)
        nis = cycle.nis
        refused = bool(self.nis_gate) and nis > self.nis_gate   # a tilt sample the estimator refused
        if self._nis_alpha == 1.0:
            nis_mean = nis
        else:
            counted = nis == nis and not refused   # refused outliers do not count
            nis_mean = state.nis_mean + self._nis_alpha * (nis - state.nis_mean) if counted else state.nis_mean
        nis_high = (min(state.nis_high + 1, self._nis_cycles)
                    if nis_mean > c.nis_threshold and abs(omega) < c.nis_rate_max else 0)
        battery_v = state.battery_v
        volts = meas.battery_v
        if volts == volts and abs(volts) != math.inf:
            battery_v = volts if battery_v != battery_v else battery_v + self._battery_alpha * (volts - battery_v)
            battery_flagged = 0
        else:  # a battery measured before and no longer
            battery_flagged = (min(state.battery_flagged + 1, n_fault)
                               if c.battery_sensor_check and battery_v == battery_v else 0)
        # gyro spikes the estimator held (a sample bridged while the gyro reads valid): their rate
        held_spike = cycle.bridged > 0 and meas.gyro_ok
        gyro_spikes = (state.gyro_spikes * self._spike_decay + held_spike) if c.gyro_outliers_per_s > 0.0 else 0.0
        spiking = c.gyro_outliers_per_s > 0.0 and gyro_spikes >= c.gyro_outliers_per_s
        # tilt samples the estimator refused as outliers (NIS above its gate), in a row
        tilt_refused = min(state.tilt_refused + 1, n_fault) if refused and meas.tilt_ok else 0
        # the drive not following the steering: the yaw error |δ| held beyond steer_error_max
        steer_off = (self._steer_cycles and engaged_before and cycle.steering and meas.pot_ok
                     and abs(cycle.delta) > c.steer_error_max)
        steer_error_cycles = min(state.steer_error_cycles + 1, self._steer_cycles) if steer_off else 0
        drive_fault = steer_error_cycles == self._steer_cycles > 0
        status = inputs.device_status if c.device_status_check else 0
        if status != state.device_status:
            events = _status_events(state.device_status, status, engaged_before) or None
        late = inputs.late_periods
        if late >= c.stream_lost_periods > state.late_periods:
            # a stalled stream's burst: logged; its commands are stale, but a short stall is
            # bridged and a long one is the device's fallback (its status bits say so)
            events = (events or []) + [SupervisorEvent(Level.WARNING, "stream_stalled",
                                                       f"sample {late} periods late: the stream stalled")]
        if (tilt_flagged == n_fault or gyro_flagged == n_fault or pot_flagged == n_fault or nis_high == self._nis_cycles
                or gyro_repeats == self._stuck_cycles > 0 or battery_v < c.battery_low_v or tilt_stuck
                or battery_flagged == n_fault or status & _STATUS_BROWNOUT or spiking or tilt_refused == n_fault
                or drive_fault):
            faults, found = self._new_faults(faults, tilt_flagged, gyro_flagged, pot_flagged, gyro, gyro_repeats,
                                             nis_high, nis_mean, battery_v, tilt, tilt_stuck, tilt_motion,
                                             battery_flagged, status, spiking, tilt_refused == n_fault, drive_fault,
                                             cycle.delta)
            if found:
                events = (events or []) + found

        radius = self.wheel_radius
        speed = radius * 0.5 * (cycle.omega_left + cycle.omega_right)
        if not math.isfinite(speed):
            speed = 0.0
        if self._use_encoders:
            encoder_frozen, encoder_flagged, faults, found = self._encoder_health(state, meas, cycle, faults,
                                                                                  engaged_before)
            if found is not None:
                events = (events or []) + [found]
            if not faults & _ENCODER:
                # each wheel's spin over ground is its spin relative to the chassis plus the chassis pitch rate
                measured = radius * (0.5 * (meas.wheel_left + meas.wheel_right) + omega)
                if measured == measured:     # NaN: no valid reading this cycle (first sample, none, a gap)
                    speed = measured
        else:
            encoder_frozen = encoder_flagged = 0
        in_shutdown = mode == _DEGRADED or mode == _SHUTDOWN
        shutdown_cycles = state.shutdown_cycles + 1 if in_shutdown else 0
        stopped = (mode == _SHUTDOWN and estimate_ok and abs(speed) < c.stop_speed and abs(theta) < c.stop_pitch
                   and abs(omega) < c.arm_rate)
        stopped_cycles = state.stopped_cycles + 1 if stopped else 0
        # falling: beyond fall_pitch and not heading back, or beyond fall_pitch_certain, or a gyro rate
        # no rider makes heading away beyond fall_rate_pitch; held fall_cycles
        rate = meas.omega_gyro
        falling = estimate_ok and ((abs(theta) > c.fall_pitch and (
            not c.fall_pitch_certain or abs(theta) > c.fall_pitch_certain or theta * omega >= 0.0))
            or (c.fall_rate > 0.0 and (meas.gyro_ok or meas.gyro_overrange) and abs(rate) >= c.fall_rate
                and abs(theta) > c.fall_rate_pitch and theta * rate > 0.0))
        fall_cycles = state.fall_cycles + 1 if falling and engaged_before else 0

        target, why = self._transition(state, inputs, estimate_ok, theta, faults, battery_v, stopped_cycles,
                                       fall_cycles, status)
        if target != mode:
            if events is None:
                events = []
            events.append(SupervisorEvent(_LEVELS[target], target.name.lower(),
                                          f"{mode.name} → {target.name}: {why}"))
            if target == _DEGRADED or (target == _SHUTDOWN and mode != _DEGRADED):
                shutdown_cycles = 0
            mode_cycles = 0
            stopped_cycles = 0
        else:
            mode_cycles = state.mode_cycles + 1
        if (shutdown_cycles >= self._shutdown_cycles and stopped_cycles == 0 and not faults & _OVERDUE
                and (target == _DEGRADED or target == _SHUTDOWN)):
            faults |= _OVERDUE
            if events is None:
                events = []
            events.append(SupervisorEvent(Level.ERROR, "shutdown_overdue",
                                          f"not stopped {c.shutdown_s:g} s after the fault (speed {speed:.2f} m/s): "
                                          "still balancing"))

        engaged = _IS_ENGAGED[target]
        if engaged:
            limit = self._speed_limit(state, target, speed)
            integral, theta_ref = self._pushback(state, speed, limit)
            duty_l, duty_r = cycle.duty_left, cycle.duty_right   # finite: else FAULT above
            brake = False
        else:
            limit, integral, theta_ref = c.speed_max, 0.0, 0.0
            duty_l = duty_r = 0.0
            brake = target != _FALLBACK      # the device drives in its fallback: no brake from the host
        steer = not faults & _POT
        new_state = SupervisorState(target, mode_cycles, tilt_flagged, gyro_flagged, pot_flagged, gyro, gyro_repeats,
                                    nis_high, faults, battery_v, shutdown_cycles, stopped_cycles, limit, integral,
                                    theta_ref, steer, fall_cycles, nis_mean, tilt, tilt_repeats, tilt_motion,
                                    battery_flagged, status, gyro_spikes, tilt_refused, late, steer_error_cycles,
                                    encoder_frozen, encoder_flagged)
        return new_state, SupervisorDecision(target, duty_l, duty_r, brake, engaged, speed, limit, theta_ref, steer,
                                             tuple(events) if events else _NO_EVENTS)

    # -- pieces ----------------------------------------------------------------------
    def _encoder_health(self, state: SupervisorState, meas: Measurements, cycle: CycleOutput, faults: int,
                        engaged: bool) -> tuple[int, int, int, SupervisorEvent | None]:
        """(encoder_frozen, encoder_flagged, faults, the ENCODER fault's event or None).
        A counter that does not change (a relative spin of exactly 0) while riding with
        its wheel's command beyond encoder_frozen_speed, for encoder_frozen_s, is frozen
        (a disconnected quadrature input counts no edges); an implausible reading for
        sensor_fault_s is a jump.  Either latches ENCODER: the speed comes from the
        commands again, a warning, riding on (a person stands on the vehicle)."""
        c = self.config
        threshold = c.encoder_frozen_speed / self.wheel_radius
        still = engaged and ((meas.wheel_left == 0.0 and abs(cycle.omega_left) > threshold)
                             or (meas.wheel_right == 0.0 and abs(cycle.omega_right) > threshold))
        frozen = min(state.encoder_frozen + 1, self._frozen_cycles) if still else 0
        flagged = 0 if meas.wheel_ok else min(state.encoder_flagged + 1, self._fault_cycles)
        if faults & _ENCODER or (frozen < self._frozen_cycles and flagged < self._fault_cycles):
            return frozen, flagged, faults, None
        side = ("left" if meas.wheel_left == 0.0 else "right") if frozen == self._frozen_cycles else ""
        why = (f"{side} encoder counter frozen for {c.encoder_frozen_s:g} s while its wheel is commanded beyond "
               f"{c.encoder_frozen_speed:g} m/s" if side
               else f"encoder reading implausible for {c.sensor_fault_s:g} s (a jump)")
        return frozen, flagged, faults | _ENCODER, SupervisorEvent(
            Level.WARNING, "encoder_fault", f"{why}: speed from the wheel speed commands again, riding on")

    def _new_faults(self, faults: int, tilt_flagged: int, gyro_flagged: int, pot_flagged: int, gyro: float,
                    gyro_repeats: int, nis_high: int, nis: float, battery_v: float, tilt: float, tilt_stuck: bool,
                    tilt_motion: float, battery_flagged: int, status: int, spiking: bool, tilt_refused: bool,
                    drive_fault: bool, delta: float) -> tuple[int, list[SupervisorEvent] | None]:
        """The faults found this cycle latched into ``faults``, with their events (None:
        none new)."""
        c = self.config
        events: list[SupervisorEvent] = []
        n_fault = self._fault_cycles
        if tilt_flagged == n_fault and not faults & _TILT:
            faults |= _TILT
            events.append(SupervisorEvent(Level.ERROR, "tilt_fault",
                                          f"tilt sensor implausible for {c.sensor_fault_s:g} s: not used"))
        if tilt_stuck and not faults & _TILT:
            faults |= _TILT
            events.append(SupervisorEvent(Level.ERROR, "tilt_fault",
                                          f"tilt reading frozen at {math.degrees(tilt):.2f}° for {c.tilt_stuck_s:g} s "
                                          f"while the estimate shows {math.degrees(tilt_motion):.1f}° of pitch "
                                          "motion: not used"))
        if gyro_flagged == n_fault and not faults & _GYRO:
            faults |= _GYRO
            events.append(SupervisorEvent(Level.ERROR, "gyro_fault",
                                          f"gyro implausible for {c.sensor_fault_s:g} s: not used"))
        if gyro_repeats == self._stuck_cycles > 0 and not faults & _GYRO:
            faults |= _GYRO
            events.append(SupervisorEvent(Level.ERROR, "gyro_fault",
                                          f"gyro reading frozen at {gyro:.4g} rad/s for {c.gyro_stuck_s:g} s: not used"))
        if pot_flagged == n_fault and not faults & _POT:
            faults |= _POT
            events.append(SupervisorEvent(Level.WARNING, "pot_fault",
                                          f"handlebar pot implausible for {c.sensor_fault_s:g} s: "
                                          "steering off, yaw held"))
        if nis_high == self._nis_cycles and not faults & (_GYRO | _DISAGREEMENT):
            faults |= _DISAGREEMENT
            events.append(SupervisorEvent(Level.ERROR, "sensor_disagreement",
                                          f"gyro and tilt sensor disagree (NIS {nis:.3g} > {c.nis_threshold:g} "
                                          f"for {c.nis_s:g} s): " + ("gyro distrusted" if c.disagreement_masks_gyro
                                                                     else "stopping on both")))
        if battery_v < c.battery_low_v and not faults & _BATTERY_LOW:
            faults |= _BATTERY_LOW
            events.append(SupervisorEvent(Level.WARNING, "battery_low",
                                          f"battery {battery_v:.2f} V below {c.battery_low_v:g} V"))
        if battery_v < c.battery_shutdown_v and not faults & _BATTERY_EMPTY:
            faults |= _BATTERY_EMPTY
            events.append(SupervisorEvent(Level.ERROR, "battery_empty",
                                          f"battery {battery_v:.2f} V below {c.battery_shutdown_v:g} V"))
        if battery_flagged == n_fault and not faults & _BATTERY_SENSOR:
            faults |= _BATTERY_SENSOR
            events.append(SupervisorEvent(Level.WARNING, "battery_sensor_fault",
                                          f"battery reading lost for {c.sensor_fault_s:g} s (last {battery_v:.2f} V): "
                                          "a low battery cannot be seen, speed limited"))
        if spiking and not faults & _GYRO_SPIKES:
            faults |= _GYRO_SPIKES
            events.append(SupervisorEvent(Level.WARNING, "gyro_spikes",
                                          f"gyro spikes at {c.gyro_outliers_per_s:g}/s held by the estimator: "
                                          "riding on, speed limited"))
        if tilt_refused and not faults & _TILT_OUTLIERS:
            faults |= _TILT_OUTLIERS
            events.append(SupervisorEvent(Level.WARNING, "tilt_outliers",
                                          f"tilt reading {math.degrees(tilt):.1f}° refused as an outlier for "
                                          f"{c.sensor_fault_s:g} s (beyond the estimator's 3σ gate): riding on, "
                                          "speed limited"))
        if drive_fault and not faults & _DRIVE:
            faults |= _DRIVE
            events.append(SupervisorEvent(Level.ERROR, "drive_fault",
                                          f"yaw error {math.degrees(delta):.1f}° beyond "
                                          f"{math.degrees(c.steer_error_max):g}° for {c.steer_error_s:g} s: the drive "
                                          "does not follow the steering (a weak motor or a slipping wheel): "
                                          "riding on, no speed change"))
        if status & _STATUS_BROWNOUT and not faults & _BROWNOUT:
            faults |= _BROWNOUT
            events.append(SupervisorEvent(Level.ERROR, "brownout",
                                          "the microcontroller reports a supply brownout: stopping, no re-arming"))
        return faults, events or None

    def _transition(self, state: SupervisorState, inputs: SupervisorInputs, estimate_ok: bool, theta: float,
                    faults: int, battery_v: float, stopped_cycles: int, fall_cycles: int, status: int
                    ) -> tuple[Mode, str]:
        """(the mode after this cycle, why it changed), the most urgent cause first."""
        c = self.config
        mode = state.mode
        samples_missed, late, stop = inputs.samples_missed, inputs.late_periods, inputs.stop_request
        fallback_began = status & _STATUS_FALLBACK and not state.device_status & _STATUS_FALLBACK
        if samples_missed >= c.stream_lost_periods:
            if mode != _STREAM_LOST and mode != _FALLBACK:
                return _STREAM_LOST, f"no sample for {samples_missed} periods"
        elif fallback_began and (_IS_ENGAGED[mode] or mode == _STREAM_LOST):
            return _FALLBACK, "the microcontroller balances on its own (it missed the host's commands)"
        elif _IS_ENGAGED[mode]:
            if not estimate_ok:
                return _FAULT, ("no pitch estimate (no valid pitch sensor)" if not math.isfinite(theta)
                                else "non-finite controller output")
            if fall_cycles >= self._fall_cycles:
                if abs(theta) > c.fall_pitch:
                    return _FALLEN, f"|pitch| {math.degrees(abs(theta)):.1f}° beyond {math.degrees(c.fall_pitch):.0f}°"
                return _FALLEN, (f"pitch rate {math.degrees(abs(inputs.measurements.omega_gyro)):.0f}°/s away from "
                                 f"upright at |pitch| {math.degrees(abs(theta)):.1f}°")
            if stop and mode != _SHUTDOWN:
                return _SHUTDOWN, _STOP_REASONS.get(stop, f"stop requested ({stop})")
            if faults & (_BATTERY_EMPTY | _BROWNOUT) and mode != _SHUTDOWN:
                return _SHUTDOWN, ("supply brownout" if faults & _BROWNOUT
                                   else f"battery {battery_v:.2f} V below {c.battery_shutdown_v:g} V")
            if faults & _PITCH_SENSOR and (mode == _RUNNING or mode == _LIMITED):
                return _DEGRADED, self._degraded_reason(faults)
            if mode == _RUNNING and faults & _LIMITING:
                return _LIMITED, ("handlebar pot failed: no steering" if faults & _POT
                                  else f"battery {battery_v:.2f} V low" if faults & _BATTERY_LOW
                                  else "gyro spikes" if faults & _GYRO_SPIKES
                                  else "tilt outliers" if faults & _TILT_OUTLIERS else "battery not measured")
            if mode == _DEGRADED and state.mode_cycles + 1 >= self._warning_cycles:
                return _SHUTDOWN, f"{c.warning_s:g} s on one pitch sensor"
            if mode == _SHUTDOWN and stopped_cycles >= self._hold_cycles:
                return _DISARMED, f"stopped and upright for {c.stop_hold_s:g} s: shutdown complete"
        elif mode == _FALLBACK and not status & _STATUS_FALLBACK:
            return _DISARMED, ("the microcontroller brought the vehicle to rest and cut the motors"
                               if status & _STATUS_FALLBACK_DONE else "the microcontroller ended its fallback")
        else:
            omega = inputs.cycle.omega
            # from the device's fallback only once it hears the host again (its watchdog clear)
            ready = (estimate_ok and abs(theta) < c.arm_pitch and abs(omega) < c.arm_rate
                     and not faults & _NO_ARMING and samples_missed == 0 and late == 0 and not stop
                     and not (mode == _FALLBACK and status & _STATUS_WATCHDOG)
                     and not status & _STATUS_ADC_OVERRUN)      # no arming on counts that repeat
            if mode == _ARMING:
                if not ready:
                    return _DISARMED, self._not_ready_reason(estimate_ok, theta, omega, faults)
                if state.mode_cycles + 1 >= self._arm_cycles:
                    return _RUNNING, f"upright and still for {c.arm_s:g} s: motors engaged"
            elif ready:
                return _ARMING, ("upright and still: taking over from the microcontroller" if mode == _FALLBACK
                                 else "upright and still")
        return mode, ""

    def _speed_limit(self, state: SupervisorState, target: Mode, speed: float) -> float:
        """This cycle's speed limit [m/s].  Each mode has its cap (speed_max, the
        limited and degraded caps, zero in a shutdown); a lower cap is reached by a ramp
        at shutdown_decel that starts, on entering the mode, from the speed if that is
        below the previous limit — so pushback never faces a step in its setpoint."""
        cap = self._caps[target]
        start = state.speed_limit if target == state.mode else min(state.speed_limit, abs(speed))
        return max(cap, start - self._decel_step) if start > cap else cap

    def _pushback(self, state: SupervisorState, speed: float, limit: float) -> tuple[float, float]:
        """(integral [m], θ_ref [rad]): PI on the speed beyond ±limit, the integral
        bounded to what the setpoint can use and decaying while within the limit; the
        setpoint bounded by pushback_max and rate-limited by pushback_rate."""
        c = self.config
        excess = speed - max(-limit, min(limit, speed))
        if excess != 0.0:
            integral = state.integral + excess * self.period_s
        else:
            integral = state.integral * self._leak
        bound = self._integral_bound
        integral = max(-bound, min(bound, integral))
        target = -(c.pushback_gain * excess + c.pushback_integral_gain * integral)
        target = max(-c.pushback_max, min(c.pushback_max, target))
        step = self._ref_step
        theta_ref = state.theta_ref + max(-step, min(step, target - state.theta_ref))
        return integral, theta_ref

    def _degraded_reason(self, faults: int) -> str:
        if faults & _TILT:
            return "tilt sensor failed: balancing on the gyro"
        if faults & _GYRO:
            return "gyro failed: balancing on the tilt sensor"
        if self.config.disagreement_masks_gyro:
            return "gyro distrusted (disagrees with the tilt sensor): balancing on the tilt sensor"
        return "gyro and tilt sensor disagree: balancing on both to a stop"

    def _not_ready_reason(self, estimate_ok: bool, theta: float, omega: float, faults: int) -> str:
        c = self.config
        if not estimate_ok:
            return "no pitch estimate"
        if faults & _NO_ARMING:
            return f"fault present: {Fault(faults & _NO_ARMING).name}"
        if abs(theta) >= c.arm_pitch:
            return f"|pitch| {math.degrees(abs(theta)):.1f}° not below {math.degrees(c.arm_pitch):g}°"
        if abs(omega) >= c.arm_rate:
            return f"|pitch rate| {math.degrees(abs(omega)):.1f}°/s not below {math.degrees(c.arm_rate):g}°/s"
        return "samples missed"


_STATUS_BROWNOUT, _STATUS_FALLBACK, _STATUS_FALLBACK_DONE = (int(Status.BROWNOUT), int(Status.FALLBACK),
                                                         int(Status.FALLBACK_DONE))
_STATUS_WATCHDOG, _STATUS_ADC_OVERRUN = int(Status.WATCHDOG_TRIPPED), int(Status.ADC_OVERRUN)
_STOP_REASONS = {int(StopRequest.RIDE_END): "ride time over: stopping", int(StopRequest.OPERATOR): "operator stop: stopping"}

#: (level when set, level when cleared, what the bit means) of each device status bit; ARMED and
#: BRAKE echo the host's own requests and are events only when they contradict them (_ECHOED)
_STATUS_MEANINGS = {
    int(Status.ARMED): (Level.INFO, Level.ERROR, "H-bridges enabled"),
    int(Status.WATCHDOG_TRIPPED): (Level.ERROR, Level.INFO, "device command watchdog tripped (no host command in time)"),
    int(Status.ADC_OVERRUN): (Level.WARNING, Level.INFO, "device ADC overrun (the counts repeat the previous ones)"),
    int(Status.BROWNOUT): (Level.ERROR, Level.INFO, "device supply brownout"),
    int(Status.BRAKE): (Level.ERROR, Level.INFO, "H-bridges in brake"),
    int(Status.FALLBACK): (Level.ERROR, Level.WARNING, "device balancing on its own fallback law"),
    int(Status.FALLBACK_DONE): (Level.WARNING, Level.INFO, "device fallback at rest, motors cut"),
}


_ECHOED = int(Status.ARMED | Status.BRAKE)


def _status_events(before: int, now: int, engaged: bool) -> list[SupervisorEvent]:
    """One event per device status bit that changed between two samples; ARMED cleared
    or BRAKE set only while the host drives (the device overriding it)."""
    events = []
    changed = before ^ now
    if not engaged:
        changed &= ~_ECHOED
    else:
        changed &= ~(now & int(Status.ARMED)) & ~(before & int(Status.BRAKE))
    for bit, (set_level, clear_level, meaning) in _STATUS_MEANINGS.items():
        if changed & bit:
            on = bool(now & bit)
            events.append(SupervisorEvent(set_level if on else clear_level, "device_status",
                                          f"{meaning}: {'set' if on else 'cleared'} (status 0x{now:02x})"))
    unknown = changed & ~sum(_STATUS_MEANINGS)
    if unknown:
        events.append(SupervisorEvent(Level.WARNING, "device_status", f"unknown device status bits 0x{unknown:02x} "
                                                                      f"changed (status 0x{now:02x})"))
    return events


_LEVELS = {Mode.DISARMED: Level.INFO, Mode.ARMING: Level.INFO, Mode.RUNNING: Level.INFO,
           Mode.LIMITED: Level.WARNING, Mode.DEGRADED: Level.WARNING, Mode.SAFETY_SHUTDOWN: Level.WARNING,
           Mode.FALLEN: Level.ERROR, Mode.STREAM_LOST: Level.ERROR, Mode.FAULT: Level.ERROR,
           Mode.DEVICE_FALLBACK: Level.ERROR}
